"""Rectified clips as the rectify stage writes them, and a reader for later stages.

``W/clips/<clip_id>/``:

- the pairs, one video, each frame the left and right rectified views side by side (2W x H,
  yuv420p); frame i of the file is the i-th sampled frame, whatever its nominal rate says.
  By ``rectify.codec``:
  - ``h264`` (default): ``rectified.mp4``, x264 at CRF ``rectify.crf`` (12: near-lossless luma),
    about 110 kB a 640x480 pair.
  - ``ffvhuff``: ``rectified.avi``, FFmpeg's lossless Huffyuv. Encodes 2-3x faster than x264
    ultrafast and decodes as fast; about 300 kB a pair (2.6x).
- ``frames.json``: ``frame_index`` (source video frame numbers) and ``timestamp_s``
  (= frame_index / source fps: the source clock), one entry per frame of the video.
- ``calib.json``: intrinsics ``K`` (fx, fy, cx, cy; OpenCV pixel centres), size, ``baseline_m``,
  the right lens's estimated rotation (``misalignment``), the residual vertical disparity,
  the source layout and field of view, the clip's span on the source clock, and ``row_time``:
  a grid (every 16 px of the left view) of where in the sensor's readout each pixel was seen,
  -0.5 (the eye's first row) to 0.5 (its last), for the VO's rolling-shutter model.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from .workspace import ClipFiles


@dataclass
class RectifiedClip:
    root: Path

    @property
    def video(self) -> Path:
        """The clip's video, whichever codec wrote it (the default's name if none exists yet)."""
        for name in ClipFiles.VIDEOS.values():  # rectify.codec -> file
            if (self.root / name).is_file():
                return self.root / name
        return self.root / ClipFiles.VIDEOS["h264"]

    @property
    def calib(self) -> dict:
        return json.loads((self.root / ClipFiles.CALIB).read_text())

    @property
    def frames(self) -> dict:
        return json.loads((self.root / ClipFiles.FRAMES).read_text())

    def exists(self) -> bool:
        return self.video.is_file() and all((self.root / n).is_file() for n in (ClipFiles.CALIB, ClipFiles.FRAMES))

    def pairs(self, gray: bool = False) -> Iterator[tuple[int, float, np.ndarray, np.ndarray]]:
        """Yield (source frame index, timestamp_s, left, right), decoding once, in order."""
        import av

        fr = self.frames
        idx, ts = fr["frame_index"], fr["timestamp_s"]
        with av.open(str(self.video)) as c:
            s = c.streams.video[0]
            s.thread_type = "AUTO"
            for i, frame in enumerate(c.decode(s)):
                if i >= len(idx):
                    break
                img = frame.to_ndarray(format="gray" if gray else "rgb24")
                w = img.shape[1] // 2
                yield idx[i], ts[i], img[:, :w], img[:, w:]
