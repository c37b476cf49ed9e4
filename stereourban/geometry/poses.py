"""Rotations, rigid transforms and TUM trajectory files.

Poses are 4x4 camera-to-world matrices (OpenCV camera axes, metres). TUM lines are
``timestamp tx ty tz qx qy qz qw`` with the quaternion of the camera-to-world rotation.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..workspace import atomic_write_text


def rot_xyz_deg(angles: tuple[float, float, float] | list[float] | np.ndarray) -> np.ndarray:
    """Rotation from intrinsic X-Y-Z Euler angles in degrees (small misalignments)."""
    return Rotation.from_euler("XYZ", np.asarray(angles, float), degrees=True).as_matrix()


def euler_xyz_deg(R: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(R).as_euler("XYZ", degrees=True)


def rotation_angle_deg(R: np.ndarray) -> float:
    return math.degrees(np.linalg.norm(Rotation.from_matrix(R).as_rotvec()))


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return make_pose(R.T, -R.T @ t)


def write_tum(path: str | Path, timestamps: np.ndarray, poses: np.ndarray) -> None:
    """Write (N,) timestamps and (N, 4, 4) camera-to-world poses as a TUM file, atomically."""
    poses = np.asarray(poses, float)
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x, y, z, w
    atomic_write_text(Path(path), tum_text(np.column_stack([timestamps, poses[:, :3, 3], q])))


TUM_COLUMNS = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw")


def tum_text(rows: np.ndarray) -> str:
    """A TUM file's text from (N, 8) rows of ``TUM_COLUMNS``. The fixed decimals make it a round
    trip: ``tum_text(read_tum_rows(f))`` is ``f``'s text (a release restores trajectories byte for byte)."""
    lines = [f"{r[0]:.6f} {r[1]:.6f} {r[2]:.6f} {r[3]:.6f} {r[4]:.9f} {r[5]:.9f} {r[6]:.9f} {r[7]:.9f}" for r in rows]
    return "# " + " ".join(TUM_COLUMNS) + "\n" + "\n".join(lines) + "\n"


def read_tum_rows(path: str | Path) -> np.ndarray:
    """A TUM file's numbers as written, (N, 8) rows of ``TUM_COLUMNS`` (no rotation conversion)."""
    rows = [[float(v) for v in ln.split()] for ln in Path(path).read_text().splitlines()
            if ln.strip() and not ln.lstrip().startswith("#")]
    if any(len(r) != 8 for r in rows):
        raise ValueError(f"{path}: a TUM line must hold 8 numbers")
    return np.asarray(rows, float).reshape(-1, 8)


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file -> (N,) timestamps, (N, 4, 4) camera-to-world poses."""
    rows = []
    for n, line in enumerate(Path(path).read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 8:
            raise ValueError(f"{path}:{n}: expected 8 values (timestamp tx ty tz qx qy qz qw), got {len(parts)}")
        rows.append([float(x) for x in parts])
    a = np.array(rows, float).reshape(-1, 8)
    poses = np.tile(np.eye(4), (len(a), 1, 1))
    if len(a):
        poses[:, :3, :3] = Rotation.from_quat(a[:, 4:8]).as_matrix()
        poses[:, :3, 3] = a[:, 1:4]
    return a[:, 0], poses
