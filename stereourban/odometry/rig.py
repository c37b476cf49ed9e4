"""The stereo rig's self-calibration from the walk: one bundle adjustment of a whole tracked
segment in which the right lens's residual rotation (what is left after rectify's fit) is an
unknown shared by every keyframe.

Why: with the baseline along x, the epipolar fit of rectify barely sees a rotation about the
vertical axis, yet that yaw is a disparity offset of about f * yaw pixels, and every stereo depth
is off by about yaw * z / B (0.001 degrees is 0.14 % of scale at 5 m). Over a walk the offset
shows: near points fix the scale through the known baseline, far points' disparities disagree
with their temporal parallax unless the offset is right. The windowed BA of the VO cannot see
this (a window spans 2 m of walking); the segment's BA does.

The problem: the keyframes' world-to-camera poses (the first held: the gauge), the points seen
from two keyframes or more, and the rotation w = (x, y, z) of the right lens (a right observation
is of exp(w) (X_cam - B e_x)), with a Gaussian prior of ``prior_deg`` on each angle around the
rectify fit, weighed against the pixels' noise (their residuals' variance). Levenberg-Marquardt
on the Schur complement, as the windowed BA, but sparse in the (point, keyframe) blocks since a
segment has hundreds of keyframes.

What it states: w's covariance (the inverse of the reduced normal matrix, scaled by the residuals'
variance and ``sigma_inflation``) and the scale's standard deviation it implies: the variance of
the least-squares scale of the keyframe centres, from the joint covariance, so the uncertainty of
the yaw and that of the stereo depths both enter. Each is the larger of that textbook figure and
the same clustered by point (a sandwich): a point's stereo error persists over the frames that
see it, which the textbook figure counts as independent. Where the data cannot tell (a standing
clip, a featureless corridor), the posterior yaw is no surer than the prior: the status is
"kept", the VO's own poses stand and no correction is invented.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .ba import BLAS, huber, robust_cost
from .rig_system import System, centre_scale, centres, scale_gradient, solve


@dataclass
class RigFit:
    """One segment's self-calibration. ``rotvec``: the right lens's rotation after the rectify fit
    (rad; x pitch, y yaw, z roll), ``cov`` its covariance (rad^2); ``poses_cw``: the refined
    keyframe poses (F, 4, 4), ``points``: the refined points (all, (P, 3))."""

    status: str  # "refined" or "kept"
    why: str
    rotvec: np.ndarray
    cov: np.ndarray
    scale_sigma_pct: float
    scale_change_pct: float  # the refined keyframe centres' scale against the VO's, minus 1 (%)
    poses_cw: np.ndarray
    points: np.ndarray
    frames: int  # frames in the fit: keyframes and the frames between them it observed
    points_used: int
    observations: int
    reproj_px: float
    seconds: float = 0.0
    frames_used: np.ndarray | None = None  # (F,) bool: the frames in the fit (an optional one may be left out)
    readout_scale_pct: float = 0.0  # the scale's change with the readout's share moved by half (add_readout_error)
    cluster_ratio: float = 1.0  # the scale sigma clustered by point over the textbook one (at least 1)
    # the scale's change (%) and the rotation's (rad) with the cross-check window's stereo matches
    # in place of the fit's (one linear step; ``check``): in the stated uncertainty
    matcher_scale_pct: float = 0.0
    matcher_rotvec: np.ndarray | None = None

    @property
    def sigma_deg(self) -> np.ndarray:
        return np.degrees(np.sqrt(np.maximum(np.diag(self.cov), 0.0)))

    def add_readout_error(self, half: "RigFit") -> None:
        """Fold the rolling-shutter model's own error into the stated uncertainty: how far the scale
        and the yaw move when the fit's observations are re-timed by half the readout more or less
        (``half``: the same fit so). The covariance holds the pixels' noise only, and on the
        benchmark's beds the fit re-timed by the whole readout comes out low (``rig_readout_share``)."""
        self.seconds += half.seconds
        if self.status != "refined" or half.status != "refined":
            return
        self.readout_scale_pct = float(half.scale_change_pct - self.scale_change_pct)
        self.scale_sigma_pct = float(np.hypot(self.scale_sigma_pct, self.readout_scale_pct))
        self.cov = self.cov.copy()
        self.cov[1, 1] += float(half.rotvec[1] - self.rotvec[1]) ** 2

    def record(self) -> dict:
        """The contract's rig.json fields (degrees, percent) and the figures behind them."""
        return {"status": self.status, "why": self.why, **rotation_fields(self.rotvec, self.cov),
                "scale_sigma_pct": round(float(self.scale_sigma_pct), 4) if np.isfinite(self.scale_sigma_pct) else None,
                "scale_change_pct": round(float(self.scale_change_pct), 4),
                "readout_scale_pct": round(float(self.readout_scale_pct), 4),
                "matcher_scale_pct": round(float(self.matcher_scale_pct), 4),
                "matcher_yaw_deg": round(float(np.degrees(self.matcher_rotvec[1])), 6)
                if self.matcher_rotvec is not None else None,
                "cluster_ratio": round(float(self.cluster_ratio), 3), "frames": self.frames,
                "points": self.points_used, "observations": self.observations,
                "reproj_px": round(float(self.reproj_px), 4)}  # no wall time: outputs are the same on every run


