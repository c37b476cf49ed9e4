"""Trajectories and calibration in the files robotics and vision tools read.

Per trajectory segment (``<clip_id>`` or ``<clip_id>.k``), into ``OUT/<format>/<segment>/``:

- ``kitti``: KITTI odometry ``poses.txt`` (12 numbers a line: the 3x4 camera-to-world matrix,
  row-major, of the left camera in the first frame's coordinates), ``times.txt`` (seconds on the
  source clock, one a line) and ``calib.txt`` (rectified ``P0`` / ``P1``, P1[0,3] = -fx * B);
- ``opencv``: an OpenCV FileStorage stereo YAML (``K1 D1 K2 D2 R T R1 R2 P1 P2 Q``, image size,
  baseline) for the rectified pair: no distortion, R = R1 = R2 = I, T = (-B, 0, 0);
- ``ros``: ``left.yaml`` and ``right.yaml`` in ROS ``camera_info`` form (plumb_bob, zero
  distortion, identity rectification, the right projection's Tx = -fx * B), with ``times.txt``.

The TUM files stay where they are (``W/odometry/``); these are written beside them, never
instead of them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..clips import RectifiedClip
from ..geometry.poses import invert_pose, read_tum
from ..workspace import Workspace, atomic_write_text

FORMATS = ("kitti", "opencv", "ros")


class ExportError(ValueError):
    """Nothing to export, or a workspace missing what an export needs; says what to run."""


def segments(ws: Workspace) -> list[tuple[str, Path, RectifiedClip]]:
    """(segment name, TUM path, its clip) of every trajectory of the workspace."""
    out = []
    for tum in sorted(ws.odometry_dir().glob("*.tum")) if ws.odometry_dir().is_dir() else []:
        name = tum.name[:-len(".tum")]
        clip_id = name.rsplit(".", 1)[0] if name.rsplit(".", 1)[-1].isdigit() else name
        clip = RectifiedClip(ws.clip_dir(clip_id))
        if clip.exists():
            out.append((name, tum, clip))
    return out


def _matrices(clip: RectifiedClip) -> tuple[np.ndarray, float, int, int]:
    cal = clip.calib
    fx, fy, cx, cy = cal["K"]
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), float(cal["baseline_m"]), cal["width"], cal["height"]


def _fmt(values) -> str:
    return " ".join(f"{float(v):.12e}" for v in np.ravel(values))


def kitti(name: str, tum: Path, clip: RectifiedClip, out: Path) -> list[Path]:
    t, poses = read_tum(tum)
    rel = invert_pose(poses[0])[None] @ poses  # the first frame is the origin
    K, B, _, _ = _matrices(clip)
    P0 = np.hstack([K, np.zeros((3, 1))])
    P1 = P0.copy()
    P1[0, 3] = -K[0, 0] * B
    files = {"poses.txt": "".join(_fmt(p[:3]) + "\n" for p in rel), "times.txt": "".join(f"{x:.6f}\n" for x in t),
             "calib.txt": f"P0: {_fmt(P0)}\nP1: {_fmt(P1)}\n"}
    for fname, text in files.items():
        atomic_write_text(out / fname, text)
    return [out / f for f in files]


def _yaml_matrix(name: str, m: np.ndarray) -> str:
    m = np.atleast_2d(np.asarray(m, float))
    data = ", ".join(f"{v:.12g}" for v in m.ravel())
    return f"{name}: !!opencv-matrix\n   rows: {m.shape[0]}\n   cols: {m.shape[1]}\n   dt: d\n   data: [ {data} ]\n"


def opencv(name: str, tum: Path, clip: RectifiedClip, out: Path) -> list[Path]:
    K, B, W, H = _matrices(clip)
    P1 = np.hstack([K, np.zeros((3, 1))])
    P2 = P1.copy()
    P2[0, 3] = -K[0, 0] * B
    Q = np.array([[1, 0, 0, -K[0, 2]], [0, 1, 0, -K[1, 2]], [0, 0, 0, K[0, 0]], [0, 0, 1 / B, 0]])
    text = "%YAML:1.0\n---\n" + f"image_width: {W}\nimage_height: {H}\nbaseline_m: {B:.12g}\n" + "".join(
        _yaml_matrix(k, v) for k, v in (("K1", K), ("D1", np.zeros((1, 5))), ("K2", K), ("D2", np.zeros((1, 5))),
                                       ("R", np.eye(3)), ("T", np.array([[-B], [0.0], [0.0]])), ("R1", np.eye(3)),
                                       ("R2", np.eye(3)), ("P1", P1), ("P2", P2), ("Q", Q)))
    atomic_write_text(out / "stereo.yaml", text)
    return [out / "stereo.yaml"]


def _ros_yaml(camera: str, K: np.ndarray, P: np.ndarray, W: int, H: int) -> str:
    def block(key: str, m: np.ndarray) -> str:
        return (f"{key}:\n  rows: {m.shape[0]}\n  cols: {m.shape[1]}\n  data: ["
                + ", ".join(f"{v:.12g}" for v in m.ravel()) + "]\n")

    return (f"image_width: {W}\nimage_height: {H}\ncamera_name: {camera}\n" + block("camera_matrix", K)
            + "distortion_model: plumb_bob\n" + block("distortion_coefficients", np.zeros((1, 5)))
            + block("rectification_matrix", np.eye(3)) + block("projection_matrix", P))


def ros(name: str, tum: Path, clip: RectifiedClip, out: Path) -> list[Path]:
    K, B, W, H = _matrices(clip)
    P = np.hstack([K, np.zeros((3, 1))])
    Pr = P.copy()
    Pr[0, 3] = -K[0, 0] * B
    t, _ = read_tum(tum)
    files = {"left.yaml": _ros_yaml(f"{name}/left", K, P, W, H), "right.yaml": _ros_yaml(f"{name}/right", K, Pr, W, H),
             "times.txt": "".join(f"{x:.6f}\n" for x in t)}
    for fname, text in files.items():
        atomic_write_text(out / fname, text)
    return [out / f for f in files]


WRITERS = {"kitti": kitti, "opencv": opencv, "ros": ros}


def export(ws: Workspace, fmt: str, out: Path) -> list[Path]:
    """Write ``fmt`` for every trajectory segment of ``ws`` under ``out/<segment>/``; the files written."""
    if fmt not in WRITERS:
        raise ExportError(f"unknown format {fmt!r} (choose from {', '.join(WRITERS)})")
    segs = segments(ws)
    if not segs:
        raise ExportError(f"{ws.root}: no trajectories in {ws.odometry_dir()}: run `stereourban odometry "
                          f"--manifest M --workspace {ws.root}` (or `stereourban run`) first")
    written = []
    for name, tum, clip in segs:
        written += WRITERS[fmt](name, tum, clip, Path(out) / name)
    return written
