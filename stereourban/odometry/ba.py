"""Windowed stereo bundle adjustment: Levenberg-Marquardt on the Schur complement.

Unknowns: the world-to-camera poses of the window's keyframes, as small updates
``R = exp(dtheta) R0``, ``t = t0 + dt`` (the first keyframe is held fixed: it fixes the gauge),
and the world points they observe. Residuals: each observation's reprojection error in the
left view and, where the point was matched across the pair, in the right view (the right
camera sits at +baseline along x of the rectified left camera). The right view ties each
point's depth to the known baseline, so the adjusted trajectory stays metric.

Why hand-written: a window has ~6 keyframes and ~2000 points, so the normal equations are a
tiny 6F x 6F camera system once the points (independent 3 x 3 blocks) are eliminated. Solving
that directly costs milliseconds, where a general sparse solver (scipy's least_squares) took
about a second per window. Only points seen from two keyframes or more enter the solve: a point
seen from one keyframe (a stereo pair, most of the window's points) has residuals that depend
on its place in that camera alone, so it adds nothing to the cameras and moves with its own.
Huber weights keep movers and mismatches from dragging the fit; between rounds, observations
more than ``reject_px`` off leave the problem.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation
from threadpoolctl import ThreadpoolController

# The camera system's one GEMM is (6F x 3P) @ (3P x 6F): big enough that OpenBLAS wakes its
# threads, small enough that they only spin against the decoder, OpenCV and the other stage
# workers (measured: 2-3x slower than one thread on 2 busy cores).
BLAS = ThreadpoolController()


class Problem:
    """Observations stacked as rows: the left views, then the right views (x shifted by B).
    ``rows[k]``: the rows of frame k (per-frame products are small GEMMs); ``sum_by_*``: 0/1
    sparse matrices that add per-observation blocks up per point and per (point, frame) pair."""

    def __init__(self, K, baseline, obs_frame, obs_point, uv_left, uv_right, has_right, F=0, P=0, motion=None,
                 pairs: bool = True):
        """``F``, ``P``: the frame and point counts, to build ``sum_by_point`` and (``pairs``)
        ``sum_by_pair``, whose P * F rows suit a window, not a whole segment (odometry/rig.py
        sums its pairs itself)."""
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
        # the right lens's residual rotation after rectify's fit (the rig's self-calibration,
        # odometry/rig.py): a right observation is of R_right (X_cam - B e_x); None: none
        self.right_rot: np.ndarray | None = None
        order = np.argsort(self.f, kind="stable")
        cuts = np.searchsorted(self.f[order], np.arange(int(self.f.max(initial=-1)) + 2))
        self.rows = [order[a:b] for a, b in zip(cuts[:-1], cuts[1:])]
        if F and P:
            n, ones, cols = len(self.f), np.ones(len(self.f)), np.arange(len(self.f))
            self.sum_by_point = csr_matrix((ones, (self.p, cols)), shape=(P, n))
            if pairs:
                self.sum_by_pair = csr_matrix((ones, (self.p * F + self.f, cols)), shape=(P * F, n))

    def camera_points(self, R, t, X):
        """Each observation's point in its (row's) camera, before the right view's shift: (R X, X_cam)."""
        Xp = X[self.p]
        if len(self.rows) == 1:  # one camera (a pose refinement): no gathering
            RX = Xp @ R[0].T
            Xc = RX + t[0]
        else:
            RX = np.empty_like(Xp)
            for k, rows in enumerate(self.rows):
                RX[rows] = Xp[rows] @ R[k].T
            Xc = RX + t[self.f]
        if self.motion is not None:  # M @ Xc row by row, as three products (faster than batched matmul)
            M = self.motion[0]
            Xc = M[:, :, 0] * Xc[:, :1] + M[:, :, 1] * Xc[:, 1:2] + M[:, :, 2] * Xc[:, 2:] + self.motion[1]
        return RX, Xc

    def _residuals(self, Xc) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Pixel residuals (n, 2) and the projected points' coordinates x, y, z in their view."""
        x, y = Xc[:, 0] - self.shift, Xc[:, 1]
        if self.right_rot is not None:
            r = slice(self.n_left, None)
            Y = np.stack([x[r], y[r], Xc[r, 2]], 1) @ self.right_rot.T
            x, y, z = x.copy(), y.copy(), Xc[:, 2].copy()
            x[r], y[r], z[r] = Y[:, 0], Y[:, 1], Y[:, 2]
            z = np.maximum(z, 1e-6)
        else:
            z = np.maximum(Xc[:, 2], 1e-6)
        return np.stack([self.fx * x / z + self.cx, self.fy * y / z + self.cy], 1) - self.uv, x, y, z

    def residuals(self, R, t, X) -> np.ndarray:
        return self._residuals(self.camera_points(R, t, X)[1])[0]

    def linearise(self, R, t, X, points: bool = True, projected: bool = False):
        """Residuals (n, 2) and their Jacobians by the pose update (n, 2, 6) and (``points``) by
        the point (n, 2, 3); with ``projected`` also d pixel / d projected point (n, 2, 3) and
        the projected points (n, 3). A right lens's small rotation is left out of the Jacobians
        (1e-4 rad: it changes the steps by that share, not where they converge)."""
        RX, Xc = self.camera_points(R, t, X)
        res, x, y, z = self._residuals(Xc)
        n = len(z)
        # d pixel / d camera point: rows (a, 0, c) and (0, b, d); through a rolling shutter's M,
        # (a M0 + c M2) and (b M1 + d M2) with Mi M's rows
        a, b = self.fx / z, self.fy / z
        c, d = -a * x / z, -b * y / z
        J = np.zeros((n, 2, 3))
        if self.motion is None:
            J[:, 0, 0], J[:, 0, 2], J[:, 1, 1], J[:, 1, 2] = a, c, b, d
        else:
            M = self.motion[0]
            J[:, 0] = a[:, None] * M[:, 0] + c[:, None] * M[:, 2]
            J[:, 1] = b[:, None] * M[:, 1] + d[:, None] * M[:, 2]
        # d exp(dtheta) R X / d dtheta = -[R X]x
        Jc = np.empty((n, 2, 6))
        Jc[:, :, :3] = rotation_jacobian(RX, J)
        Jc[:, :, 3:] = J
        Jp = None
        if points:
            Jp = np.empty_like(J)
            for k, rows in enumerate(self.rows):
                Jp[rows] = (J[rows].reshape(-1, 3) @ R[k]).reshape(-1, 2, 3)
        if not projected:
            return res, Jc, Jp
        Jproj = np.zeros((n, 2, 3))
        Jproj[:, 0, 0], Jproj[:, 0, 2], Jproj[:, 1, 1], Jproj[:, 1, 2] = a, c, b, d
        return res, Jc, Jp, Jproj, np.stack([x, y, z], 1)


