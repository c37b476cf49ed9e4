"""Windowed stereo bundle adjustment: Levenberg-Marquardt on the Schur complement.

Unknowns: the world-to-camera poses of the window's keyframes, as small updates
``R = exp(dtheta) R0``, ``t = t0 + dt`` (the first keyframe is held fixed: it fixes the gauge),
and the world points they observe. Residuals: each observation's reprojection error in the
left view and, where the point was matched across the pair, in the right view (the right
camera sits at +baseline along x of the rectified left camera). The right view ties each
point's depth to the known baseline, so the adjusted trajectory stays metric.

Why hand-written: a window has ~6 keyframes and ~1000 points, so the normal equations are a
tiny 6F x 6F camera system once the points (independent 3 x 3 blocks) are eliminated. Solving
that directly costs milliseconds, where a general sparse solver (scipy's least_squares) took
about a second per window. Huber weights keep movers and mismatches from dragging the fit;
between rounds, observations more than ``reject_px`` off leave the problem.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation
from threadpoolctl import ThreadpoolController

# The camera system's one GEMM is (6F x 3P) @ (3P x 6F): big enough that OpenBLAS wakes its
# threads, small enough that they only spin against the decoder, OpenCV and the other stage
# workers (measured: 2-3x slower than one thread on 2 busy cores).
_BLAS = ThreadpoolController()


def _skew(v: np.ndarray) -> np.ndarray:
    """(n, 3) -> (n, 3, 3) cross-product matrices."""
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], 1), np.stack([v[:, 2], z, -v[:, 0]], 1),
                     np.stack([-v[:, 1], v[:, 0], z], 1)], 1)


class _Problem:
    """Observations stacked as rows: the left views, then the right views (x shifted by B).
    ``sum_by_*``: 0/1 sparse matrices that add per-observation blocks up per frame, per point
    and per (point, frame) pair (one sparse product each, instead of dozens of bincounts)."""

    def __init__(self, K, baseline, obs_frame, obs_point, uv_left, uv_right, has_right, F=0, P=0, Pm=0, motion=None):
        from scipy.sparse import csr_matrix

        r = np.flatnonzero(has_right)
        # a rolling shutter: each observation's camera moved by (Rd, td) since the frame's pose
        # (first order in its row's time); a right observation shares its left one's row time
        self.motion = None if motion is None else (np.concatenate([motion[0], motion[0][r]]),
                                                   np.concatenate([motion[1], motion[1][r]]))
        self.n_left = len(obs_frame)
        self.f = np.concatenate([obs_frame, obs_frame[r]]).astype(int)
        self.p = np.concatenate([obs_point, obs_point[r]]).astype(int)
        self.uv = np.concatenate([uv_left, uv_right[r]]).astype(float)
        self.shift = np.concatenate([np.zeros(len(obs_frame)), np.full(len(r), float(baseline))])
        self.fx, self.fy, self.cx, self.cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        if F and P:
            n, ones, cols = len(self.f), np.ones(len(self.f)), np.arange(len(self.f))
            self.sum_by_frame = csr_matrix((ones, (self.f, cols)), shape=(F, n))
            self.sum_by_point = csr_matrix((ones, (self.p, cols)), shape=(P, n))
            # points 0..Pm-1 are seen from several keyframes: their blocks couple cameras; the
            # others (seen from one keyframe, as a stereo pair) only touch their own camera's block
            m = self.p < Pm
            self.Pm = Pm
            self.sum_by_pair = csr_matrix((ones[m], (self.p[m] * F + self.f[m], cols[m])), shape=(Pm * F, n))
            self.sum_by_single = csr_matrix((ones[~m], (self.p[~m] - Pm, cols[~m])), shape=(P - Pm, n))
            self.single_frame = np.zeros(P - Pm, int)
            self.single_frame[self.p[~m] - Pm] = self.f[~m]
            self.frame_of_single = csr_matrix((np.ones(P - Pm), (self.single_frame, np.arange(P - Pm))), shape=(F, P - Pm))

    def camera_points(self, R, t, X):
        Rf = R[self.f]
        RX = (Rf @ X[self.p][:, :, None])[:, :, 0]
        Xc = RX + t[self.f]
        if self.motion is not None:
            Xc = (self.motion[0] @ Xc[:, :, None])[:, :, 0] + self.motion[1]
        Xc[:, 0] -= self.shift
        return Rf, RX, Xc

    def _residuals(self, Xc) -> tuple[np.ndarray, np.ndarray]:
        z = np.maximum(Xc[:, 2], 1e-6)
        return np.stack([self.fx * Xc[:, 0] / z + self.cx, self.fy * Xc[:, 1] / z + self.cy], 1) - self.uv, z

    def residuals(self, R, t, X) -> np.ndarray:
        return self._residuals(self.camera_points(R, t, X)[2])[0]

    def linearise(self, R, t, X):
        """Residuals (n, 2) and their Jacobians by the pose update (n, 2, 6) and the point (n, 2, 3)."""
        Rf, RX, Xc = self.camera_points(R, t, X)
        res, z = self._residuals(Xc)
        Jproj = np.zeros((len(z), 2, 3))
        Jproj[:, 0, 0], Jproj[:, 0, 2] = self.fx / z, -self.fx * Xc[:, 0] / z**2
        Jproj[:, 1, 1], Jproj[:, 1, 2] = self.fy / z, -self.fy * Xc[:, 1] / z**2
        if self.motion is not None:
            Jproj = Jproj @ self.motion[0]
        Jc = np.concatenate([-Jproj @ _skew(RX), Jproj], axis=2)  # d exp(dtheta) R X / d dtheta = -[R X]x
        Jp = Jproj @ Rf
        return res, Jc, Jp


def _inv3(H: np.ndarray) -> np.ndarray:
    """Inverses of (P, 3, 3) symmetric matrices by cofactors (a few times faster than LAPACK per block)."""
    a, b, c, d, e, f = H[:, 0, 0], H[:, 0, 1], H[:, 0, 2], H[:, 1, 1], H[:, 1, 2], H[:, 2, 2]
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * A + b * B + c * C
    out = np.stack([A, B, C, B, D, E, C, E, F], 1).reshape(-1, 3, 3)
    return out / det[:, None, None]


def _huber(err: np.ndarray, k: float) -> np.ndarray:
    return np.where(err <= k, 1.0, k / np.maximum(err, 1e-12))


def _robust_cost(err: np.ndarray, w_active: np.ndarray, k: float) -> float:
    rho = np.where(err <= k, 0.5 * err**2, k * (err - 0.5 * k))
    return float(np.sum(rho * w_active))


def _solve_step(prob: _Problem, res, Jc, Jp, w, F, P, lam):
    """One damped Gauss-Newton step: eliminate the points, solve the camera system, back-substitute.
    (Batched matmuls: several times faster than einsum for these 2 x 6 blocks.)"""
    n = len(w)
    JcT = np.ascontiguousarray((Jc * w[:, None, None]).transpose(0, 2, 1))  # (n, 6, 2)
    JpT = np.ascontiguousarray((Jp * w[:, None, None]).transpose(0, 2, 1))  # (n, 3, 2)
    r = res[:, :, None]
    Hcc = np.asarray(prob.sum_by_frame @ (JcT @ Jc).reshape(n, 36)).reshape(F, 6, 6)
    gc = np.asarray(prob.sum_by_frame @ (JcT @ r).reshape(n, 6))
    Hpp = np.asarray(prob.sum_by_point @ (JpT @ Jp).reshape(n, 9)).reshape(P, 3, 3)
    gp = np.asarray(prob.sum_by_point @ (JpT @ r).reshape(n, 3))
    Bcp = (JcT @ Jp).reshape(n, 18)
    Pm = prob.Pm
    Hcp = np.asarray(prob.sum_by_pair @ Bcp).reshape(Pm, F, 6, 3)  # several keyframes: (point, frame) blocks
    Hcs = np.asarray(prob.sum_by_single @ Bcp).reshape(P - Pm, 6, 3)  # one keyframe: one block each
    # Marquardt damping on the diagonals (scale-free: poses and points have different units)
    for H, m in ((Hcc, 6), (Hpp, 3)):
        i = np.arange(m)
        H[:, i, i] = H[:, i, i] * (1 + lam) + 1e-9
    Hpp_inv = _inv3(Hpp)
    Y = Hcp @ Hpp_inv[:Pm, None]  # Hcp Hpp^-1, (Pm, F, 6, 3)
    S = -(Y.transpose(1, 2, 0, 3).reshape(6 * F, 3 * Pm) @ Hcp.reshape(Pm, F * 6, 3).transpose(0, 2, 1).reshape(3 * Pm, 6 * F))
    Ys = Hcs @ Hpp_inv[Pm:]  # (Ps, 6, 3)
    own = np.asarray(prob.frame_of_single @ (Ys @ Hcs.transpose(0, 2, 1)).reshape(-1, 36)).reshape(F, 6, 6)
    for k in range(F):
        S[6 * k:6 * k + 6, 6 * k:6 * k + 6] += Hcc[k] - own[k]
    reduced = (Y @ gp[:Pm, None, :, None])[..., 0].sum(0) + np.asarray(prob.frame_of_single @ (Ys @ gp[Pm:, :, None])[..., 0])
    rhs = -(gc - reduced).ravel()
    dc = np.zeros(6 * F)
    dc[6:] = np.linalg.solve(S[6:, 6:], rhs[6:])  # frame 0 is the gauge
    dc = dc.reshape(F, 6)
    HcT_dc = np.concatenate([(Hcp.transpose(0, 1, 3, 2) @ dc[None, :, :, None])[..., 0].sum(1),
                             (Hcs.transpose(0, 2, 1) @ dc[prob.single_frame][:, :, None])[..., 0]])  # (P, 3)
    dp = (Hpp_inv @ (-gp - HcT_dc)[:, :, None])[:, :, 0]
    return dc, dp


def _apply(R, t, X, dc, dp):
    R2 = Rotation.from_rotvec(dc[:, :3]).as_matrix() @ R
    return R2, t + dc[:, 3:], X + dp


def motion_at(twist: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A rolling shutter's first-order camera motion: for twists (n, 6) = (angular, linear velocity
    in the camera frame, per second) and row times ``tau`` (n,) seconds from the frame's pose,
    (Rd (n, 3, 3), td (n, 3)) with X_cam(tau) = Rd @ X_cam + td."""
    tw = np.broadcast_to(np.asarray(twist, float), (len(tau), 6))
    tau = np.asarray(tau, float)[:, None]
    return Rotation.from_rotvec(tw[:, :3] * tau).as_matrix(), tw[:, 3:] * tau


