"""The rolling shutter's geometry and kinematics for the stereo VO: when each pixel of a
rectified view was read out (``equirect_row_time``, ``grid_row_time`` from calib.json), and a
frame's motion as a twist (``log_twist``, ``exp_twist``) that moves each row to its own time.
Estimating a clip's readout from its footage: ``readout.py``."""

from __future__ import annotations

import numpy as np

from .ba import motion_at


def equirect_row_time(K: np.ndarray):
    """Readout fraction of each pixel of a pinhole view centred in a 180-degree equirect eye
    (clips rectified before calib.json had its ``row_time`` grid): the source row is the latitude."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]

    def frac(uv: np.ndarray) -> np.ndarray:
        x, y = (uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy
        return np.arctan2(y, np.hypot(x, 1.0)) / np.pi

    return frac


def grid_row_time(grid: dict):
    """Readout fraction at any pixel from calib.json's ``row_time`` grid (bilinear)."""
    from scipy.interpolate import RegularGridInterpolator

    f = RegularGridInterpolator((np.asarray(grid["y"], float), np.asarray(grid["x"], float)),
                                np.asarray(grid["values"], float), bounds_error=False, fill_value=None)
    return lambda uv: f(np.asarray(uv, float)[:, ::-1]) if len(uv) else np.zeros(0)


def log_twist(D: np.ndarray, dt: float) -> np.ndarray:
    """(angular, linear) velocity of a small camera motion D = T_cw(t + dt) @ T_wc(t)."""
    from scipy.spatial.transform import Rotation

    return np.concatenate([Rotation.from_matrix(D[:3, :3]).as_rotvec(), D[:3, 3]]) / dt


def exp_twist(twist: np.ndarray, dt: float) -> np.ndarray:
    Rd, td = motion_at(twist[None], np.array([dt]))
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = Rd[0], td[0]
    return out
