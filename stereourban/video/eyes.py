"""A source's two eyes as eye models (``geometry/camera.py``), from its metadata or its probe record.

- ``read_metadata``: spherical metadata of any container: MP4 boxes (``spherical.py``), Matroska
  elements (``matroska.py``), else FFmpeg's frame side data (equirect only).
- ``mesh_eyes``: the eyes of a mesh projection: one mesh with the stereo mode's uv adjustment
  (left-right: u/2 and u/2 + 1/2; top-bottom: v/2 + 1/2 and v/2) or two meshes (stereo-custom).
- ``eye_models``: what rectify uses: the eyes the probe decided, with their place in the frame.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..geometry.camera import Equirect, Fisheye, Posed, pose_rotation
from ..geometry.mesh_eye import MeshEye
from . import matroska, spherical
from .mesh import Mesh, MeshError, parse_mshp


def eye_rects(layout: str, width: int, height: int) -> tuple[tuple[int, int, int, int], tuple[int, int, int, int]]:
    """(x, y, w, h) of the left and right eye inside a frame."""
    if layout == "sbs":
        return (0, 0, width // 2, height), (width // 2, 0, width // 2, height)
    if layout == "rl":
        return (width // 2, 0, width // 2, height), (0, 0, width // 2, height)
    if layout == "tb":
        return (0, 0, width, height // 2), (0, height // 2, width, height // 2)
    raise ValueError(f"unknown layout {layout!r}")


def read_metadata(path: Path, container: str) -> dict[str, Any]:
    """{st3d, sv3d, bounds, pose, private, source} of ``path`` (None where absent). A malformed
    Matroska header raises ``matroska.MatroskaError``."""
    meta: dict[str, Any] = {"st3d": None, "sv3d": None, "bounds": None, "pose": None, "private": b"", "source": "none",
                            "error": None, "conflict": None}
    if container.startswith("mov"):
        sph = spherical.read(path)
        if sph.stereo or sph.projection:
            meta.update(st3d=sph.stereo, sv3d=sph.projection, bounds=sph.bounds, pose=sph.yaw_pitch_roll,
                        private=sph.private, source=f"mp4 boxes ({sph.version.replace('v', 'V')})",
                        error=sph.error, conflict=sph.conflict)
    elif "matroska" in container or "webm" in container:
        tp = matroska.read_projection(path)  # stereo "bt" (right eye on top) is refused by probe
        bounds = None
        if tp.projection == "equirect":  # no ProjectionPrivate: an uncropped equi box
            body = tp.private[4:20] if len(tp.private) >= 20 else b"\0" * 16
            bounds = tuple(float(v) / 2**32 for v in np.frombuffer(body, ">u4"))
        if tp.stereo or tp.projection:
            meta.update(st3d=tp.stereo, sv3d=None if tp.projection == "rectangular" else tp.projection,
                        bounds=bounds, pose=tp.yaw_pitch_roll, private=tp.private, source=f"{tp.doctype} elements")
    return meta


def _adjusted_uv(mesh: Mesh, stereo: str, eye: int) -> np.ndarray:
    uv = mesh.uv.copy()
    if stereo == "sbs":
        uv[:, 0] = uv[:, 0] * 0.5 + 0.5 * eye
    elif stereo == "rl":
        uv[:, 0] = uv[:, 0] * 0.5 + 0.5 * (1 - eye)
    elif stereo == "tb":
        uv[:, 1] = uv[:, 1] * 0.5 + 0.5 * (1 - eye)
    return uv


def mesh_eyes(payload: bytes, stereo: str, frame_w: int, frame_h: int) -> tuple[list[tuple[MeshEye, tuple]], list[Mesh]]:
    """The left and right eyes of an ``mshp`` payload. Raises MeshError with the reason."""
    meshes = parse_mshp(payload)
    if stereo == "custom" and len(meshes) != 2:
        raise MeshError(f"stereo-custom needs two meshes (one per eye), the mshp holds {len(meshes)}")
    if stereo in ("sbs", "rl", "tb") and len(meshes) == 2:
        stereo = "custom"  # two meshes carry their own layout
    if stereo not in ("sbs", "rl", "tb", "custom"):
        raise MeshError(f"a mesh with stereo mode {stereo!r}: StereoUrban needs two eyes")
    eyes = []
    for k in (0, 1):
        m = meshes[k] if len(meshes) == 2 else meshes[0]
        uv = m.uv if len(meshes) == 2 else _adjusted_uv(m, stereo, k)
        try:
            eye, rect = MeshEye.from_mesh(m.xyz, uv, m.triangles(), frame_w, frame_h)
        except ValueError as e:
            raise MeshError(str(e)) from None
        if min(rect[2], rect[3]) < 2:
            raise MeshError(f"the {('left', 'right')[k]} eye's mesh uses a {rect[2]}x{rect[3]} px rectangle of the frame")
        eyes.append((eye, rect))
    return eyes, meshes


def _posed(model, pose, offset=None) -> Any:
    """``model`` turned by the projection's pose and, inside it, by an off-centre crop's offset."""
    R = np.eye(3)
    if pose and any(abs(v) > 1e-9 for v in pose):
        R = pose_rotation(*pose)
    if offset and any(abs(v) > 1e-9 for v in offset):
        R = R @ pose_rotation(-offset[0], offset[1], 0.0)  # the pose's yaw turns left, the offset's right
    return model if np.allclose(R, np.eye(3), atol=1e-12) else Posed(model, R)


def eye_models(probe: dict[str, Any], media: Path) -> list[tuple[Any, tuple[int, int, int, int]]]:
    """[(left model, left rect), (right model, right rect)] of a probed source (``probe.json``);
    a mesh is read again from the file (its digest in the record says which it was)."""
    projection = probe.get("projection", "equirect")
    pose = probe.get("pose_ypr_deg")
    W, H = probe["width"], probe["height"]
    if projection == "mesh":
        meta = read_metadata(Path(media), probe["container"])
        eyes, _ = mesh_eyes(meta["private"], probe.get("stereo_mode") or probe["layout"], W, H)
        return [(_posed(m, pose), tuple(r)) for m, r in eyes]
    rects = probe.get("eye_rects") or eye_rects(probe["layout"], W, H)
    out = []
    for r in rects:
        if projection == "fisheye":
            model = Fisheye(r[2], r[3], probe["fisheye_fov_deg"])
        else:
            model = Equirect(r[2], r[3], probe["eye_hfov_deg"], probe["eye_vfov_deg"])
        out.append((_posed(model, pose, probe.get("eye_offset_deg")), tuple(r)))
    return out