def refine_pose(K: np.ndarray, T_cw: np.ndarray, X: np.ndarray, uv: np.ndarray, motion=None,
                iterations: int = 6, huber_px: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton on one world-to-camera pose from 2-D/3-D matches, each seen through its row's
    ``motion`` (``motion_at``): the rolling-shutter form of OpenCV's solvePnPRefineLM. Returns the
    pose and the final reprojection errors (px)."""
    n = len(X)
    prob = _Problem(K, 0.0, np.zeros(n, int), np.arange(n), uv, uv, np.zeros(n, bool), motion=motion)
    R, t, Xa = T_cw[None, :3, :3].copy(), T_cw[None, :3, 3].copy(), np.asarray(X, float)
    err = np.linalg.norm(prob.residuals(R, t, Xa), axis=1)
    for _ in range(iterations):
        res, Jc, _ = prob.linearise(R, t, Xa)
        w = _huber(np.linalg.norm(res, axis=1), huber_px)
        J = Jc.reshape(-1, 6) * np.repeat(w, 2)[:, None]
        H = J.T @ Jc.reshape(-1, 6) + 1e-9 * np.eye(6)
        d = np.linalg.solve(H, -(J.T @ res.ravel()))
        R2 = Rotation.from_rotvec(d[:3]).as_matrix() @ R[0]
        t2 = t[0] + d[3:]
        err2 = np.linalg.norm(prob.residuals(R2[None], t2[None], Xa), axis=1)
        if _robust_cost(err2, np.ones(n), huber_px) >= _robust_cost(err, np.ones(n), huber_px):
            break
        R, t, err = R2[None], t2[None], err2
        if np.abs(d).max() < 1e-7:
            break
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R[0], t[0]
    return out, err


def bundle_adjust(K: np.ndarray, baseline: float, poses_cw: np.ndarray, points: np.ndarray,
                  obs_frame: np.ndarray, obs_point: np.ndarray, uv_left: np.ndarray, uv_right: np.ndarray,
                  has_right: np.ndarray, reject_px: float = 3.0, rounds: int = 2, iterations: int = 4,
                  huber_px: float = 1.0, tol: float = 1e-4, motion=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Adjust (F, 4, 4) world-to-camera poses (the first fixed) and (P, 3) points.

    Observations: frame index, point index, left pixel, right pixel (valid where has_right);
    ``motion``: each observation's rolling-shutter motion (``motion_at``), or None (a global
    shutter). A point needs two observations (two keyframes, or one stereo pair) to take part;
    the others are returned as they came. Returns the poses, the points and each observation's
    final left reprojection error (px).
    """
    with _BLAS.limit(limits=1, user_api="blas"):
        return _bundle_adjust(K, baseline, poses_cw, points, obs_frame, obs_point, uv_left, uv_right, has_right,
                              reject_px, rounds, iterations, huber_px, tol, motion)


def _bundle_adjust(K, baseline, poses_cw, points, obs_frame, obs_point, uv_left, uv_right, has_right,
                   reject_px, rounds, iterations, huber_px, tol, motion=None):
    F = len(poses_cw)
    X_all = np.asarray(points, float).copy()
    # only points with two observations take part (two keyframes, or one stereo pair),
    # renumbered 0..P-1: the solve is sized by them
    n_frames = np.bincount(obs_point, minlength=len(X_all))  # left observations: one per keyframe
    n_obs = n_frames + np.bincount(obs_point[has_right], minlength=len(X_all))
    multi = n_frames >= 2  # these come first: points 0..Pm-1 couple cameras
    used = np.concatenate([np.flatnonzero(multi), np.flatnonzero(~multi & (n_obs >= 2))])
    Pm = int(multi.sum())
    new_id = np.full(len(X_all), -1)
    new_id[used] = np.arange(len(used))
    take = new_id[obs_point] >= 0
    P = len(used)
    prob = _Problem(K, baseline, obs_frame[take], new_id[obs_point[take]], uv_left[take], uv_right[take],
                    has_right[take], F, P, Pm, None if motion is None else (motion[0][take], motion[1][take]))
    R, t, X = poses_cw[:, :3, :3].copy(), poses_cw[:, :3, 3].copy(), X_all[used]
    active = np.ones(len(prob.f), bool)
    for _ in range(rounds):
        if not active.any() or F < 2:
            break
        lam = 1e-4
        err = np.linalg.norm(prob.residuals(R, t, X), axis=1)
        cost = _robust_cost(err, active, huber_px)
        for _ in range(iterations):
            res, Jc, Jp = prob.linearise(R, t, X)
            w = _huber(np.linalg.norm(res, axis=1), huber_px) * active
            dc, dp = _solve_step(prob, res, Jc, Jp, w, F, P, lam)
            R2, t2, X2 = _apply(R, t, X, dc, dp)
            err2 = np.linalg.norm(prob.residuals(R2, t2, X2), axis=1)
            cost2 = _robust_cost(err2, active, huber_px)
            if np.isfinite(cost2) and cost2 < cost:
                converged = cost - cost2 < tol * cost
                R, t, X, cost, err = R2, t2, X2, cost2, err2
                lam = max(lam / 10, 1e-7)
                if converged:
                    break
            else:
                lam *= 10
        # a point's observations go together: a mover is wrong in every view
        bad = np.bincount(prob.p, err > reject_px, P) > 0
        active = active & ~bad[prob.p]
    out = np.tile(np.eye(4), (F, 1, 1))
    out[:, :3, :3], out[:, :3, 3] = R, t
    X_all[used] = X
    everything = _Problem(K, baseline, obs_frame, obs_point, uv_left, uv_right, np.zeros(len(obs_frame), bool),
                          motion=motion)
    left_err = np.linalg.norm(everything.residuals(R, t, X_all), axis=1)
    return out, X_all, left_err