def rotation_fields(rotvec: np.ndarray, cov: np.ndarray) -> dict:
    """A lens rotation (rad, x pitch, y yaw, z roll) and its covariance as rig.json's angles and
    standard deviations, degrees."""
    deg, sd = np.degrees(rotvec), np.degrees(np.sqrt(np.maximum(np.diag(cov), 0.0)))
    return {"pitch_deg": round(float(deg[0]), 6), "yaw_deg": round(float(deg[1]), 6), "roll_deg": round(float(deg[2]), 6),
            "pitch_sigma_deg": round(float(sd[0]), 6), "yaw_sigma_deg": round(float(sd[1]), 6),
            "roll_sigma_deg": round(float(sd[2]), 6)}


def self_calibrate(K: np.ndarray, baseline: float, poses_cw: np.ndarray, points: np.ndarray, obs_frame: np.ndarray,
                   obs_point: np.ndarray, uv_left: np.ndarray, uv_right: np.ndarray, has_right: np.ndarray,
                   motion=None, optional: np.ndarray | None = None, check=None, prior_deg: float = 0.01,
                   prior_mean: np.ndarray | None = None, sigma_inflation: float = 1.0, refined_ratio: float = 0.5,
                   max_points: int = 40000, min_disparity_px: float = 3.0, min_path_m: float = 2.0,
                   min_keyframe_obs: int = 10, min_optional_obs: int = 40, max_scale_sigma_pct: float = 2.0,
                   huber_px: float = 1.0, reject_px: float = 3.0, point_reject: float = 1e-3, rounds: int = 2,
                   iterations: int = 20, tol_rad: float = 2e-7, tol_scale: float = 1e-5) -> RigFit:
    """Adjust a segment's keyframes (world-to-camera (F, 4, 4), the first fixed), its points and
    the right lens's rotation together; observations as ``ba.bundle_adjust`` takes them.
    ``prior_mean``: the rotation's prior (rad, default none: the rectify fit), ``prior_deg`` its
    standard deviation per angle; ``min_disparity_px``: the creating disparity a point needs to
    enter (below); ``min_path_m``: the least walk (keyframe centres) that can tell anything;
    ``min_keyframe_obs``: the fewest observations a keyframe needs in the fit, else nothing holds
    the segment's chain there (a streamed walk's keyframes after a blur keep a handful);
    ``max_scale_sigma_pct``: a fit whose scale is less sure than this is kept (the tracks break:
    the prior's 0.01 degrees alone is about 1.3 %); ``point_reject``: after a round, a point
    leaves the fit when its squared errors together (each clipped at ``reject_px``) are less
    likely than this under the residuals' noise (chi-square, two degrees of freedom an
    observation less the point's three; 0: off), as any with one error over ``reject_px`` does: a
    track that slid along its surface keeps every error small and moves the yaw;
    ``optional`` (F,) bool: frames that are left out (their poses returned as given) when they
    keep fewer than ``min_optional_obs`` (frames between keyframes: with few observations their
    pose floats, and so the stated scale, which is that of every frame's centre);
    ``check``: (uv_right, has_right) of a second stereo matcher for the same observations: the
    solution's first-order move with them in place of ``uv_right`` joins the stated uncertainty
    (a window matcher's lean toward a nearer surface is a bias the noise's covariance does not
    hold, and which window leans less depends on the footage). The status is "refined" when the
    posterior yaw's standard deviation is below ``refined_ratio`` of the prior's, else "kept" (the
    VO's poses returned). Levenberg-Marquardt stops when a step moves the rig's angles by less than
    ``tol_rad`` and the scale by less than ``tol_scale``."""
    t0 = time.perf_counter()
    with BLAS.limit(limits=1, user_api="blas"):
        poses_cw = np.asarray(poses_cw, float)
        used = np.ones(len(poses_cw), bool)
        if optional is not None:
            take = select_observations(len(points), obs_frame, obs_point, uv_left, uv_right, has_right, min_disparity_px,
                           max_points)[3]
            few = np.bincount(obs_frame[take], minlength=len(used)) < max(min_keyframe_obs, min_optional_obs)
            used &= ~(np.asarray(optional, bool) & few)
        keep_obs = used[obs_frame]
        remap = np.cumsum(used) - 1
        mo = None if motion is None else (motion[0][keep_obs], motion[1][keep_obs])
        ck = None if check is None else (np.asarray(check[0], float)[keep_obs], np.asarray(check[1], bool)[keep_obs])
        fit = _self_calibrate(K, baseline, poses_cw[used], np.asarray(points, float), remap[obs_frame[keep_obs]],
                              obs_point[keep_obs], uv_left[keep_obs], uv_right[keep_obs], has_right[keep_obs], mo, ck,
                              prior_deg, prior_mean, sigma_inflation, refined_ratio, max_points, min_disparity_px,
                              min_path_m, min_keyframe_obs, max_scale_sigma_pct, huber_px, reject_px, point_reject,
                              rounds, iterations, tol_rad, tol_scale)
    if not used.all():
        full = poses_cw.copy()
        full[used] = fit.poses_cw
        fit.poses_cw = full
    fit.frames_used = used
    fit.seconds = time.perf_counter() - t0
    return fit


