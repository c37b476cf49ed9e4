"""The rig's self-calibration (odometry/rig.py): the right lens's residual yaw found from a walk's
own observations, the scale it fixes, an honest uncertainty, and no correction where the data
cannot tell."""

import json

import numpy as np
from scipy.spatial.transform import Rotation

from stereourban.odometry.rig import disparity_offset, self_calibrate

K = np.array([[320.0, 0, 320], [0, 320, 240], [0, 0, 1]])
B = 0.063


def _walk(rng, true_w, step_m=0.45, F=24, P=2500, noise_px=0.08, track=6, sway_m=0.05,
          turn_rad=0.012):
    """Keyframes walking down a street (facades at +-6 m, the ground, the street's far end), each
    point tracked over ``track`` keyframes from a random start; the right view rotated by true_w."""
    T = []
    for k in range(F):
        R = Rotation.from_euler("y", turn_rad * k).as_matrix()
        c = np.array([sway_m * np.sin(k / 4), 0.0, step_m * k])
        Tcw = np.eye(4)
        Tcw[:3, :3], Tcw[:3, 3] = R.T, -R.T @ c
        T.append(Tcw)
    T = np.array(T)
    X = np.stack([rng.choice([-6.0, 6.0], P) + rng.normal(0, 0.3, P), rng.uniform(-3, 1.6, P),
                  rng.uniform(4, 45, P) + step_m * F / 2], 1)
    start = rng.integers(0, F - 2, P)
    Rr = Rotation.from_rotvec(true_w).as_matrix()
    of, op, ul, ur = [], [], [], []
    for k in range(F):
        Xc = X @ T[k, :3, :3].T + T[k, :3, 3]
        u = Xc[:, :2] / Xc[:, 2:] * 320 + [320, 240]
        Y = (Xc - [B, 0, 0]) @ Rr.T
        v = Y[:, :2] / Y[:, 2:] * 320 + [320, 240]
        ok = (Xc[:, 2] > 1) & (u[:, 0] > 0) & (u[:, 0] < 640) & (u[:, 1] > 0) & (u[:, 1] < 480)
        idx = np.flatnonzero(ok & (start <= k) & (k < start + track))
        of.append(np.full(len(idx), k))
        op.append(idx)
        ul.append(u[idx] + rng.normal(0, noise_px, (len(idx), 2)))
        ur.append(v[idx] + rng.normal(0, noise_px, (len(idx), 2)))
    of, op, ul, ur = map(np.concatenate, (of, op, ul, ur))
    return T, X, of, op, ul, ur, np.ones(len(of), bool)


def _scaled(T, X, s):
    """The walk as a VO with a scale error s would have it (centres and points scaled)."""
    T0 = T.copy()
    for k in range(len(T)):
        c = -T[k, :3, :3].T @ T[k, :3, 3]
        T0[k, :3, 3] = -T[k, :3, :3] @ (c * s)
    return T0, X * s


def _scale_vs(T_est, T_true):
    c = -np.einsum("fji,fj->fi", T_est[:, :3, :3], T_est[:, :3, 3])
    ct = -np.einsum("fji,fj->fi", T_true[:, :3, :3], T_true[:, :3, 3])
    return 100 * ((c * ct).sum() / (ct * ct).sum() - 1)


def test_the_yaw_is_found_and_the_scale_fixed_within_the_stated_uncertainty():
    rng = np.random.default_rng(3)
    true_w = np.radians([0.001, 0.004, -0.002])
    T, X, of, op, ul, ur, hr = _walk(rng, true_w)
    T0, X0 = _scaled(T, X, 1.006)  # what a yaw of 0.004 degrees does to a VO's scale, about
    fit = self_calibrate(K, B, T0, X0, of, op, ul, ur, hr, min_disparity_px=0.0)
    assert fit.status == "refined", fit.why
    err = np.degrees(fit.rotvec - true_w)
    assert abs(err[1]) < 3 * fit.sigma_deg[1] and fit.sigma_deg[1] < 0.001, (err, fit.sigma_deg)
    scale = _scale_vs(fit.poses_cw, T)
    assert abs(scale) < 3 * fit.scale_sigma_pct and fit.scale_sigma_pct < 0.3, (scale, fit.scale_sigma_pct)
    assert abs(fit.scale_change_pct - (100 / 1.006 - 100)) < 3 * fit.scale_sigma_pct
    rec = fit.record()
    assert {"status", "yaw_deg", "pitch_deg", "roll_deg", "yaw_sigma_deg", "scale_sigma_pct"} <= set(rec)
    json.dumps(rec)  # plain numbers