def rotation_jacobian(v: np.ndarray, J: np.ndarray) -> np.ndarray:
    """d pixel / d dtheta of pixels J = d pixel / d v (n, 2, 3) at points v (n, 3) rotated as
    exp(dtheta) v: J @ -[v]x, and a @ -[v]x = v x a, row by row (n, 2, 3)."""
    v = v[:, None, :]
    out = np.empty(J.shape)
    out[..., 0] = v[..., 1] * J[..., 2] - v[..., 2] * J[..., 1]
    out[..., 1] = v[..., 2] * J[..., 0] - v[..., 0] * J[..., 2]
    out[..., 2] = v[..., 0] * J[..., 1] - v[..., 1] * J[..., 0]
    return out


def inv3(H: np.ndarray) -> np.ndarray:
    """Inverses of (P, 3, 3) symmetric matrices by cofactors (a few times faster than LAPACK per block)."""
    a, b, c, d, e, f = H[:, 0, 0], H[:, 0, 1], H[:, 0, 2], H[:, 1, 1], H[:, 1, 2], H[:, 2, 2]
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * A + b * B + c * C
    out = np.stack([A, B, C, B, D, E, C, E, F], 1).reshape(-1, 3, 3)
    return out / det[:, None, None]


def huber(err: np.ndarray, k: float) -> np.ndarray:
    return np.where(err <= k, 1.0, k / np.maximum(err, 1e-12))


def robust_cost(err: np.ndarray, w_active: np.ndarray | float, k: float) -> float:
    rho = np.where(err <= k, 0.5 * err**2, k * (err - 0.5 * k))
    return float(np.sum(rho * w_active))


