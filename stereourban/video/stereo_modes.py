"""The stereo layouts and the number each container gives them: one table for every reader and writer.

A layout names where the two eyes are in the frame: ``sbs`` (left eye on the left), ``rl``
(left eye on the right), ``tb`` (left eye on top), ``bt`` (right eye on top: Matroska only,
refused by probe), ``custom`` (a mesh per eye says where), ``mono`` (one picture).
"""

from __future__ import annotations

# layout: (MP4 st3d, Matroska StereoMode, FFmpeg AVStereo3DType); None where the container has no number
TABLE: dict[str, tuple[int | None, int | None, int | None]] = {
    "mono": (0, 0, 0),
    "tb": (1, 3, 2),
    "sbs": (2, 1, 1),
    "custom": (3, 15, None),
    "rl": (4, 11, None),  # FFmpeg: side by side with AV_STEREO3D_FLAG_INVERT
    "bt": (None, 2, None),
}
ST3D = {v[0]: k for k, v in TABLE.items() if v[0] is not None}  # st3d byte -> layout
MATROSKA = {v[1]: k for k, v in TABLE.items() if v[1] is not None}  # StereoMode -> layout
AVSTEREO3D = {v[2]: k for k, v in TABLE.items() if v[2] is not None}  # AVStereo3DType -> layout
ST3D_CODE = {k: v for v, k in ST3D.items()}  # layout -> st3d byte
MATROSKA_CODE = {k: v for v, k in MATROSKA.items()}  # layout -> StereoMode
V1 = {"mono": "mono", "left-right": "sbs", "top-bottom": "tb"}  # Spherical Video V1's StereoMode words
