"""What the self-calibrated yaw error is made of (issue 27), on the selfcal beds themselves.

The stereo_bias section asks what the VO's scale bias is made of on beds without a misalignment;
this one asks it of the rig fit on the selfcal beds (each with its lens misalignment), by exact
truth: the bed's scene is ray cast from the rectified left pinhole (``Pinhole``: the camera
model rectify writes) at every frame the fit sees, so each observation's depth is the scene's,
at the left pixel the VO tracked (not a range map's pixel, nor only every tenth frame). From it:

- the right match each observation should have had (the truth's residual rotation applied): the
  stereo matches' errors, their mean far from any depth edge (8 px or more) and on a background
  within 4 px of a nearer surface (a window matcher leans toward the nearer surface);
- each point's true path: its first observation's ray at the true depth, a world point by the
  true pose, projected into every later frame: the left tracks' drift by the track's age;
- the rig fit run again with those observations exact: the right matches only (``right``), the
  left tracks only with each right match moved with its left pixel so the measured disparity is
  kept (``left``), both (``both``; a track that slid more than 3 px from its truth, a mover or a
  point at an edge keeps its measured values), and only the observations with a truth, all
  exact (``pure``: must give the truth's yaw, which checks the truth and the fit);
- on every eighth frame, the stereo matches again with LK windows of 5-21 px, the right view
  brightness-matched as the VO does, raw, and with the renderer's eye gain (1.035) divided out:
  far from edges, whether the error depends on the window and on the photometry; of the fit's
  own matches far from edges, those on the ground and those on upright surfaces;
- on every twelfth frame, the rectified left and right cameras rendered straight as pinhole
  views, matched to the pipeline's rectified views: where the far matches' offset is made
  (between the equirect eyes and the pinhole views, or in the matcher on any render).

Walks: the four selfcal walks that are not mirrored (a mirrored walk's images are flipped renders
of the mirrored world), clean, 12 s and 48 s. About a minute a 12 s walk, 7-8 min a 48 s one.
"""

from __future__ import annotations

import json
import time

import numpy as np

WALKS = ("turn-41", "crowd-42", "scurve-44", "straight-46")
CONDITIONS = ("clean", "clean48")
SLID_PX = 3.0  # a track farther than this from its truth slid or moved: kept as measured
EYE_GAIN = 1.035  # the renderer's right eye exposes this much brighter (synth/video.py)


def _pairs_at(frames: list, fps: float, wanted) -> dict:
    """The (left, right) views of the source frames ``wanted``, by source frame."""
    wanted = set(np.asarray(wanted).tolist())
    return {int(round(t * fps)): (left, right) for t, left, right in frames if int(round(t * fps)) in wanted}


def _depth_flags(inv_z: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, ...]:
    """At left pixels ``uv`` of a frame's exact 1/z map: 1/z (bilinear: exact on a plane, whose
    1/z is affine in the pixel), the distance to the nearest depth edge (a 5 % jump of 1/z between
    neighbours; px), whether a nearer surface is within 8 px (the point is its background), and
    1/z's relative change a pixel down (the ground's is positive, an upright surface's about 0)."""
    import cv2

    H, W = inv_z.shape
    p = uv.astype(np.float32)
    iz = cv2.remap(inv_z, p[:, :1], p[:, 1:], cv2.INTER_LINEAR).ravel()
    jump = np.zeros((H, W), bool)
    jx = np.abs(np.diff(inv_z, axis=1)) > 0.05 * np.minimum(inv_z[:, 1:], inv_z[:, :-1]) + 1e-4
    jy = np.abs(np.diff(inv_z, axis=0)) > 0.05 * np.minimum(inv_z[1:], inv_z[:-1]) + 1e-4
    jump[:, 1:] |= jx
    jump[:, :-1] |= jx
    jump[1:] |= jy
    jump[:-1] |= jy
    dist = cv2.distanceTransform((~jump).astype(np.uint8), cv2.DIST_L2, 5)
    iu = np.clip(np.round(p[:, 0]).astype(int), 0, W - 1)
    iv = np.clip(np.round(p[:, 1]).astype(int), 0, H - 1)
    k = 8
    pad = np.pad(inv_z, k, mode="edge")
    near = np.max([pad[iv + k + dy, iu + k + dx] for dy in range(-k, k + 1, 2) for dx in range(-k, k + 1, 2)], axis=0)
    down = cv2.remap(cv2.Sobel(inv_z, cv2.CV_32F, 0, 1, ksize=3) / 8, p[:, :1], p[:, 1:], cv2.INTER_LINEAR).ravel()
    return iz, dist[iv, iu], near > 1.05 * inv_z[iv, iu], down / np.maximum(iz, 1e-6)