def test_a_standing_camera_cannot_tell_the_yaw_and_the_fit_is_kept():
    # (standing still: every depth can absorb a disparity offset; nothing else sees it)
    rng = np.random.default_rng(4)
    T, X, of, op, ul, ur, hr = _walk(rng, np.radians([0.0, 0.004, 0.0]), step_m=0.0, sway_m=0.0, turn_rad=0.0)  # standing
    fit = self_calibrate(K, B, T, X, of, op, ul, ur, hr, min_disparity_px=0.0)
    assert fit.status == "kept" and "no parallax" in fit.why, fit.why
    assert np.array_equal(fit.poses_cw, T) and np.all(fit.rotvec == 0)  # nothing invented
    assert fit.sigma_deg[1] >= 0.005  # no surer than the prior


def test_a_keyframe_nothing_holds_keeps_the_vo_poses():
    rng = np.random.default_rng(5)
    T, X, of, op, ul, ur, hr = _walk(rng, np.radians([0.0, 0.004, 0.0]))
    lost = of == 10  # a keyframe whose matches all fell below the fit's disparity cut (a streamed walk's)
    fit = self_calibrate(K, B, T, X, *(a[~lost] for a in (of, op, ul, ur, hr)), min_disparity_px=0.0)
    assert fit.status == "kept" and "frame 10 of 24 has 0 observations" in fit.why, fit.why
    assert np.array_equal(fit.poses_cw, T) and fit.record()["scale_sigma_pct"] is None  # plain JSON: no NaN
    # the same frame between keyframes (optional, as the VO's observed frames are) is left out instead
    optional = np.zeros(len(T), bool)
    optional[[5, 10]] = True
    fit = self_calibrate(K, B, T, X, *(a[~lost] for a in (of, op, ul, ur, hr)), optional=optional, min_disparity_px=0.0)
    assert fit.status == "refined", fit.why
    assert fit.frames_used.tolist() == [k != 10 for k in range(len(T))] and fit.record()["frames"] == len(T) - 1
    assert np.array_equal(fit.poses_cw[10], T[10]) and not np.array_equal(fit.poses_cw[5], T[5])


def test_the_disparity_offset_is_the_right_views_shift_by_the_lens_rotation():
    w = np.radians([0.0, 0.01, 0.0])
    off = disparity_offset(K, w, 640, 480)
    # at the centre a yaw moves the right view by fx * yaw, twice that at the edge of a 90-degree view
    assert np.isclose(off[240, 320], 320 * w[1], rtol=1e-3)
    assert np.isclose(off[240, 0], 2 * 320 * w[1], rtol=2e-2)
    # a point seen by the rotated right lens: its measured disparity plus the offset is the true one
    X = np.array([1.0, 0.3, 7.0])
    ul = K @ X / X[2]
    Y = Rotation.from_rotvec(w).as_matrix() @ (X - [B, 0, 0])
    ur = K @ Y / Y[2]
    d_meas = ul[0] - ur[0]
    assert np.isclose(d_meas + off[int(round(ul[1])), int(round(ul[0]))], 320 * B / 7.0, atol=2e-3)


def test_a_walk_whose_tracks_break_is_kept_not_refined_with_a_floating_scale():
    """After a break (no point seen on both sides, no stereo after it: a streamed walk's blurred
    second), the second half's scale is free: the fit says so and keeps the VO's poses."""
    rng = np.random.default_rng(6)
    T, X, of, op, ul, ur, hr = _walk(rng, np.radians([0.0, 0.004, 0.0]))
    first_side = np.zeros(len(X), bool)
    first_side[op[of < 12]] = True
    keep = (of < 12) | ~first_side[op]  # the points seen before frame 12 are never seen after it
    first = np.full(len(X), len(T))
    np.minimum.at(first, op[keep], of[keep])
    hr = hr & ((of < 12) | (of == first[op]))  # and after it no stereo but the creating match (left out)
    fit = self_calibrate(K, B, T, X, *(a[keep] for a in (of, op, ul, ur, hr)), min_disparity_px=0.0)
    assert fit.status == "kept" and "does not hold the walk's scale together" in fit.why, fit.why
    assert np.array_equal(fit.poses_cw, T)


