"""Windowed stereo bundle adjustment (scipy least squares with an analytic sparse Jacobian).

Unknowns: the world-to-camera poses of the window's keyframes, as small updates
``R = exp(dtheta) R0``, ``t = t0 + dt`` (the first keyframe is held fixed: it fixes the gauge),
and the world points they observe. Residuals: each observation's reprojection error in the
left view and, where the point was matched across the pair, in the right view (the right
camera sits at +baseline along x of the rectified left camera). The right view ties each
point's depth to the known baseline, so the adjusted trajectory stays metric. Movers and
mismatches are kept from dragging the solution by rejection between rounds (an observation
more than ``reject_px`` off leaves the next round): with scipy's robust losses the trust
region converged several times slower here.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import csr_matrix
from scipy.spatial.transform import Rotation


def _skew(v: np.ndarray) -> np.ndarray:
    """(n, 3) -> (n, 3, 3) cross-product matrices."""
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], 1), np.stack([v[:, 2], z, -v[:, 0]], 1),
                     np.stack([-v[:, 1], v[:, 0], z], 1)], 1)


def bundle_adjust(K: np.ndarray, baseline: float, poses_cw: np.ndarray, points: np.ndarray,
                  obs_frame: np.ndarray, obs_point: np.ndarray, uv_left: np.ndarray, uv_right: np.ndarray,
                  has_right: np.ndarray, reject_px: float = 3.0, rounds: int = 3,
                  max_nfev: int = 5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Adjust (F, 4, 4) world-to-camera poses (the first fixed) and (P, 3) points.

    Observations: frame index, point index, left pixel, right pixel (valid where has_right).
    ``rounds`` re-linearisations (the rotation Jacobian is exact at each round's start).
    Returns the poses, the points and each observation's final left reprojection error (px).
    """
    active = np.ones(len(obs_frame), bool)
    for _ in range(rounds):
        a = np.flatnonzero(active)
        poses_cw, points = _adjust_once(K, baseline, poses_cw, points, obs_frame[a], obs_point[a], uv_left[a],
                                        uv_right[a], has_right[a], max_nfev)
        err = _left_errors(K, poses_cw, points, obs_frame, obs_point, uv_left)
        active = err < reject_px
    return poses_cw, points, _left_errors(K, poses_cw, points, obs_frame, obs_point, uv_left)


def _left_errors(K, poses_cw, points, obs_frame, obs_point, uv_left) -> np.ndarray:
    Xc = np.einsum("nij,nj->ni", poses_cw[obs_frame, :3, :3], points[obs_point]) + poses_cw[obs_frame, :3, 3]
    z = np.maximum(Xc[:, 2], 1e-6)
    uv = np.stack([K[0, 0] * Xc[:, 0] / z + K[0, 2], K[1, 1] * Xc[:, 1] / z + K[1, 2]], 1)
    return np.linalg.norm(uv - uv_left, axis=1)


def _adjust_once(K, baseline, poses_cw, points, obs_frame, obs_point, uv_left, uv_right, has_right, max_nfev):
    F, P = len(poses_cw), len(points)
    R0, t0 = poses_cw[:, :3, :3], poses_cw[:, :3, 3]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    nf = 6 * (F - 1)
    # stack the right-view observations after the left ones: one code path for both
    r_idx = np.flatnonzero(has_right)
    o_f = np.concatenate([obs_frame, obs_frame[r_idx]])
    o_p = np.concatenate([obs_point, obs_point[r_idx]])
    uv = np.concatenate([uv_left, uv_right[r_idx]])
    shift = np.concatenate([np.zeros(len(obs_frame)), np.full(len(r_idx), baseline)])
    n = len(o_f)
    rows = np.arange(2 * n).reshape(n, 2)

    def state(x):
        d = np.vstack([np.zeros(6), x[:nf].reshape(F - 1, 6)])
        R = Rotation.from_rotvec(d[:, :3]).as_matrix() @ R0
        return R, t0 + d[:, 3:], x[nf:].reshape(P, 3)

    def camera_points(x):
        R, t, X = state(x)
        RX = np.einsum("nij,nj->ni", R[o_f], X[o_p])
        Xc = RX + t[o_f]
        Xc[:, 0] -= shift
        return R, RX, Xc

    def residuals(x):
        _, _, Xc = camera_points(x)
        z = np.maximum(Xc[:, 2], 1e-6)
        return (np.stack([fx * Xc[:, 0] / z + cx, fy * Xc[:, 1] / z + cy], 1) - uv).ravel()

    def jacobian(x):
        R, RX, Xc = camera_points(x)
        z = np.maximum(Xc[:, 2], 1e-6)
        Jp = np.zeros((n, 2, 3))
        Jp[:, 0, 0], Jp[:, 0, 2] = fx / z, -fx * Xc[:, 0] / z**2
        Jp[:, 1, 1], Jp[:, 1, 2] = fy / z, -fy * Xc[:, 1] / z**2
        J_rot = -Jp @ _skew(RX)  # d/d(dtheta) of exp(dtheta) R X: -[R X]x (to first order)
        J_pt = Jp @ R[o_f]
        data, rr, cc = [J_pt.reshape(n, 6)], [np.repeat(rows, 3, axis=1)], [nf + 3 * o_p[:, None] + np.tile(np.arange(3), 2)[None, :]]
        mov = o_f > 0
        if mov.any():
            Jpose = np.concatenate([J_rot[mov], Jp[mov]], axis=2)  # (m, 2, 6)
            data.append(Jpose.reshape(-1, 12))
            rr.append(np.repeat(rows[mov], 6, axis=1))
            cc.append(6 * (o_f[mov] - 1)[:, None] + np.tile(np.arange(6), 2)[None, :])
        return csr_matrix((np.concatenate([d.ravel() for d in data]),
                           (np.concatenate([r.ravel() for r in rr]), np.concatenate([c.ravel() for c in cc]))),
                          shape=(2 * n, nf + 3 * P))

    x0 = np.concatenate([np.zeros(nf), points.ravel()])
    res = least_squares(residuals, x0, jac=jacobian, method="trf", x_scale=1.0, max_nfev=max_nfev,
                        xtol=1e-8, ftol=1e-6, tr_solver="lsmr")
    R, t, X = state(res.x)
    out = np.tile(np.eye(4), (F, 1, 1))
    out[:, :3, :3], out[:, :3, 3] = R, t
    return out, X