def _kept(why, poses_cw, points, prior_rad, prior_mean, F, P=0, n=0, reproj=float("nan"), cov=None,
          scale_sigma=float("nan")):
    """A fit that leaves the segment as the VO made it: the prior's rotation and (unless the
    solve gave one) the prior's covariance."""
    cov = np.eye(3) * prior_rad**2 if cov is None else cov
    return RigFit("kept", why, np.zeros(3) if prior_mean is None else np.asarray(prior_mean, float), cov, scale_sigma, 0.0,
                  poses_cw, points, F, P, n, reproj)


def select_observations(n_points, obs_frame, obs_point, uv_left, uv_right, has_right, min_disparity_px, max_points):
    """The observations the fit takes: (each point's first frame, the points taken, their new ids
    (-1: out), the observations taken, which of them have a right match that counts)."""
    first = np.full(n_points, np.iinfo(np.int64).max)  # each point's first keyframe
    np.minimum.at(first, obs_point, obs_frame)
    is_first = obs_frame == first[obs_point]
    d0 = np.full(n_points, -np.inf)
    made = is_first & has_right
    d0[obs_point[made]] = uv_left[made, 0] - uv_right[made, 0]
    ok = d0[obs_point] >= min_disparity_px
    has_right = has_right & ~is_first
    # of those, the points seen from two keyframes or more (a one-keyframe point adds nothing to
    # the rig: its depth absorbs any disparity offset), at most max_points, the longest tracks first
    n_frames = np.bincount(obs_point[ok], minlength=n_points)
    n_right = np.bincount(obs_point[ok & has_right], minlength=n_points)
    cand = np.flatnonzero((n_frames >= 2) & (n_frames + n_right >= 3))
    if len(cand) > max_points:
        order = np.lexsort((cand, -n_frames[cand]))  # deterministic: longest first, then by id
        cand = np.sort(cand[order[:max_points]])
    new_id = np.full(n_points, -1)
    new_id[cand] = np.arange(len(cand))
    take = ok & (new_id[obs_point] >= 0)
    return first, cand, new_id, take, has_right