def test_a_stereo_error_each_point_keeps_over_its_frames_is_in_the_stated_uncertainty():
    # A window matcher's error at a point (a nearer surface or a slant inside the LK window)
    # persists over every frame that sees it: counted as independent per frame, the textbook
    # sigma is too small for the scatter of the fits; clustered by point, it is not.
    z_scale, z_yaw, ratios = [], [], []
    for seed in range(6):
        rng = np.random.default_rng(100 + seed)
        true_w = np.radians([0.0, 0.003, 0.0])
        T, X, of, op, ul, ur, hr = _walk(rng, true_w, noise_px=0.03, track=12, P=1500)
        ur[:, 0] += rng.normal(0, 0.06, len(X))[op]  # each point's own persistent disparity error
        fit = self_calibrate(K, B, T, X, of, op, ul, ur, hr, min_disparity_px=0.0)
        assert fit.status == "refined", fit.why
        z_scale.append(_scale_vs(fit.poses_cw, T) / fit.scale_sigma_pct)
        z_yaw.append(np.degrees(fit.rotvec[1] - true_w[1]) / fit.sigma_deg[1])
        ratios.append(fit.cluster_ratio)
    assert min(ratios) > 1.5, ratios  # the textbook sigma would be a third too small or worse
    # the stated sigma matches the fits' scatter (six draws: an rms of 1 within a factor of two)
    assert 0.4 < np.sqrt(np.mean(np.square(z_scale))) < 1.6, z_scale
    assert 0.4 < np.sqrt(np.mean(np.square(z_yaw))) < 1.6, z_yaw
    # with independent noise alone the two agree
    rng = np.random.default_rng(99)
    T, X, of, op, ul, ur, hr = _walk(rng, np.radians([0.0, 0.003, 0.0]), noise_px=0.08)
    assert self_calibrate(K, B, T, X, of, op, ul, ur, hr, min_disparity_px=0.0).cluster_ratio < 1.2


def test_a_bias_of_the_fits_stereo_matcher_that_a_second_window_does_not_share_is_in_the_stated_uncertainty():
    # A window matcher's lean toward nearer surfaces reads far disparities large, on every point
    # alike: a bias, which the noise's covariance (clustered or not) does not hold. The fit
    # re-weighs its solution with a second matcher's right matches (one linear step) and states
    # the scale's move with the noise's sigma.
    rng = np.random.default_rng(7)
    true_w = np.radians([0.0, 0.003, 0.0])
    T, X, of, op, ul, ur, hr = _walk(rng, true_w, noise_px=0.05)
    z = np.einsum("nj,nij->ni", X[op], T[of, :3, :3])[:, 2] + T[of, 2, 3]
    lean = ur.copy()
    lean[:, 0] -= 0.006 * (z > 15)  # far points' disparities 0.006 px too large: 0.6 % of a 20 m point's 1 px
    noise_only = self_calibrate(K, B, T, X, of, op, ul, lean, hr, min_disparity_px=0.0)
    fit = self_calibrate(K, B, T, X, of, op, ul, lean, hr, check=(ur, hr), min_disparity_px=0.0)
    other = self_calibrate(K, B, T, X, of, op, ul, ur, hr, min_disparity_px=0.0)
    assert fit.status == noise_only.status == other.status == "refined", (fit.why, other.why)
    err = _scale_vs(fit.poses_cw, T)
    assert abs(err) > 2 * noise_only.scale_sigma_pct, (err, noise_only.scale_sigma_pct)  # the noise's sigma misses it
    assert abs(err) < 2 * fit.scale_sigma_pct, (err, fit.scale_sigma_pct)
    assert np.array_equal(fit.poses_cw, noise_only.poses_cw)  # the check states, it does not correct
    # the linear step is the refit's move with the other matches
    refit = _scale_vs(other.poses_cw, T) - err
    assert abs(fit.matcher_scale_pct - refit) < 0.15 * abs(refit), (fit.matcher_scale_pct, refit)
    dyaw = np.degrees(other.rotvec[1] - fit.rotvec[1])
    assert abs(np.degrees(fit.matcher_rotvec[1]) - dyaw) < 0.1 * abs(dyaw), (fit.record()["matcher_yaw_deg"], dyaw)
    assert fit.sigma_deg[1] > abs(dyaw) and fit.record()["matcher_scale_pct"] == round(fit.matcher_scale_pct, 4)
    # the same matches as the check: nothing to add
    same = self_calibrate(K, B, T, X, of, op, ul, lean, hr, check=(lean, hr), min_disparity_px=0.0)
    assert same.matcher_scale_pct == 0.0 and same.scale_sigma_pct == noise_only.scale_sigma_pct