def _solve_step(prob: Problem, res, Jc, Jp, w, F, P, lam):
    """One damped Gauss-Newton step: eliminate the points, solve the camera system, back-substitute."""
    n = len(w)
    Jw = Jc * w[:, None, None]
    Hcc, gc = np.empty((F, 6, 6)), np.empty((F, 6))
    for k, rows in enumerate(prob.rows):  # per camera: one (2m x 6) GEMM
        A = Jw[rows].reshape(-1, 6)
        Hcc[k], gc[k] = A.T @ Jc[rows].reshape(-1, 6), A.T @ res[rows].ravel()
    Jpw = Jp * w[:, None, None]
    Hpp = np.asarray(prob.sum_by_point @ (Jpw[:, 0, :, None] * Jp[:, 0, None, :] + Jpw[:, 1, :, None] * Jp[:, 1, None, :])
                     .reshape(n, 9)).reshape(P, 3, 3)
    gp = np.asarray(prob.sum_by_point @ (Jpw[:, 0] * res[:, :1] + Jpw[:, 1] * res[:, 1:]))
    Bcp = (np.ascontiguousarray(Jw.transpose(0, 2, 1)) @ Jp).reshape(n, 18)  # batched: faster than broadcasting here
    Hcp = np.asarray(prob.sum_by_pair @ Bcp).reshape(P, F * 6, 3)  # (point, frame) blocks
    # Marquardt damping on the diagonals (scale-free: poses and points have different units)
    for H, m in ((Hcc, 6), (Hpp, 3)):
        i = np.arange(m)
        H[:, i, i] = H[:, i, i] * (1 + lam) + 1e-9
    Hpp_inv = inv3(Hpp)
    Y = (Hcp @ Hpp_inv).transpose(1, 0, 2).reshape(6 * F, 3 * P)  # Hcp Hpp^-1
    S = -(Y @ Hcp.transpose(1, 0, 2).reshape(6 * F, 3 * P).T)
    for k in range(F):
        S[6 * k:6 * k + 6, 6 * k:6 * k + 6] += Hcc[k]
    rhs = -(gc.ravel() - Y @ gp.ravel())
    dc = np.zeros(6 * F)
    dc[6:] = np.linalg.solve(S[6:, 6:], rhs[6:])  # frame 0 is the gauge
    dp = (Hpp_inv @ (-gp - np.tensordot(Hcp, dc, axes=([1], [0])))[:, :, None])[:, :, 0]
    return dc.reshape(F, 6), dp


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
                iterations: int = 8, huber_px: float = 1.0, tol: float = 5e-5) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton on one world-to-camera pose from 2-D/3-D matches, each seen through its row's
    ``motion`` (``motion_at``): the rolling-shutter form of OpenCV's solvePnPRefineLM. ``motion``
    may be a function of the pose (a motion that is itself the difference to a neighbouring pose):
    it is then re-derived at every step, a fixed-point iteration. Stops when a step moves the
    pose by less than ``tol`` (rad, m; 5e-5 rad is 0.02 px at f = 320 px: the Huber reweighting
    converges linearly, by about 3x a step). Returns the pose and the final reprojection errors (px)."""
    n = len(X)
    of = motion if callable(motion) else (lambda T: motion)
    prob = Problem(K, 0.0, np.zeros(n, int), np.arange(n), uv, uv, np.zeros(n, bool), motion=of(T_cw))
    R, t, Xa = T_cw[None, :3, :3].copy(), T_cw[None, :3, 3].copy(), np.asarray(X, float)
    err = np.linalg.norm(prob.residuals(R, t, Xa), axis=1)
    cost = robust_cost(err, 1.0, huber_px)
    T2 = np.eye(4)
    for _ in range(iterations):
        res, Jc, _ = prob.linearise(R, t, Xa, points=False)
        w = huber(np.linalg.norm(res, axis=1), huber_px)
        J = Jc.reshape(-1, 6) * np.repeat(w, 2)[:, None]
        H = J.T @ Jc.reshape(-1, 6) + 1e-9 * np.eye(6)
        d = np.linalg.solve(H, -(J.T @ res.ravel()))
        T2[:3, :3], T2[:3, 3] = Rotation.from_rotvec(d[:3]).as_matrix() @ R[0], t[0] + d[3:]
        if callable(motion):  # the cost is then that of (pose, its motion): still one function of the pose
            prob.motion = of(T2)
        err2 = np.linalg.norm(prob.residuals(T2[None, :3, :3], T2[None, :3, 3], Xa), axis=1)
        cost2 = robust_cost(err2, 1.0, huber_px)
        if cost2 >= cost:  # err stays the accepted pose's
            break
        R, t, err, cost = T2[None, :3, :3].copy(), T2[None, :3, 3].copy(), err2, cost2
        if np.abs(d).max() < tol:
            break
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R[0], t[0]
    return out, err


def bundle_adjust(K: np.ndarray, baseline: float, poses_cw: np.ndarray, points: np.ndarray,
                  obs_frame: np.ndarray, obs_point: np.ndarray, uv_left: np.ndarray, uv_right: np.ndarray,
                  has_right: np.ndarray, reject_px: float = 3.0, rounds: int = 2, iterations: int = 4,
                  huber_px: float = 1.0, tol: float = 1e-3, motion=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Adjust (F, 4, 4) world-to-camera poses (the first fixed) and (P, 3) points.

    Observations: frame index, point index, left pixel, right pixel (valid where has_right);
    ``motion``: each observation's rolling-shutter motion (``motion_at``), or None (a global
    shutter). Points seen from two keyframes or more are adjusted; those seen from one (a stereo
    pair) keep their place in their camera as it moves; the others are returned as they came.
    A round ends when an iteration lowers the cost by less than ``tol`` of it (1e-3: the poses
    are then within 0.05 mm of the converged ones). Returns the poses, the points and each observation's final left
    reprojection error (px).
    """
    with BLAS.limit(limits=1, user_api="blas"):
        return _bundle_adjust(K, baseline, poses_cw, points, obs_frame, obs_point, uv_left, uv_right, has_right,
                              reject_px, rounds, iterations, huber_px, tol, motion)