def _self_calibrate(K, baseline, poses_cw, points, obs_frame, obs_point, uv_left, uv_right, has_right, motion,
                    check, prior_deg, prior_mean, sigma_inflation, refined_ratio, max_points, min_disparity_px, min_path_m,
                    min_keyframe_obs, max_scale_sigma_pct, huber_px, reject_px, point_reject, rounds, iterations,
                    tol_rad, tol_scale) -> RigFit:
    F = len(poses_cw)
    prior_rad = np.radians(prior_deg)
    w0 = np.zeros(3) if prior_mean is None else np.asarray(prior_mean, float)
    if F < 3:
        return _kept(f"{F} keyframes: too short to tell", poses_cw, points, prior_rad, prior_mean, F)
    path = float(np.linalg.norm(np.diff(centres(poses_cw[:, :3, :3], poses_cw[:, :3, 3]), axis=0), axis=1).sum())
    if path < min_path_m:  # standing, or turning on the spot: no parallax sets the depths apart from the offset
        return _kept(f"the camera moved {path:.1f} m (< {min_path_m:g} m): no parallax to tell the yaw from",
                     poses_cw, points, prior_rad, prior_mean, F)
    # A point enters the VO's map by a stereo match of more than its min_disparity_px, and later
    # matches over that cut are kept: near the cut the kept disparities are biased high (noise
    # decides which survive), as if the lens had a yaw (measured: -0.005 degrees on the clean
    # beds). So the fit takes only points created at ``min_disparity_px`` or more here (walking
    # forward, their later disparities only grow, far above the VO's cut) and never the creating
    # match itself, which the selection conditions.
    first, cand, new_id, take, has_right = select_observations(len(points), obs_frame, obs_point, uv_left, uv_right, has_right,
                                                   min_disparity_px, max_points)
    P = len(cand)
    if P < 50:
        return _kept(f"{P} points seen from two keyframes: too few to tell", poses_cw, points, prior_rad, prior_mean, F, P)
    per_kf = np.bincount(obs_frame[take], minlength=F)
    weak = int(np.argmin(per_kf[1:])) + 1  # the gauge keyframe is held anyway
    if per_kf[weak] < min_keyframe_obs:  # its pose would float (measured: a 0.4 % ATE became 2.5 %)
        return _kept(f"frame {weak} of {F} has {per_kf[weak]} observations in the fit (< {min_keyframe_obs}): "
                     "nothing holds the segment together there", poses_cw, points, prior_rad, prior_mean, F, P)
    mo = None if motion is None else (motion[0][take], motion[1][take])
    sysm = System(K, baseline, obs_frame[take], new_id[obs_point[take]], uv_left[take], uv_right[take],
                   has_right[take], F, P, mo)
    prob = sysm.prob
    R, t, X = poses_cw[:, :3, :3].copy(), poses_cw[:, :3, 3].copy(), points[cand].copy()
    rot = Rotation.from_rotvec(w0).as_matrix()
    unknowns = 6 * (F - 1) + 3 * P + 3

    def prior_info(err, active):
        # the residuals are pixels, the prior angles: its information is the pixel noise's variance
        # over the prior's (unit-pixel weights made a 0.01 degree prior act like 0.003 at 0.3 px of
        # noise and pulled the yaw a fifth of the way back to rectify's fit on exact observations)
        return np.eye(3) * _pixel_variance(err, active, huber_px, unknowns) / prior_rad**2

    prob.right_rot = rot
    err = np.linalg.norm(prob.residuals(R, t, X), axis=1)

    def cost_of(R, t, X, rot, active):
        prob.right_rot = rot
        err = np.linalg.norm(prob.residuals(R, t, X), axis=1)
        dw = Rotation.from_matrix(rot).as_rotvec() - w0
        return robust_cost(err, active, huber_px) + 0.5 * float(dw @ info @ dw), err

    keep = np.r_[np.zeros(6, bool), np.ones(6 * F - 3, bool)]  # frame 0 is the gauge
    active = np.ones(sysm.n, bool)
    for _ in range(rounds):
        info = prior_info(err, active)  # the noise of the observations left in
        lam = 1e-5
        cost, err = cost_of(R, t, X, rot, active)
        for _ in range(iterations):
            w = huber(err, huber_px) * active
            res, N = sysm.normal(R, t, X, rot, w)
            dw = Rotation.from_matrix(rot).as_rotvec() - w0
            A, b, Hpp_inv = sysm.reduced(N, lam, info, info @ dw)
            x = np.zeros(6 * F + 3)
            x[keep] = solve(A, keep, b[keep])
            dc, dg = x[:6 * F].reshape(F, 6), x[6 * F:]
            dp = sysm.back_substitute(N, Hpp_inv, dc, dg)
            R2 = Rotation.from_rotvec(dc[:, :3]).as_matrix() @ R
            t2, X2, rot2 = t + dc[:, 3:], X + dp, Rotation.from_rotvec(dg).as_matrix() @ rot
            cost2, err2 = cost_of(R2, t2, X2, rot2, active)
            if np.isfinite(cost2) and cost2 < cost:
                # the scale-yaw direction is flat (a 1-sigma move changes the cost by a few 1e-6 of it),
                # so a cost-change stop ends early there: stop on the step itself, the rig's and
                # the scale's (what the clip states; a long clip's last frames can bend on slowly)
                done = np.abs(dg).max() < tol_rad and abs(scale_gradient(R, t) @ dc.ravel()) < tol_scale
                R, t, X, rot, cost, err = R2, t2, X2, rot2, cost2, err2
                # the damping falls and rises gently: by tens, a 48 s clip's steps went back and
                # forth between a rejected Gauss-Newton step and a damped one (the scale-yaw
                # direction's curvature is about 1e-6 of the diagonal's, so a damped step hardly
                # moves along it) and stopped 0.0008 degrees short of the optimum
                lam = max(lam / 3, 1e-7)
                if done and lam < 1e-5:  # (a heavily damped step is small for that alone)
                    break
            else:
                lam *= 4
        bad = np.bincount(prob.p, err > reject_px, P) > 0
        if point_reject > 0:  # a point whose squared errors, all together, the noise does not explain
            from scipy.stats import chi2

            var = _pixel_variance(err, active, huber_px, unknowns)
            dof = np.maximum(2.0 * np.bincount(prob.p, active, P) - 3.0, 1.0)
            bad |= np.bincount(prob.p, active * np.minimum(err, reject_px) ** 2, P) / var > chi2.isf(point_reject, dof)
        if not (active & bad[prob.p]).any():
            break
        active &= ~bad[prob.p]
    # the covariance at the solution: the reduced system's inverse (the gauge left out), scaled by
    # the weighted residuals' variance per degree of freedom
    w = huber(err, huber_px) * active
    _, N = sysm.normal(R, t, X, rot, w)
    var = _pixel_variance(err, active, huber_px, unknowns)
    A, _, Hpp_inv = sysm.reduced(N, 0.0, np.eye(3) * var / prior_rad**2, np.zeros(3))
    g = np.concatenate([scale_gradient(R, t)[6:], np.zeros(3)])  # the rig's angles: no direct part
    # only the rig's block of the inverse and g^T A^-1 g are needed: four solves, no inverse
    rhs = np.zeros((int(keep.sum()), 4 + (check is not None)))
    rhs[-3:, :3] = np.eye(3)
    rhs[:, 3] = g
    if check is not None:  # and the step the cross-check's right matches would take the solution by
        rhs[:, 4] = sysm.rhs_of(N, Hpp_inv, _match_change(sysm, uv_right[take], has_right[take], check[0][take],
                                                          check[1][take], huber_px))[keep]
    sol = solve(A, keep, rhs)
    textbook = var * np.append(np.diag(sol[-3:, :3]), g @ sol[:, 3])  # variances: the three angles, the scale
    # the same four variances clustered by point (a sandwich, A^-1 M A^-1): a point's stereo error
    # persists over the frames that see it (the LK window's share of a nearer surface or a
    # slant), which the textbook covariance counts as independent every frame
    dirs = np.zeros((6 * F + 3, 4))
    dirs[keep] = sol[:, :4]
    clustered = np.sum(sysm.cluster_scores(N, Hpp_inv, dirs) ** 2, axis=0)
    # the larger of the two per quantity (the sandwich can fall short of the noise on few points)
    ratio = np.sqrt(np.maximum(clustered / np.maximum(textbook, 1e-300), 1.0))
    cov = sigma_inflation**2 * var * sol[-3:, :3] * np.outer(ratio[:3], ratio[:3])
    cov = 0.5 * (cov + cov.T)
    scale_sigma = 100.0 * sigma_inflation * float(np.sqrt(max(textbook[3], 0.0))) * float(ratio[3])
    cluster_ratio = float(ratio[3])
    out = np.tile(np.eye(4), (F, 1, 1))
    out[:, :3, :3], out[:, :3, 3] = R, t
    rotvec = Rotation.from_matrix(rot).as_rotvec()
    reproj = float(np.median(err[active])) if active.any() else float("nan")
    post, prior_sd = float(np.sqrt(cov[1, 1])), float(prior_rad)
    if not scale_sigma <= max_scale_sigma_pct:  # worse than the prior's yaw alone (0.01 deg: ~1.3 %)
        return _kept(f"the fit does not hold the walk's scale together: {scale_sigma:.3g} % at one sigma (> "
                     f"{max_scale_sigma_pct:g} %; the tracks break somewhere)", poses_cw, points, prior_rad, prior_mean,
                     F, P, int(active.sum()), reproj)
    if not post < refined_ratio * prior_sd:
        return _kept(f"the walk does not tell the yaw: {np.degrees(post):.4f} deg after, {prior_deg:g} deg before",
                     poses_cw, points, prior_rad, prior_mean, F, P, int(active.sum()), reproj,
                     cov=np.diag(np.maximum(np.diag(cov), prior_rad**2)), scale_sigma=scale_sigma)
    X_all = points.copy()
    X_all[cand] = X
    # the points left out keep their place in their first keyframe's camera
    rest = np.setdiff1d(np.arange(len(points)), cand)
    rest = rest[first[rest] < len(poses_cw)]  # (a point without an observation stays as it is)
    if len(rest):
        f = first[rest]
        Xc = (poses_cw[f, :3, :3] @ points[rest][:, :, None])[:, :, 0] + poses_cw[f, :3, 3]
        X_all[rest] = ((Xc - t[f])[:, None, :] @ R[f])[:, 0, :]
    change = 100.0 * (centre_scale(out, poses_cw) - 1.0)
    fit = RigFit("refined", f"{P} points over {F} frames", rotvec, cov, scale_sigma, change, out, X_all, F, P,
                 int(active.sum()), reproj, cluster_ratio=cluster_ratio)
    if check is not None:  # the matchers' disagreement: a systematic share of the stated uncertainty
        fit.matcher_rotvec, fit.matcher_scale_pct = sol[-3:, 4].copy(), 100.0 * float(g @ sol[:, 4])
        fit.cov = cov + np.outer(fit.matcher_rotvec, fit.matcher_rotvec)
        fit.scale_sigma_pct = float(np.hypot(scale_sigma, fit.matcher_scale_pct))
    return fit