def test_tracks_that_slide_along_their_surface_are_left_out_by_their_errors_together():
    # A track that slides (a tenth of the points here, 0.2-0.5 px a keyframe in any direction, its
    # right match with it) keeps every error under the 3 px cut, and the slides pull the yaw: on
    # the 48 s selfcal beds they are half of the worst walk's yaw error. The chi-square test on
    # each point's errors together leaves them out, and on clean tracks it leaves out nothing.
    rng = np.random.default_rng(201)
    true_w = np.radians([0.0, 0.003, 0.0])
    T, X, of, op, ul, ur, hr = _walk(rng, true_w, track=12)
    first = np.full(len(X), len(T))
    np.minimum.at(first, op, of)
    slides = rng.random(len(X)) < 0.1
    way = rng.normal(size=(len(X), 2))
    way *= (rng.uniform(0.2, 0.5, len(X)) * slides / np.linalg.norm(way, axis=1))[:, None]
    shift = (of - first[op])[:, None] * way[op]
    off = self_calibrate(K, B, T, X, of, op, ul + shift, ur + shift, hr, min_disparity_px=0.0, point_reject=0.0)
    on = self_calibrate(K, B, T, X, of, op, ul + shift, ur + shift, hr, min_disparity_px=0.0, point_reject=1e-3)
    assert off.status == on.status == "refined", (off.why, on.why)
    err_off, err_on = (abs(np.degrees(f.rotvec[1] - true_w[1])) for f in (off, on))
    assert err_off > 2.5 * off.sigma_deg[1] and err_on < err_off / 2, (err_off, err_on, off.sigma_deg[1])
    assert abs(_scale_vs(on.poses_cw, T)) < abs(_scale_vs(off.poses_cw, T)) / 2
    # what it leaves out is the slides (most of their observations, hardly any other)
    slid_obs = int(slides[op].sum() + (slides[op] & hr).sum())
    assert 0.85 * slid_obs < off.observations - on.observations < 1.05 * slid_obs, (off.observations - on.observations, slid_obs)
    clean = self_calibrate(K, B, T, X, of, op, ul, ur, hr, min_disparity_px=0.0, point_reject=1e-3)
    clean_off = self_calibrate(K, B, T, X, of, op, ul, ur, hr, min_disparity_px=0.0, point_reject=0.0)
    assert clean_off.observations - clean.observations < 0.005 * clean_off.observations


def _bobbing_poses(t):
    """World-to-camera poses at times t of a walker (1.3 m/s, turning slowly) whose head bobs and
    pitches with each 1.9 Hz step and sways and yaws with every second one."""
    t = np.asarray(t, float)
    step = 2 * np.pi * 1.9 * t
    yaw, pitch = 0.1 * t + 0.02 * np.sin(step / 2), 0.01 * np.sin(step + 0.8)
    R = Rotation.from_euler("yx", np.stack([yaw, pitch], 1)).as_matrix()  # camera to world
    c = np.stack([13.0 * (1 - np.cos(0.1 * t)) + 0.022 * np.sin(step / 2), 0.022 * np.cos(step), 13.0 * np.sin(0.1 * t)], 1)
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = R.transpose(0, 2, 1)
    T[:, :3, 3] = -np.einsum("nji,nj->ni", R, c)
    return T