def _bundle_adjust(K, baseline, poses_cw, points, obs_frame, obs_point, uv_left, uv_right, has_right,
                   reject_px, rounds, iterations, huber_px, tol, motion=None):
    F = len(poses_cw)
    X_all = np.asarray(points, float).copy()
    # Only points seen from two keyframes or more take part, renumbered 0..P-1. A point seen from
    # one keyframe (a stereo pair) has a reprojection error that depends on its place in that
    # camera only: it adds nothing to the cameras (its Schur block is zero) and moves with its
    # camera, rigidly, after the solve; two thirds of a window's points are of this kind.
    n_frames = np.bincount(obs_point, minlength=len(X_all))  # left observations: one per keyframe
    n_obs = n_frames + np.bincount(obs_point[has_right], minlength=len(X_all))
    used = np.flatnonzero(n_frames >= 2)
    single = (n_frames == 1) & (n_obs >= 2)
    new_id = np.full(len(X_all), -1)
    new_id[used] = np.arange(len(used))
    take = new_id[obs_point] >= 0
    P = len(used)
    R, t = poses_cw[:, :3, :3].copy(), poses_cw[:, :3, 3].copy()
    if P and F >= 2:
        prob = Problem(K, baseline, obs_frame[take], new_id[obs_point[take]], uv_left[take], uv_right[take],
                        has_right[take], F, P, None if motion is None else (motion[0][take], motion[1][take]))
        X = X_all[used]
        active = np.ones(len(prob.f), bool)
        for _ in range(rounds):
            if not active.any():
                break
            lam = 1e-4
            err = np.linalg.norm(prob.residuals(R, t, X), axis=1)
            cost = robust_cost(err, active, huber_px)
            for _ in range(iterations):
                res, Jc, Jp = prob.linearise(R, t, X)
                w = huber(np.linalg.norm(res, axis=1), huber_px) * active
                dc, dp = _solve_step(prob, res, Jc, Jp, w, F, P, lam)
                R2, t2, X2 = _apply(R, t, X, dc, dp)
                err2 = np.linalg.norm(prob.residuals(R2, t2, X2), axis=1)
                cost2 = robust_cost(err2, active, huber_px)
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
            if not (active & bad[prob.p]).any():
                break  # nothing left the problem: another round would solve the same one
            active = active & ~bad[prob.p]
        X_all[used] = X
        # the one-keyframe points keep their place in their camera (the VO moves a new stereo point
        # from its row's time to its keyframe's pose itself: StereoVO._place_new)
        sel = np.flatnonzero(single[obs_point])
        pts, f = obs_point[sel], obs_frame[sel]
        Xc = (poses_cw[f, :3, :3] @ X_all[pts][:, :, None])[:, :, 0] + poses_cw[f, :3, 3]
        X_all[pts] = ((Xc - t[f])[:, None, :] @ R[f])[:, 0, :]
    out = np.tile(np.eye(4), (F, 1, 1))
    out[:, :3, :3], out[:, :3, 3] = R, t
    everything = Problem(K, baseline, obs_frame, obs_point, uv_left, uv_right, np.zeros(len(obs_frame), bool),
                          motion=motion)
    left_err = np.linalg.norm(everything.residuals(R, t, X_all), axis=1)
    return out, X_all, left_err