def _match_change(sysm: System, uv_right, has_right, uv_check, has_check, huber_px: float) -> np.ndarray:
    """The residuals' change (n, 2) with the cross-check's right matches in place of the fit's:
    the right rows both matchers found within ``huber_px`` of each other (a larger gap is a
    mismatch of one of them, not a window's lean), zero elsewhere."""
    r = np.flatnonzero(has_right)  # the Problem's right rows, in order
    du = uv_check[r] - uv_right[r]
    ok = has_check[r] & (np.abs(du).max(axis=1) <= huber_px)
    e = np.zeros((sysm.n, 2))
    e[sysm.prob.n_left + np.flatnonzero(ok)] = -du[ok]  # a residual is the projection minus the pixel
    return e


def _pixel_variance(err: np.ndarray, active: np.ndarray, huber_px: float, unknowns: int) -> float:
    """The observations' noise variance per pixel coordinate (px^2): their Huber-weighted squared
    errors per degree of freedom."""
    w = huber(err, huber_px) * active
    return float(np.sum(w * err**2)) / max(2 * int(active.sum()) - unknowns, 1)


def combine(fits: list[RigFit]) -> tuple[np.ndarray, np.ndarray]:
    """The rig of several segments of one clip: the inverse-variance mean of their refined
    rotations and its covariance."""
    use = [f for f in fits if f.status == "refined"]
    if not use:
        return np.zeros(3), fits[0].cov if fits else np.eye(3)
    info = sum(np.linalg.inv(f.cov) for f in use)
    cov = np.linalg.inv(info)
    return cov @ sum(np.linalg.inv(f.cov) @ f.rotvec for f in use), cov


def disparity_offset(K: np.ndarray, rotvec: np.ndarray, width: int, height: int) -> np.ndarray:
    """The horizontal shift (px, (H, W)) the right lens's rotation adds to each left pixel's
    right match: the measured disparity plus this is the rectified one. A rotation moves a ray
    whatever its depth, so the field is that of the homography K exp(w) K^-1 (taken at the left
    pixel: it varies by a thousandth of a pixel over a disparity)."""
    H = K @ Rotation.from_rotvec(rotvec).as_matrix() @ np.linalg.inv(K)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    p = np.stack([u, v, np.ones_like(u)], -1) @ H.T
    return (p[..., 0] / p[..., 2] - u).astype(np.float32)