def _rolling_walk(rng, readout_s, seconds=8.0, hz=10.0, P=12000):
    """The bobbing walk's frames at ``hz`` through a rolling shutter: each observation made at
    its own row's time (the pose there), both eyes reading a row together. Returns the frame
    times, their (middle-row) poses, the points and the observations with their row times."""
    ts = np.arange(0, seconds, 1 / hz)
    T = _bobbing_poses(ts)
    wc = np.linalg.inv(T)
    k = rng.integers(0, len(ts), P)  # each point is first seen from frame k: facades 4 m aside, 2-25 m ahead
    ahead = np.stack([rng.choice([-4.0, 4.0], P) + rng.normal(0, 0.3, P), rng.uniform(-1.6, 3, P), rng.uniform(2, 25, P)], 1)
    X = wc[k, :3, 3] + np.einsum("nij,nj->ni", wc[k, :3, :3], ahead)
    last = k + rng.integers(3, 12, P)

    def project(Xc):
        return Xc[:, :2] / np.maximum(Xc[:, 2:], 1e-3) * K[0, 0] + K[:2, 2]

    of, op, ul, ur, tau = [], [], [], [], []
    for f in range(len(ts)):
        uv = project(X @ T[f, :3, :3].T + T[f, :3, 3])
        idx = np.flatnonzero((np.abs(uv - K[:2, 2]) < K[:2, 2]).all(1) & (k <= f) & (f < last))
        uv = uv[idx]
        for _ in range(4):  # the row a point is seen in sets its time, which moves it
            dt = readout_s * (uv[:, 1] - K[1, 2]) / (2 * K[1, 2])
            Tt = _bobbing_poses(ts[f] + dt)
            Xc = np.einsum("nij,nj->ni", Tt[:, :3, :3], X[idx]) + Tt[:, :3, 3]
            uv = project(Xc)
        of.append(np.full(len(idx), f))
        op.append(idx)
        ul.append(uv)
        ur.append(project(Xc - [B, 0, 0]))
        tau.append(dt)
    return ts, T, X, *map(np.concatenate, (of, op, ul, ur, tau))


def test_the_rows_motion_is_read_off_the_trajectory_not_the_neighbours_difference():
    # At 10 Hz a walker's 1.9 Hz step bob is under-read by a quarter by the central difference of
    # a frame's two neighbours, and the self-calibration takes the unmodelled share of the rows'
    # motion for a disparity offset (a yaw). The trajectory's polynomial through four frames
    # either side, at each row's time, leaves the fit where the exact motions do.
    from stereourban.odometry.ba import motion_at
    from stereourban.odometry.rolling_shutter import log_twist, motion_along

    rng = np.random.default_rng(8)
    ts, T, X, of, op, ul, ur, tau = _rolling_walk(rng, 0.030)
    ul, ur = ul + rng.normal(0, 0.03, ul.shape), ur + rng.normal(0, 0.03, ur.shape)
    D = _bobbing_poses(ts[of] + tau) @ np.linalg.inv(T[of])  # each row's true motion
    along = motion_along(ts, T, of, tau)
    inner = (of >= 4) & (of < len(ts) - 4)  # (the first and last frames have neighbours on one side only)
    assert np.abs(along[1][inner] - D[inner, :3, 3]).max() < 5e-5  # m, at rows 15 ms from the middle
    central = motion_at(np.array([log_twist(T[i + 1] @ np.linalg.inv(T[i - 1]), ts[i + 1] - ts[i - 1])
                                  for i in np.clip(of, 1, len(ts) - 2)]), tau)
    assert np.abs(central[1][inner] - D[inner, :3, 3]).max() > 5e-4
    fits = {}
    for name, motion in (("exact", (D[:, :3, :3], D[:, :3, 3])), ("along", along), ("central", central)):
        fits[name] = self_calibrate(K, B, T, X, of, op, ul, ur, np.ones(len(of), bool), motion=motion,
                                    min_disparity_px=3.0)
        assert fits[name].status == "refined", fits[name].why
    yaw = {n: np.degrees(f.rotvec[1]) for n, f in fits.items()}
    scale = {n: _scale_vs(f.poses_cw, T) for n, f in fits.items()}
    # measured: 0.00004 degrees and 0.02 % from the exact motions' fit; the central difference 0.0019 and 0.36 %
    assert abs(yaw["along"] - yaw["exact"]) < 0.0002 and abs(scale["along"] - scale["exact"]) < 0.05, (yaw, scale)
    assert abs(yaw["central"] - yaw["exact"]) > 0.0008 and abs(scale["central"] - scale["exact"]) > 0.12, (yaw, scale)


def test_the_stages_rig_settings_are_the_fits_own_defaults():
    # a library user calling self_calibrate gets what the pipeline runs (no two defaults that disagree)
    import inspect

    from stereourban.stages.odometry import OdometryConfig, rig_settings

    params = inspect.signature(self_calibrate).parameters
    assert {k: params[k].default for k in rig_settings(OdometryConfig())} == rig_settings(OdometryConfig())