def attribute(walk: str, condition: str) -> dict:
    """One bed: the VO, the truth of every observation the rig fit takes, the fits with parts of
    it exact, the matches' and tracks' errors."""
    from scipy.spatial.transform import Rotation

    from benchmarks import selfcal
    from benchmarks.nuisances import track
    from stereourban.clips import RectifiedClip
    from stereourban.geometry.camera import Pinhole
    from stereourban.odometry.rig import select_observations, self_calibrate
    from stereourban.odometry.stereo_vo import StereoVO
    from stereourban.stages.odometry import OdometryConfig, camera_of, rig_settings
    from stereourban.synth.render import Renderer
    from stereourban.synth.video import SynthConfig, make_scene, trajectory
    from stereourban.video.image import match_brightness, track_lk

    kw, mis = selfcal.WALKS[walk]
    cfg = SynthConfig(**{**selfcal.BASE, **selfcal.CONDITIONS[condition]}, **kw, misalignment_deg=mis)
    if cfg.mirror or cfg.rolling_shutter_ms:
        raise ValueError(f"{walk}-{condition}: only unmirrored global-shutter beds have this truth")
    clip_dir, gt = selfcal.bed(walk, condition)
    clip = RectifiedClip(clip_dir)
    cal = clip.calib
    K, row_time = camera_of(cal)
    B, f = float(cal["baseline_m"]), float(K[0, 0])
    frames = [(t, left, right) for _, t, left, right in clip.pairs(gray=True)]
    ocfg = OdometryConfig()
    vo = StereoVO(K, B, ocfg, row_time=row_time)
    t0 = time.perf_counter()
    track(vo, frames)
    vo_s = time.perf_counter() - t0
    # the fit's inputs, as StereoVO.self_calibrate builds them (a global shutter: no motion)
    kfs, poses = vo.rig_frames()
    ids, of, op, ul, ur, hr = vo.observations(kfs, window=vo.s.rig_stereo_window)
    optional = np.array([k.extra for k in kfs])
    settings = rig_settings(ocfg)
    truth = np.radians(selfcal.true_residual_deg(clip_dir, gt))
    Rw = Rotation.from_rotvec(truth).as_matrix()
    times, left_wc, _ = trajectory(cfg)
    frame_of = np.array([int(round(frames[k.frame][0] * cfg.fps)) for k in kfs])  # the source frame

    # exact 1/z at every fit frame's left pixels, by ray casting the scene with rectify's camera
    scene, _ = make_scene(cfg)
    ren = Renderer(scene)
    cam = Pinhole(int(cal["width"]), int(cal["height"]), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    rz = cam.rays()[..., 2]
    inv_z = np.full(len(of), np.nan)
    dist = np.zeros(len(of))
    background = np.zeros(len(of), bool)
    down = np.zeros(len(of))
    t0 = time.perf_counter()
    for fi, fr in enumerate(frame_of):
        m = np.flatnonzero(of == fi)
        if len(m):
            _, rng = ren.render(cam, left_wc[fr], float(times[fr]))
            inv_z[m], dist[m], background[m], down[m] = _depth_flags((1.0 / (rng * rz)).astype(np.float32), ul[m])
    cast_s = time.perf_counter() - t0
    z = np.where(inv_z > 1e-3, 1.0 / np.where(inv_z > 1e-3, inv_z, 1.0), np.nan)  # sky: no truth
    known = np.isfinite(z) & (dist >= 1.5)  # on a surface, not on its edge
    Kinv = np.linalg.inv(K)

    def right_of(uv, depth):  # the right match of a left pixel at a depth, the residual rotation applied
        P = (np.c_[uv, np.ones(len(uv))] @ Kinv.T) * depth[:, None]
        return cam.project((P - [B, 0.0, 0.0]) @ Rw.T)

    ur_exact = right_of(ul, np.where(known, z, 1.0))
    err = ur[:, 0] - ur_exact[:, 0]
    stereo = known & hr & (np.abs(err) < 1.0)
    # each point's true path from its first observation (select_observations' first frames; its take and
    # right-match masks are the observations the fit uses)
    first, _, _, fit_takes, fit_right = select_observations(len(ids), of, op, ul, ur, hr, settings["min_disparity_px"],
                                                settings["max_points"])
    is_first = of == first[op]
    Xw = np.full((len(ids), 3), np.nan)
    fo = np.flatnonzero(is_first & known)
    T0 = left_wc[frame_of[of[fo]]]
    Xc0 = (np.c_[ul[fo], np.ones(len(fo))] @ Kinv.T) * z[fo, None]
    Xw[op[fo]] = np.einsum("nij,nj->ni", T0[:, :3, :3], Xc0) + T0[:, :3, 3]
    has = np.isfinite(Xw[op]).all(1)
    Tcw = np.linalg.inv(left_wc[frame_of[of]])
    Xc = np.einsum("nij,nj->ni", Tcw[:, :3, :3], np.nan_to_num(Xw[op])) + Tcw[:, :3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        ul_true = cam.project(Xc)
    ur_true = right_of(ul_true, Xc[:, 2])
    drift = ul - ul_true
    on_path = has & (Xc[:, 2] > 0.3) & (np.abs(drift) < SLID_PX).all(1)

    def fit(mask, l_, r_) -> dict:
        r = self_calibrate(K, B, poses, vo.points[ids], of[mask], op[mask], l_[mask], r_[mask], hr[mask],
                           optional=optional, **settings)
        return {"yaw_error_deg": round(float(np.degrees(r.rotvec[1] - truth[1])), 6),
                "yaw_sigma_deg": round(float(r.sigma_deg[1]), 6), "scale_change_pct": round(r.scale_change_pct, 3),
                "status": r.status}

    every = np.ones(len(of), bool)
    r_right = ur.copy()
    r_right[stereo] = ur_exact[stereo]
    l_left, r_left = ul.copy(), ur.copy()
    l_left[on_path], r_left[on_path] = ul_true[on_path], ur[on_path] - drift[on_path]
    l_both, r_both = ul.copy(), ur.copy()
    l_both[on_path], r_both[on_path] = ul_true[on_path], ur_true[on_path]
    t0 = time.perf_counter()
    fits = {"measured": fit(every, ul, ur), "right": fit(every, ul, r_right), "left": fit(every, l_left, r_left),
            "both": fit(every, l_both, r_both), "pure": fit(on_path, ul_true, ur_true)}
    fit_s = time.perf_counter() - t0

    far = stereo & (dist >= 8)
    taken = far & fit_takes & fit_right  # of those, the fit's own (not the creating match)
    ground, upright = taken & (down > 0.004), taken & (np.abs(down) < 0.001)
    lean = stereo & background & (dist < 4)
    age = frame_of[of] - frame_of[first[op]]
    centre = K[:2, 2]
    out_dir = (ul_true - centre) / np.maximum(np.linalg.norm(ul_true - centre, axis=1, keepdims=True), 1.0)
    radial = np.sum(drift * out_dir, 1)
    ages = []
    for lo, hi in ((1, 2), (2, 5), (5, 17), (17, 10**6)):
        b = on_path & ~is_first & (age >= lo) & (age < hi)
        if b.sum() >= 20:
            ages.append({"age_frames": [lo, hi - 1 if hi < 10**6 else None], "n": int(b.sum()),
                         "median_px": round(float(np.median(np.linalg.norm(drift[b], axis=1))), 3),
                         "mean_radial_px": round(float(radial[b].mean()), 4)})
    # the matches again on every eighth fit frame: window and photometry, far from edges
    rematch = {}
    pairs = _pairs_at(frames, cfg.fps, frame_of[::8])
    for fi, fr in enumerate(frame_of):
        m = np.flatnonzero((of == fi) & far)
        if fr not in pairs or not len(m):
            continue
        left, right = pairs[fr]
        views = {"matched": match_brightness(right, left), "raw": right,
                 "gain_removed": np.clip(right.astype(np.float32) / EYE_GAIN + 0.5, 0, 255).astype(np.uint8)}
        for photo, view in views.items():
            for win in (5, 9, 15, 21):
                u, ok = track_lk(left, view, ul[m], guess=ur_exact[m], levels=1, win=win)
                e = u[:, 0] - ur_exact[m, 0]
                rematch.setdefault(f"{photo} {win}", []).append(e[ok & (np.abs(e) < 1.0)])
    rematch_px = {k: round(float(np.concatenate(v).mean()), 4) for k, v in rematch.items()}
    t0 = time.perf_counter()
    direct = _against_direct_renders(ren, cal, K, B, Rw, left_wc, times, frames, cfg.fps, frame_of, of, ul, ur_exact,
                                     far)
    direct_s = time.perf_counter() - t0
    return {"walk": walk, "condition": condition, "truth_yaw_deg": round(float(np.degrees(truth[1])), 6),
            "observations": int(len(of)), "with_truth_share": round(float(on_path.mean()), 3),
            "fits": fits, "stereo": {
                "n": int(stereo.sum()), "mean_px": round(float(err[stereo].mean()), 4),
                "sd_px": round(float(err[stereo].std()), 3),
                "yaw_equivalent_deg": round(float(np.degrees(err[stereo].mean() / f)), 5),
                "far_from_edges_mean_px": round(float(err[far].mean()), 4),
                "far_share": round(float(far.sum() / stereo.sum()), 3),
                "taken_far_mean_px": round(float(err[taken].mean()), 4),
                "taken_ground_mean_px": round(float(err[ground].mean()), 4),
                "ground_share": round(float(ground.sum() / taken.sum()), 3),
                "taken_upright_mean_px": round(float(err[upright].mean()), 4),
                "upright_share": round(float(upright.sum() / taken.sum()), 3),
                "leaning_background_mean_px": round(float(err[lean].mean()), 4) if lean.any() else None,
                "leaning_share": round(float(lean.sum() / stereo.sum()), 3)},
            "rematch_far_mean_px": rematch_px, "left_drift": ages, "direct_renders": direct,
            "seconds": {"vo": round(vo_s, 1), "ray_cast": round(cast_s, 1), "fits": round(fit_s, 1),
                        "direct": round(direct_s, 1)}}


def _against_direct_renders(ren, cal, K, B, Rw, left_wc, times, frames, fps, frame_of, of, ul, ur_exact, far,
                            every: int = 12) -> dict:
    """On every ``every``-th fit frame, the rectified left and right cameras rendered straight as
    pinhole views (2 x 2 rays a pixel, as the eyes are), matched with 9 px LK to the pipeline's
    rectified views at the tracked points far from edges (left: at the left pixel, right: at its
    exact match): how far each rectified view sits from its direct render (px, along the row),
    the direct renders' own stereo error and the rectified views', overall and by thirds of the
    view's width (on the beds measured, the offset sits in the left third)."""
    import cv2

    from stereourban.geometry.camera import Pinhole
    from stereourban.video.image import match_brightness, track_lk

    W, H = int(cal["width"]), int(cal["height"])
    hi = Pinhole(2 * W, 2 * H, 2 * K[0, 0], 2 * K[1, 1], 2 * K[0, 2] + 0.5, 2 * K[1, 2] + 0.5)  # 2 x 2 rays a pixel
    luma = np.array([0.299, 0.587, 0.114], np.float32)

    def view(T_wc, t):
        rgb, _ = ren.render(hi, T_wc, t)
        y = cv2.resize((rgb * 255.0) @ luma, (W, H), interpolation=cv2.INTER_AREA)
        return np.clip(y + 0.5, 0, 255).astype(np.uint8)

    pairs = _pairs_at(frames, fps, frame_of[::every])
    got: dict[str, list] = {}
    for fi, fr in enumerate(frame_of):
        m = np.flatnonzero((of == fi) & far)
        if fr not in pairs or not len(m):
            continue
        T = left_wc[fr]
        Tr = np.eye(4)  # the rectified right camera: of R_res (X - B e_x) in the left camera's frame
        Tr[:3, :3], Tr[:3, 3] = T[:3, :3] @ Rw.T, T[:3, 3] + T[:3, :3] @ np.array([B, 0.0, 0.0])
        dl, dr = view(T, float(times[fr])), view(Tr, float(times[fr]))
        left, right = pairs[fr]
        third = np.minimum((ul[m, 0] * 3 // W).astype(int), 2)
        for name, a, b, at, ref in (("left_view", dl, match_brightness(left, dl), ul[m], ul[m]),
                                    ("right_view", dr, match_brightness(right, dr), ur_exact[m], ur_exact[m]),
                                    ("direct_stereo", dl, dr, ul[m], ur_exact[m]),
                                    ("rectified_stereo", left, match_brightness(right, left), ul[m], ur_exact[m])):
            u, ok = track_lk(a, b, at, guess=ref, levels=1, win=9)
            e = u[:, 0] - ref[:, 0]
            ok &= np.abs(e) < 1.0
            got.setdefault(name, []).append(np.c_[e[ok], third[ok]])
    out = {}
    for name, v in got.items():
        a = np.concatenate(v)
        out[name] = {"n": int(len(a)), "mean_px": round(float(a[:, 0].mean()), 4),
                     "thirds_mean_px": [round(float(a[a[:, 1] == k, 0].mean()), 4) if (a[:, 1] == k).any() else None
                                        for k in range(3)]}
    return out


def bench(conditions=CONDITIONS, walks=WALKS) -> dict:
    rows = []
    for cond in conditions:
        for walk in walks:
            t0 = time.perf_counter()
            rows.append(attribute(walk, cond))
            print(f"selfcal_truth {walk}-{cond}: {time.perf_counter() - t0:.0f} s " + json.dumps(rows[-1]["fits"]),
                  flush=True)
    return {"rows": rows}


def lines(rep: dict) -> list[str]:
    out = []
    for r in rep.get("rows", []):
        fe = {k: v["yaw_error_deg"] for k, v in r["fits"].items()}
        s = r["stereo"]
        out.append(f"selfcal_truth {r['walk']}-{r['condition']}: yaw error {fe['measured']:+.5f} deg measured, "
                   f"{fe['right']:+.5f} right matches exact, {fe['left']:+.5f} left tracks exact, {fe['both']:+.5f} "
                   f"both, {fe['pure']:+.5f} only exact observations "
                   f"(sigma {r['fits']['measured']['yaw_sigma_deg']:.5f})")
        out.append(f"  stereo {s['mean_px']:+.4f} px (far from edges {s['far_from_edges_mean_px']:+.4f}; of them the "
                   f"fit's {s['taken_far_mean_px']:+.4f}: on the ground {s['taken_ground_mean_px']:+.4f} "
                   f"({100 * s['ground_share']:.0f} %), "
                   f"upright {s['taken_upright_mean_px']:+.4f} ({100 * s['upright_share']:.0f} %); leaning "
                   f"background {s['leaning_background_mean_px']} on {100 * s['leaning_share']:.1f} %); re-matched far "
                   f"from edges: " + ", ".join(f"{k} {v:+.4f}" for k, v in r["rematch_far_mean_px"].items()))
        dv = r.get("direct_renders") or {}
        if dv:
            out.append("  against direct pinhole renders: " + ", ".join(
                f"{k} {v['mean_px']:+.4f} px (thirds "
                f"{', '.join(f'{x:+.4f}' for x in v['thirds_mean_px'] if x is not None)})"
                for k, v in dv.items()))
        out.append("  left drift by age: " + ", ".join(
            f"{a['age_frames'][0]}-{a['age_frames'][1] or ''} median {a['median_px']} px radial "
            f"{a['mean_radial_px']:+.4f}"
            for a in r["left_drift"]))
    return out
