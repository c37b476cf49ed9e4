"""The rolling shutter's geometry and kinematics for the stereo VO: when each pixel of a
rectified view was read out (``equirect_row_time``, ``grid_row_time`` from calib.json), and a
frame's motion as a twist (``log_twist``, ``exp_twist``) that moves each row to its own time,
and, for the rig's self-calibration, each row's motion read off the whole trajectory
(``motion_along``). Estimating a clip's readout from its footage: ``readout.py``."""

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


def motion_along(times: np.ndarray, poses_cw: np.ndarray, frame: np.ndarray, tau: np.ndarray,
                 reach: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Each observation's camera motion from its frame's pose to its row's time, read off the
    whole trajectory: (Rd (n, 3, 3), td (n, 3)) with X_cam(tau) = Rd @ X_cam + td, as
    ``motion_at`` gives them, for observations of frames ``frame`` (n,) at row times ``tau`` (n,)
    s. The relative poses of ``reach`` frames either side (fewer at the ends) go through a
    Lagrange polynomial (their rotation vectors and translations), evaluated at tau.

    Why not the twist of the two neighbours' difference, to first order: at 10 Hz a walker's
    1.9 Hz step bob is under-read by a quarter that way, and the self-calibration takes the
    unmodelled share of the rows' motion for a lens yaw. On exact synthetic rolling-shutter
    observations (30 ms, tests/test_rig.py) the fit's yaw was 0.0019 degrees and its scale 0.36 %
    off that way, 0.0004 and 0.08 % with the exact twist to first order (the bob's acceleration
    over the readout); this way it is where the exact motions leave it.
    ``times`` (N,) s and ``poses_cw`` (N, 4, 4) world-to-camera: every frame of the trajectory."""
    from scipy.spatial.transform import Rotation

    times, poses_cw = np.asarray(times, float), np.asarray(poses_cw, float)
    frame, tau = np.asarray(frame, int), np.asarray(tau, float)
    Rd, td = np.tile(np.eye(3), (len(frame), 1, 1)), np.zeros((len(frame), 3))
    order = np.argsort(frame, kind="stable")
    cuts = np.flatnonzero(np.diff(frame[order])) + 1
    for rows in np.split(order, cuts):
        if not len(rows):
            continue
        f = int(frame[rows[0]])
        idx = np.arange(max(f - reach, 0), min(f + reach, len(times) - 1) + 1)
        if len(idx) < 2:
            continue
        D = poses_cw[idx] @ np.linalg.inv(poses_cw[f])  # camera at f -> camera at each neighbour
        logs = np.concatenate([Rotation.from_matrix(D[:, :3, :3]).as_rotvec(), D[:, :3, 3]], axis=1)
        span = max(float(np.ptp(times[idx])), 1e-9)  # times in units of the span: well conditioned
        coef = np.linalg.solve(np.vander((times[idx] - times[f]) / span, len(idx), increasing=True), logs)
        at = np.vander(tau[rows] / span, len(idx), increasing=True) @ coef
        Rd[rows], td[rows] = Rotation.from_rotvec(at[:, :3]).as_matrix(), at[:, 3:]
    return Rd, td
