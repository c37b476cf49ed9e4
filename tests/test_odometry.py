"""Stereo odometry against the renderer's ground truth: metric scale from the baseline, TUM
conventions, and honest segment ends at black or frozen spans."""

import copy
import dataclasses
import shutil

import av
import numpy as np
import pytest

from stereourban.clips import RectifiedClip
from stereourban.runner.pipeline import PipelineConfig
from stereourban.stages.rectify import RectifyConfig
from stereourban.runner.executor import StageContext, run_stage
from stereourban.ledger import Ledger
from stereourban.manifest import Source
from stereourban.odometry.evaluate import evaluate_tum
from stereourban.stages import download, filter as filter_stage, odometry, probe, rectify
from stereourban.stages.rectify import clip_writer
from stereourban.workspace import Workspace


def make_ctx(root, **odo):
    cfg = PipelineConfig()
    cfg.executor.progress = False
    cfg.rectify = RectifyConfig(min_clip_s=1.0)
    cfg.filter.window_s, cfg.filter.min_span_s = 2.0, 2.0
    cfg.odometry.min_segment_s = 2.0
    for k, v in odo.items():
        setattr(cfg.odometry, k, v)
    return StageContext(Workspace(root), cfg)


def pipeline(ctx, sources, stages=(download.STAGE, probe.STAGE, rectify.STAGE, filter_stage.STAGE, odometry.STAGE)):
    for st in stages:
        run_stage(st, sources, ctx, progress=False)
    with Ledger(ctx.workspace.ledger_path) as led:
        return {e.item: e for e in led.entries("odometry")}


@pytest.fixture(scope="module")
def walk(tmp_path_factory, render):
    mp4 = render("o-walk", preset="walk", eye_width=960, eye_height=960, seconds=6.0, gop_s=1.0)
    ctx = make_ctx(tmp_path_factory.mktemp("odo") / "ws")
    led = pipeline(ctx, [Source("walk", str(mp4))])
    return mp4, ctx, led


def test_trajectory_is_metric_and_follows_the_tum_conventions(walk):
    from evo.tools import file_interface

    mp4, ctx, led = walk
    assert led["walk-c000"].status == "done" and led["walk-c000"].figures["segments"] == 1
    tum = ctx.workspace.odometry_dir() / "walk-c000.tum"
    traj = file_interface.read_tum_trajectory_file(str(tum))  # evo reads it back
    assert np.allclose(traj.timestamps, np.arange(60) / 10.0)  # source clock: frame index / fps
    assert np.allclose(traj.positions_xyz[0], 0) and np.allclose(traj.orientations_quat_wxyz[0], [1, 0, 0, 0])
    # walking forward along the camera's +z (OpenCV axes): z grows, x stays small
    assert traj.positions_xyz[20, 2] > 2.0 and abs(traj.positions_xyz[20, 0]) < 0.5
    r = evaluate_tum(tum, mp4.with_suffix(".gt") / "left.tum")
    # a 6 s, 7 m test clip (the benchmark's targets, 0.5 % each, hold on 12 s clips: `make bench`
    # has 0.1-0.2 % ATE and 0.1-0.45 % scale error over six of them); here 0.35 % and 1.2 %
    assert r["ate_se3_pct_of_length"] < 0.75, r
    assert r["scale_error_pct"] < 2.0, r
    q = (ctx.workspace.odometry_dir() / "walk-c000.quality.csv").read_text().splitlines()
    assert q[0] == "timestamp_s,segment,tracked,inliers,inlier_ratio,reproj_px,keyframe,event" and len(q) == 61
    # the one reader gives its columns' types: the first frame is the segment's first keyframe
    from stereourban.odometry.quality import read_quality

    rows = read_quality(ctx.workspace.odometry_dir() / "walk-c000.quality.csv")
    assert [r["timestamp_s"] for r in rows] == pytest.approx(np.arange(60) / 10.0)
    assert rows[0]["segment"] == 1 and rows[0]["keyframe"] == 1 and rows[0]["event"] == ""
    assert all(isinstance(r["tracked"], int) and 0 < r["inlier_ratio"] <= 1 for r in rows[1:])


@pytest.mark.parametrize("baseline", [0.060])  # (0.065 behaves alike: one case keeps the suite short)
def test_scale_comes_from_the_baseline(tmp_path, render, baseline):
    mp4 = render(f"o-b{baseline}", preset="walk", eye_width=960, eye_height=960, seconds=4.0, gop_s=1.0,
                 baseline_m=baseline, seed=9)
    right = make_ctx(tmp_path / "right")
    pipeline(right, [Source("v", str(mp4), baseline_m=baseline)])
    r = evaluate_tum(right.workspace.odometry_dir() / "v-c000.tum", mp4.with_suffix(".gt") / "left.tum")
    assert r["scale_error_pct"] < 2.0, r  # 0.7-1.2 % on these 4 s clips
    # told the wrong baseline (6.3 cm), the scale moves by exactly that ratio: it comes from the
    # baseline alone, never from a guess
    wrong = make_ctx(tmp_path / "wrong")
    pipeline(wrong, [Source("v", str(mp4))])
    w = evaluate_tum(wrong.workspace.odometry_dir() / "v-c000.tum", mp4.with_suffix(".gt") / "left.tum")
    assert w["sim3_scale"] / r["sim3_scale"] == pytest.approx(baseline / 0.063, rel=0.01)  # a 5 % change


def _damage(clip: RectifiedClip, first: int, last: int, how: str) -> None:
    """Rewrite frames [first, last] of a rectified clip as black or frozen (repeats of first - 1)."""
    frames = [f.to_ndarray(format="rgb24") for f in av.open(str(clip.video)).decode(video=0)]
    for i in range(first, last + 1):
        frames[i] = np.zeros_like(frames[i]) if how == "black" else frames[first - 1]
    tmp = clip.root / "damaged"
    tmp.mkdir()
    with clip_writer(tmp, RectifyConfig(), frames[0].shape[1], frames[0].shape[0]) as w:  # the stage's encoder
        for f in frames:
            w.write(f)
    shutil.move(RectifiedClip(tmp).video, clip.video)
    tmp.rmdir()


@pytest.mark.parametrize("how", ["black", "frozen"])
def test_a_black_or_frozen_span_ends_the_segment_and_is_never_bridged(walk, tmp_path, how):
    mp4, ctx, _ = walk
    shutil.copytree(ctx.workspace.root, tmp_path / "ws")
    ws = Workspace(tmp_path / "ws")
    _damage(RectifiedClip(ws.clip_dir("walk-c000")), 25, 34, how)
    c = StageContext(ws, ctx.config, force=True)
    led = pipeline(c, [Source("walk", str(mp4))], stages=(odometry.STAGE,))
    e = led["walk-c000"]
    assert e.status == "done" and e.figures["segments"] == 2, e.figures
    # a re-encoded repeat differs a little from its original, so a frozen span shows from its 2nd frame
    assert any(f"{how} frame at 2.50 s" in x or f"{how} frame at 2.60 s" in x for x in e.figures["ends"]), e.figures

    one, two = (ws.odometry_dir() / "walk-c000.1.tum"), (ws.odometry_dir() / "walk-c000.2.tum")
    assert not (ws.odometry_dir() / "walk-c000.tum").exists()
    t1 = np.loadtxt(one, comments="#")[:, 0]
    t2 = np.loadtxt(two, comments="#")[:, 0]
    assert t1[-1] <= 2.5 + 1e-6 and t2[0] >= 3.5 - 1e-6  # nothing inside the gap
    assert np.allclose(np.loadtxt(two, comments="#")[0, 1:4], 0)  # the second segment has its own world frame
    for seg in (one, two):  # each still metric against the ground truth
        assert evaluate_tum(seg, mp4.with_suffix(".gt") / "left.tum")["scale_error_pct"] < 5.0  # 2.5 s segments


def test_segments_shorter_than_the_horizon_are_dropped_with_the_reason(walk, tmp_path):
    mp4, ctx, _ = walk
    shutil.copytree(ctx.workspace.root, tmp_path / "ws")
    ws = Workspace(tmp_path / "ws")
    _damage(RectifiedClip(ws.clip_dir("walk-c000")), 10, 50, "black")
    cfg = ctx.config
    led = pipeline(StageContext(ws, cfg, force=True), [Source("walk", str(mp4))], stages=(odometry.STAGE,))
    e = led["walk-c000"]
    assert e.status == "filtered" and "no tracked segment of 2 s: stereo-vo: " in e.reason
    assert "0.00-0.90 s (black frame at 1.00 s)" in e.reason  # what stereo-vo saw
    assert "colmap fallback: " in e.reason and e.figures["method"] == "colmap"  # and what the fallback made of it
    assert not list(ws.odometry_dir().glob("walk-c000*.tum"))


def test_bundle_adjustment_reaches_the_noise_floor_and_leaves_movers_out():
    from scipy.spatial.transform import Rotation

    from stereourban.odometry.ba import bundle_adjust

    rng = np.random.default_rng(0)
    K = np.array([[320, 0, 319.5], [0, 320, 239.5], [0, 0, 1.0]])
    F, P, B, noise = 5, 300, 0.063, 0.2
    X = np.c_[rng.uniform(-4, 4, P), rng.uniform(-2, 1.5, P), rng.uniform(2, 12, P)]
    poses = np.tile(np.eye(4), (F, 1, 1))
    for i in range(F):
        poses[i, :3, :3] = Rotation.from_rotvec([0, 0.02 * i, 0]).as_matrix()
        poses[i, :3, 3] = [0, 0, -0.3 * i]

    def proj(T, shift=0.0):
        Xc = X @ T[:3, :3].T + T[:3, 3]
        Xc[:, 0] -= shift
        return np.c_[320 * Xc[:, 0] / Xc[:, 2] + 319.5, 320 * Xc[:, 1] / Xc[:, 2] + 239.5]

    of, op = np.repeat(np.arange(F), P), np.tile(np.arange(P), F)
    ul = np.concatenate([proj(T) for T in poses]) + rng.normal(0, noise, (F * P, 2))
    ur = np.concatenate([proj(T, B) for T in poses]) + rng.normal(0, noise, (F * P, 2))
    start = poses.copy()
    for i in range(1, F):
        start[i, :3, 3] += rng.normal(0, 0.03, 3)
    X0 = X * (1 + rng.normal(0, 0.03, (P, 1)))

    def err(p, pts):
        return np.median(np.concatenate([np.linalg.norm(np.c_[320 * (pts @ T[:3, :3].T + T[:3, 3])[:, 0] / (pts @ T[:3, :3].T + T[:3, 3])[:, 2] + 319.5,
                                                               320 * (pts @ T[:3, :3].T + T[:3, 3])[:, 1] / (pts @ T[:3, :3].T + T[:3, 3])[:, 2] + 239.5]
                                                         - ul[of == i], axis=1) for i, T in enumerate(p)]))

    out, Xo, e = bundle_adjust(K, B, start, X0, of, op, ul, ur, np.ones(F * P, bool), rounds=4)
    assert err(start, X0) > 5 * noise
    assert np.median(e) < 2.0 * noise and err(out, Xo) < 2.0 * noise
    assert np.allclose(out[0], start[0])  # the gauge keyframe stays where it was
    # metric: the adjusted camera centres match the truth to a few millimetres (scale from the baseline)
    centres = lambda T: -np.einsum("fji,fj->fi", T[:, :3, :3], T[:, :3, 3])
    assert np.abs(centres(out) - centres(poses)).max() < 0.005

    # movers: 8 % of the points walk away between keyframes (consistent in each stereo pair, so
    # only the motion gives them away); they are rejected and do not drag the poses
    movers = rng.choice(P, P // 12, replace=False)
    ul2, ur2 = ul.copy(), ur.copy()
    for i in range(1, F):
        rows = i * P + movers
        ul2[rows, 1] += 4.0 * i
        ur2[rows, 1] += 4.0 * i
    out2, _, e2 = bundle_adjust(K, B, start, X0, of, op, ul2, ur2, np.ones(F * P, bool))
    assert np.abs(centres(out2) - centres(poses)).max() < 0.005
    assert np.median(e2[np.isin(op, movers) & (of > 1)]) > 3.0  # left out of the fit, not absorbed

    # points seen from one keyframe only (a stereo pair each) say nothing about the cameras: the
    # poses come out as without them, and each such point keeps its place in its own camera
    Q = np.c_[rng.uniform(-3, 3, 50), rng.uniform(-1, 1, 50), rng.uniform(3, 10, 50)]
    Qc = Q @ poses[2, :3, :3].T + poses[2, :3, 3]
    uq = 320 * Qc[:, :2] / Qc[:, 2:] + [319.5, 239.5]
    uqr = uq - [320 * B, 0] / Qc[:, 2:]
    of3, op3 = np.r_[of, np.full(50, 2)], np.r_[op, P + np.arange(50)]
    out3, X3, _ = bundle_adjust(K, B, start, np.r_[X0, Q], of3, op3, np.r_[ul, uq], np.r_[ur, uqr],
                                np.ones(len(of3), bool), rounds=4)
    assert np.abs(out3 - out).max() < 1e-9
    in_cam = lambda T, pts: pts @ T[:3, :3].T + T[:3, 3]
    assert np.abs(in_cam(out3[2], X3[P:]) - in_cam(start[2], Q)).max() < 1e-9
    assert np.abs(X3[P:] - Q).max() > 1e-3  # it moved (with its camera)


def test_colmap_fallback_when_stereo_vo_is_told_to_fail(walk, tmp_path):
    """stereo-vo asked for impossible inlier counts loses every frame: the clip falls back to
    pycolmap with the stereo rig, and the result is still metric."""
    mp4, _, _ = walk
    ctx = make_ctx(tmp_path / "ws", min_inliers=100_000)
    ctx.config.odometry.colmap.rate_hz = 2.5  # half the default's frames: the test's time is the mapping's
    led = pipeline(ctx, [Source("walk", str(mp4))])
    e = led["walk-c000"]
    assert e.status == "done", e.reason
    assert e.figures["method"] == "colmap" and "stereo-vo" in e.figures["fallback_from"]
    assert e.figures["colmap"]["registered"] == e.figures["colmap"]["frames"] == 15  # 6 s at 2.5 Hz
    tum = ctx.workspace.odometry_dir() / "walk-c000.tum"
    r = evaluate_tum(tum, mp4.with_suffix(".gt") / "left.tum")
    assert r["ate_se3_pct_of_length"] < 1.0 and r["scale_error_pct"] < 3.0, r
    assert not list(ctx.workspace.odometry_dir().glob(".tmp-*"))  # the work folder is gone


def test_the_colmap_method_can_be_asked_for_and_a_bad_one_is_refused(tmp_path):
    from stereourban.config import ConfigError

    cfg = PipelineConfig()
    cfg.odometry.method = "colmap"
    odometry.STAGE.check(cfg)
    cfg.odometry.method = "orb-slam"
    with pytest.raises(ConfigError, match="orb-slam"):
        odometry.STAGE.check(cfg)


def _rolling_views(rng, readout_s=0.03, twist=(0.0, 0.6, 0.05, 0.2, -0.05, 1.3)):
    """Points seen by a rolling-shutter pinhole: each at the time of the row it lands on
    (fixed-point iteration), through the camera's first-order motion (rad/s, m/s)."""
    from stereourban.odometry.ba import motion_at

    K = np.array([[320, 0, 319.5], [0, 320, 239.5], [0, 0, 1.0]])
    X = np.c_[rng.uniform(-4, 4, 400), rng.uniform(-2, 1.5, 400), rng.uniform(2, 12, 400)]
    row_time = lambda uv: (uv[:, 1] + 0.5) / 480 - 0.5
    tw = np.asarray(twist, float)

    def observe(T, shift=0.0):
        uv = np.zeros((len(X), 2)) + [319.5, 239.5]
        for _ in range(6):
            Rd, td = motion_at(tw, readout_s * row_time(uv))
            Xc = (Rd @ (X @ T[:3, :3].T + T[:3, 3])[:, :, None])[:, :, 0] + td
            Xc[:, 0] -= shift
            uv = Xc[:, :2] / Xc[:, 2:] * 320 + [319.5, 239.5]
        return uv

    return K, X, tw, row_time, observe


def test_rolling_shutter_pose_and_adjustment_recover_the_middle_rows_pose():
    """Matches observed at their rows' times: the global-shutter fit is off by centimetres and
    tenths of a degree at a turn's 35 deg/s; the first-order model recovers the middle row's pose."""
    from scipy.spatial.transform import Rotation

    from stereourban.odometry.ba import bundle_adjust, motion_at, refine_pose

    rng = np.random.default_rng(1)
    K, X, tw, row_time, observe = _rolling_views(rng)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rotation.from_rotvec([0.01, 0.2, 0.0]).as_matrix(), [0.1, 0.0, -0.5]
    uv = observe(T) + rng.normal(0, 0.2, (len(X), 2))
    start = T.copy()
    start[:3, 3] += [0.02, -0.01, 0.03]
    gs, _ = refine_pose(K, start, X, uv)
    rs, err = refine_pose(K, start, X, uv, motion_at(tw, 0.03 * row_time(uv)))
    off = lambda A: (np.linalg.norm(A[:3, 3] - T[:3, 3]), np.degrees(Rotation.from_matrix(A[:3, :3] @ T[:3, :3].T).magnitude()))
    assert off(gs)[0] > 0.005 and off(gs)[1] > 0.1
    assert off(rs)[0] < 0.003 and off(rs)[1] < 0.02 and np.median(err) < 0.3

    # the windowed adjustment: 4 frames a tenth of a second apart, stereo observations on the same rows
    F, B = 4, 0.063
    poses = np.tile(np.eye(4), (F, 1, 1))
    for i in range(F):
        poses[i, :3, :3] = Rotation.from_rotvec(tw[:3] * 0.1 * i).as_matrix()
        poses[i, :3, 3] = tw[3:] * 0.1 * i * -1
    of, op = np.repeat(np.arange(F), len(X)), np.tile(np.arange(len(X)), F)
    ul = np.concatenate([observe(P) for P in poses]) + rng.normal(0, 0.2, (F * len(X), 2))
    ur = np.concatenate([observe(P, B) for P in poses]) + rng.normal(0, 0.2, (F * len(X), 2))
    ur[:, 1] = ul[:, 1]  # both eyes read a row at the same time
    start = poses.copy()
    for i in range(1, F):
        start[i, :3, 3] += rng.normal(0, 0.02, 3)
    centres = lambda A: -np.einsum("fji,fj->fi", A[:, :3, :3], A[:, :3, 3])
    has = np.ones(F * len(X), bool)
    rs_ba, _, _ = bundle_adjust(K, B, start, X * 1.02, of, op, ul, ur, has, rounds=3,
                                motion=motion_at(np.tile(tw, (len(of), 1)), 0.03 * row_time(ul)))
    assert np.abs(centres(rs_ba) - centres(poses)).max() < 0.004


def _rolling_pinhole_walk(readout_s: float, seconds: float = 6.0, size=(400, 300), f: float = 320.0):
    """A turning walk seen by a rolling-shutter stereo pinhole rig (rows read together in both
    eyes), rendered directly at 10 Hz: frames [(t, left, right)], K, the middle rows' poses."""
    from stereourban.geometry.camera import Pinhole
    from stereourban.geometry.poses import make_pose
    from stereourban.synth.render import Renderer
    from stereourban.synth.video import SynthConfig, fine_poses, make_scene

    cfg = SynthConfig(seconds=seconds, fps=30.0, seed=21, first_straight_m=3.0, pedestrians=0)
    scene, _ = make_scene(cfg)
    ft, left = fine_poses(cfg)
    right = left @ make_pose(np.eye(3), np.array([cfg.baseline_m, 0.0, 0.0]))
    step = ft[1] - ft[0]
    at = lambda P: (lambda t: P[int(round((t - ft[0]) / step))])
    cam = Pinhole(size[0], size[1], f, f, (size[0] - 1) / 2, (size[1] - 1) / 2)
    r = Renderer(scene)
    times = np.arange(0, cfg.n_frames, 3) / cfg.fps
    frames = []
    for t in times:
        views = [r.render_rolling(cam, at(P), t, readout_s)[0] for P in (left, right)]
        frames.append((t, *[np.clip(v.mean(-1) * 255, 0, 255).astype(np.uint8) for v in views]))
    return frames, cam.K, times, left[np.round((times - ft[0]) / step).astype(int)]


@pytest.fixture(scope="module")
def rolling_walk():
    return _rolling_pinhole_walk(0.03)


def _vo_accuracy(frames, K, times, gt, tmp_path, ms: float, name: str) -> tuple[dict, list]:
    from stereourban.geometry.poses import write_tum
    from stereourban.odometry.stereo_vo import StereoVO, VOSettings

    vo = StereoVO(K, 0.063, VOSettings(rolling_shutter_ms=ms), row_time=lambda uv: (uv[:, 1] + 0.5) / 300 - 0.5)
    results = [vo.process(left, right, t) for t, left, right in frames]
    tracked = [t for (t, _, _), r in zip(frames, results) if r.ok]
    write_tum(tmp_path / "gt.tum", times, gt)
    write_tum(tmp_path / f"{name}.tum", np.array(tracked), vo.poses_wc())
    return evaluate_tum(tmp_path / f"{name}.tum", tmp_path / "gt.tum"), results


def test_rolling_shutter_model_holds_the_labels_on_a_turning_walk_and_finds_the_readout(rolling_walk, tmp_path):
    """A 30 ms readout on a turning walk: the VO with the model (rolling_shutter_ms = 30) tracks
    closer to the ground truth than without it, and the readout estimated from the frames is 30 ms
    give or take 7."""
    from stereourban.odometry.readout import estimate_readout
    from stereourban.odometry.stereo_vo import VOSettings

    frames, K, times, gt = rolling_walk
    acc = {}
    for ms in (0.0, 30.0):
        acc[ms], results = _vo_accuracy(frames, K, times, gt, tmp_path, ms, f"rs{ms}")
        assert all(r.ok for r in results)
    # measured: 0.38 % / 1.05 % without the model, 0.15 % / 0.19 % with it
    assert acc[30.0]["ate_se3_pct_of_length"] < 0.6 * acc[0.0]["ate_se3_pct_of_length"]
    assert acc[30.0]["scale_error_pct"] < 0.5 < acc[0.0]["scale_error_pct"]
    est = estimate_readout(frames[:40], K, 0.063, VOSettings(), lambda uv: (uv[:, 1] + 0.5) / 300 - 0.5)
    assert est["rolling_shutter_ms"] == pytest.approx(30.0, abs=7.0)  # measured 26.8
    assert est["gain_over_global_shutter_pct"] > 10
    assert est["reproj_px_by_candidate_ms"]["30"] < est["reproj_px_by_candidate_ms"]["0"]


def test_frames_between_keyframes_move_their_rows_by_the_central_difference(rolling_walk):
    """The self-calibration sees the frames between keyframes at their rows' times too: their
    motion is the central difference of their neighbours' poses, not the backward one, which
    lags half a frame (at 10 Hz in a turn, degrees per second: 30 ms of readout at a pixel)."""
    from stereourban.odometry.rolling_shutter import log_twist
    from stereourban.odometry.stereo_vo import StereoVO, VOSettings

    frames, K, times, gt = rolling_walk
    vo = StereoVO(K, 0.063, VOSettings(rolling_shutter_ms=30.0), row_time=lambda uv: (uv[:, 1] + 0.5) / 300 - 0.5)
    assert all(vo.process(left, right, t).ok for t, left, right in frames)
    assert len(vo.extra) > 20
    dt, inv = times[1] - times[0], np.linalg.inv
    err, lag = [], []
    for k in vo.extra[:-1]:
        i = k.frame
        central = log_twist(inv(gt[i + 1]) @ gt[i - 1], 2 * dt)[:3]
        err.append(np.linalg.norm(k.twist[:3] - central))
        lag.append(np.linalg.norm(log_twist(inv(gt[i]) @ gt[i - 1], dt)[:3] - central))
    # measured: 0.34 deg/s against the backward difference's 2.8 (8.8 at worst)
    assert np.mean(err) < 0.3 * np.mean(lag), (np.degrees(np.mean(err)), np.degrees(np.mean(lag)))


def test_exact_rolling_shutter_observations_give_back_the_lens_yaw_and_the_scale(rolling_walk):
    """The self-calibration's model is the VO's: its own keyframes, observed frames, points and
    rows' motions, each observation made exactly at its row's time with the right lens turned by
    0.003 degrees of yaw, give back that yaw and the VO's scale. The rotation's prior counts
    against the pixels' noise, not against unit pixels: that way it pulled the yaw a fifth of the
    way back to rectify's fit on the sample walks, and to 0.0012 degrees on this one."""
    from scipy.spatial.transform import Rotation

    from stereourban.odometry.stereo_vo import StereoVO, VOSettings
    from stereourban.stages.odometry import OdometryConfig, rig_settings

    frames, K, times, gt = rolling_walk
    row_time = lambda uv: (uv[:, 1] + 0.5) / 300 - 0.5
    vo = StereoVO(K, 0.063, VOSettings(rolling_shutter_ms=30.0, rig_stereo_window=9), row_time=row_time)
    assert all(vo.process(left, right, t).ok for t, left, right in frames)
    # with its own window the fit has its own right matches, not the VO's 15 px ones (which are
    # its cross-check: no second set), for the observations the VO matched: its own where they
    # are within a pixel of the VO's, the VO's elsewhere
    assert all(set(k.matches) == {9} and np.array_equal(k.matches[9][1], k.has_r) for k in vo.keyframes + vo.extra)
    gap = np.concatenate([np.abs(k.matches[9][0] - k.uv_r).max(axis=1)[k.has_r] for k in vo.keyframes])
    assert gap.max() <= 1.0 and np.mean(gap > 0.01) > 0.3, (gap.max(), np.mean(gap > 0.01))
    same = StereoVO(K, 0.063, VOSettings(rolling_shutter_ms=30.0, rig_stereo_window=15, rig_check_window=0),
                    row_time=row_time)
    assert all(same.process(left, right, t).ok for t, left, right in frames[:4])
    assert all(not k.matches for k in same.keyframes)  # the VO's matches serve, no second window
    turn = Rotation.from_rotvec([0.0, np.radians(0.003), 0.0]).as_matrix()

    def project(Xc):
        return Xc[:, :2] / Xc[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]

    for k, T in zip(*vo.rig_frames()):
        X0 = vo.points[k.ids] @ T[:3, :3].T + T[:3, 3]
        uv = project(X0)
        for _ in range(5):  # the row a point is seen in sets its time, which moves it
            k.tau = 0.030 * row_time(uv)
            Rd, td = vo.rig_motion([k])  # the motion the fit takes
            Xc = (Rd @ X0[:, :, None])[:, :, 0] + td
            uv = project(Xc)
        k.uv_l, k.tau = uv, 0.030 * row_time(uv)
        k.uv_r = np.where(k.has_r[:, None], project((Xc - [0.063, 0.0, 0.0]) @ turn.T), 0.0)
        k.matches[9] = (k.uv_r, k.has_r)  # the fit's own right matches, exact as well
    plain_vo = copy.deepcopy(vo)  # (the fit below moves the VO's poses)
    plain_vo.s = dataclasses.replace(vo.s, rig_readout_share=0.0)
    fit = vo.self_calibrate(**rig_settings(OdometryConfig()))
    assert fit.status == "refined", fit.why
    assert fit.record()["yaw_deg"] == pytest.approx(0.003, abs=2e-5)
    assert abs(fit.scale_change_pct) < 0.005
    # exact observations carry no noise: what the clip states is the model's share alone, how far
    # half the readout moves the scale (the rolling shutter's own error is not in the covariance;
    # measured 0.68 %)
    assert abs(fit.readout_scale_pct) > 0.2 and fit.scale_sigma_pct == pytest.approx(abs(fit.readout_scale_pct), rel=1e-3)
    # re-timing nothing (rig_readout_share 0) costs the yaw and the scale, on exact observations of
    # this fast turn, what the readout does to them, and the uncertainty the clip then states (half
    # the readout's move) holds it: measured -0.0029 degrees against a sigma of 0.0016, and 1.26 %
    # of scale against 0.64
    plain = plain_vo.self_calibrate(**rig_settings(OdometryConfig()))
    yaw_err = plain.record()["yaw_deg"] - 0.003
    assert plain.status == "refined" and 1e-3 < abs(yaw_err) < 2 * plain.sigma_deg[1], (yaw_err, plain.sigma_deg)
    assert 0.5 < abs(plain.scale_change_pct) < 2 * plain.scale_sigma_pct, (plain.scale_change_pct, plain.scale_sigma_pct)
    assert plain.scale_sigma_pct >= abs(plain.readout_scale_pct) > 0.3


def test_exposure_steps_are_tracked_through_and_a_blurred_frame_is_skipped_with_the_reason(rolling_walk, tmp_path):
    """Auto exposure stepping by 25 % (and back) does not break tracking or the labels; a frame
    blurred past tracking is skipped (its reason reported), and the segment goes on."""
    import cv2

    frames, K, times, gt = rolling_walk
    gain = np.where((times > 2.0) & (times < 5.0), 1.25, 1.0) * np.where(times > 6.0, 0.8, 1.0)
    stepped = [(t, np.clip(l * g, 0, 255).astype(np.uint8), np.clip(r * g * 0.97, 0, 255).astype(np.uint8))
               for (t, l, r), g in zip(frames, gain)]
    k = 30
    stepped[k] = (stepped[k][0], cv2.GaussianBlur(stepped[k][1], (0, 0), 4.0), stepped[k][2])
    acc, results = _vo_accuracy(stepped, K, times, gt, tmp_path, 30.0, "stepped")
    assert results[k].skipped and results[k].reason.startswith("blurred: sharpness")
    assert all(r.ok for i, r in enumerate(results) if i != k), [(i, r.reason) for i, r in enumerate(results) if not r.ok]
    assert acc["ate_se3_pct_of_length"] < 0.3 and acc["scale_error_pct"] < 0.5


def test_the_stage_estimates_a_global_shutter_as_none_and_reports_it(walk, tmp_path):
    """``estimate_rolling_shutter`` on a global-shutter clip: the readout found is near 0, the ledger
    says so, and the clip's row-time grid runs from the eye's top rows (-) to its bottom (+)."""
    import json

    mp4, ctx, _ = walk
    shutil.copytree(ctx.workspace.root, tmp_path / "ws")
    ws = Workspace(tmp_path / "ws")
    grid = json.loads((ws.clip_dir("walk-c000") / "calib.json").read_text())["row_time"]
    values = np.array(grid["values"])
    assert values[0].max() < -0.15 and values[-1].min() > 0.15 and abs(values[len(values) // 2]).max() < 0.05
    cfg = ctx.config
    cfg.odometry.estimate_rolling_shutter, cfg.odometry.estimate_frames = True, 40
    led = pipeline(StageContext(ws, cfg, force=True), [Source("walk", str(mp4))], stages=(odometry.STAGE,))
    figs = led["walk-c000"].figures
    assert led["walk-c000"].status == "done"
    assert figs["rolling_shutter"]["rolling_shutter_ms"] == 0.0 and figs["rolling_shutter"]["frames"] == 40
    assert figs["rolling_shutter"]["evidence"].startswith("none")
    assert figs["rolling_shutter_ms"] == figs["rolling_shutter"]["rolling_shutter_ms"]
    assert set(figs["rolling_shutter"]["reproj_px_by_candidate_ms"]) == {"0", "10", "20", "30", "40", "50"}


def test_each_clip_says_how_sure_its_scale_is(walk):
    """The rig's self-calibration (odometry/rig.py) on the stage's own walk: rig.json with the
    contract's fields, the same figures in the ledger and in inspect --json."""
    import json

    from stereourban.report.inspect import workspace_report
    from stereourban.runner.pipeline import GRAPH

    _, ctx, led = walk
    rig = json.loads(ctx.workspace.rig_path("walk-c000").read_text())
    assert rig["status"] in ("refined", "kept") and rig["why"]
    assert {"yaw_deg", "pitch_deg", "roll_deg", "yaw_sigma_deg", "scale_sigma_pct"} <= set(rig)
    assert rig["status"] == "refined", rig  # a 7 m walk down a street tells the yaw
    assert 0 < rig["yaw_sigma_deg"] < 0.005 and 0 < rig["scale_sigma_pct"] < 1.0, rig
    assert abs(rig["yaw_deg"]) < 0.02  # the residual after rectify's fit: thousandths of a degree
    # the second stereo window's move is in the stated figure (odometry.rig_check_window: the VO's 15 px)
    seg = rig["segments"][0]
    assert seg["matcher_scale_pct"] != 0 and seg["scale_sigma_pct"] >= abs(seg["matcher_scale_pct"]), seg
    fig = led["walk-c000"].figures
    assert fig["rig"] == rig["status"] and fig["scale_sigma_pct"] == rig["scale_sigma_pct"]
    clips = [c for v in workspace_report(ctx.workspace, GRAPH.stages)["videos"] for c in v["clips"]]
    assert next(c for c in clips if c["clip_id"] == "walk-c000")["rig"] == rig


def test_the_self_calibration_sees_the_frames_between_keyframes_at_10_hz(walk):
    """At 10 Hz (the rectified clip's rate) the keyframes (every 3rd frame) come at 3.3 Hz; the
    frames between them add their tracked points' stereo matches to the self-calibration
    (rig_observe_s = 0.1 s), which then holds every frame and states a tighter yaw; at 30 Hz the
    keyframes are 10 Hz already."""
    from stereourban.odometry.stereo_vo import StereoVO
    from stereourban.stages.odometry import OdometryConfig, camera_of, rig_settings

    _, ctx, _ = walk
    clip = RectifiedClip(ctx.workspace.clip_dir("walk-c000"))
    K, row_time = camera_of(clip.calib)
    frames = [(t, left, right) for _, t, left, right in clip.pairs(gray=True)]
    fits = {}
    for every_s in (0.1, 0.0):
        cfg = OdometryConfig(rig_observe_s=every_s)
        vo = StereoVO(K, clip.calib["baseline_m"], cfg, row_time=row_time)
        for t, left, right in frames:
            assert vo.process(left, right, t).ok
        before = vo.poses_wc()
        fits[every_s] = fit = vo.self_calibrate(**rig_settings(cfg))
        assert fit.status == "refined", fit.why
        n_kf = len(vo.keyframes)
        if every_s:
            assert len(vo.extra) == len(vo.kf_of_frame) - n_kf > n_kf  # every frame observed
            assert fit.record()["frames"] == fit.frames_used.sum() == len(vo.kf_of_frame)
            after = vo.poses_wc()
            moved = [not np.allclose(after[k.frame], before[k.frame]) for k in vo.extra]
            assert all(moved)  # the observed frames took their refined poses
        else:
            assert not vo.extra and fit.record()["frames"] == n_kf
    assert fits[0.1].sigma_deg[1] < 0.8 * fits[0.0].sigma_deg[1], (fits[0.1].sigma_deg, fits[0.0].sigma_deg)
    vo30 = StereoVO(K, clip.calib["baseline_m"], OdometryConfig(), row_time=row_time)
    for t, left, right in frames[:30]:
        assert vo30.process(left, right, t / 3).ok  # the same frames on a 30 Hz clock
    assert not vo30.extra and len(vo30.keyframes) >= 10  # nothing between keyframes is needed


def _edge_pair(seed: int, d_bg: int = 19, d_fg: int = 69, edge: int = 160, H: int = 120, W: int = 320, S: int = 8):
    """A rectified pair, each view the pixel-area mean (S x S) of one scene drawn at 1/S px: a far
    textured plane at d_bg / S px of disparity, a near one at d_fg / S px covering x < edge."""
    import cv2

    rng = np.random.default_rng(seed)

    def tex():
        t = cv2.GaussianBlur(rng.uniform(0, 1, (H * S, (W + 64) * S)).astype(np.float32), (0, 0), float(S))
        return (t - t.mean()) / t.std() * 30

    bg, fg = tex() + 110, tex() + 150
    xs = np.arange(W * S)[None, :]

    def view(sb, sf):
        hi = np.where(xs + sf < edge * S, fg[:, 32 * S + sf:32 * S + sf + W * S], bg[:, 32 * S + sb:32 * S + sb + W * S])
        return cv2.resize(hi, (W, H), interpolation=cv2.INTER_AREA)

    return [np.clip(v + rng.normal(0, 1.5, v.shape), 0, 255).astype(np.uint8) for v in (view(0, 0), view(d_bg, d_fg))]


def test_a_stereo_match_beside_a_nearer_surface_is_not_pulled_toward_it():
    # A far point 4.5 px from a near surface's edge: the VO's 15 px LK window takes in the edge and
    # its match leans toward the near disparity (which the rig's self-calibration reads as a yaw);
    # a 9 px window (rig_stereo_window can give the fit its own) does not, and matches as it does
    # far from edges.
    from stereourban.odometry.stereo_vo import StereoVO, VOSettings

    K = np.array([[300.0, 0, 160], [0, 300, 60], [0, 0, 1]])
    pairs = [_edge_pair(seed) for seed in range(3)]

    vo = StereoVO(K, 0.063, VOSettings())

    def median_error(win, x):
        errs = []
        for left, right in pairs:
            uv = np.stack([np.full(40, x), np.linspace(10, 110, 40)], 1).astype(np.float32)
            uv_r, ok = vo._stereo(left, right, uv, np.full(40, 300 * 0.063 / 2.2), win=win)  # the map's guess, 0.18 px short
            errs.append((uv[:, 0] - uv_r[:, 0] - 19 / 8)[ok])
        e = np.concatenate(errs)
        assert len(e) > 40
        return float(np.median(e))

    own, vos = 9, vo.s.lk_window
    assert vos == 15
    far_from_edges = median_error(own, 250.5)
    assert abs(far_from_edges) < 0.05 and abs(median_error(vos, 250.5) - far_from_edges) < 0.03
    assert abs(median_error(own, 164.5) - far_from_edges) < 0.03
    assert median_error(vos, 164.5) > 0.2


def _plane_pair(shift: int, texture_px: float, seed: int = 0, H: int = 120, W: int = 320, S: int = 8):
    """A rectified pair of one textured plane at shift / S px of disparity, each view the pixel-area
    mean (S x S) of the texture drawn at 1/S px; ``texture_px``: its blur at the views' scale (0.3:
    detail up to the pixel's Nyquist, as one-ray renders alias; 0.5-1: a lens's softness)."""
    import cv2

    rng = np.random.default_rng(seed)
    t = cv2.GaussianBlur(rng.uniform(0, 1, (H * S, (W + 64) * S)).astype(np.float32), (0, 0), texture_px * S)
    t = (t - t.mean()) / t.std() * 30 + 120
    view = lambda s: cv2.resize(t[:, 32 * S + s:32 * S + s + W * S], (W, H), interpolation=cv2.INTER_AREA)
    return [np.clip(v + rng.normal(0, 1.0, v.shape), 0, 255).astype(np.uint8) for v in (view(0), view(shift))]


def test_the_fits_own_stereo_matches_do_not_lean_with_their_sub_pixel_phase():
    # LK interpolates its window bilinearly, which smooths it by an amount that depends on where
    # the window falls between pixels: a match leans by 0.02-0.04 px with its disparity's fraction
    # of a pixel. The fit's own matches (odometry.rig_stereo_upsample) are made on the views
    # upsampled twice, where the lean falls to a quarter or less on a texture as soft as a lens
    # makes it. (Detail up to the pixel's Nyquist, as one-ray renders alias, no upsampling places
    # right: there it leans as much the other way; docs/stages/odometry.md.)
    from types import SimpleNamespace

    from stereourban.odometry.stereo_vo import StereoVO, VOSettings

    K = np.array([[300.0, 0, 160], [0, 300, 60], [0, 0, 1]])
    xs, ys = np.meshgrid(np.arange(40, 290, 10), np.arange(12, 110, 8))
    uv = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)

    def leans(upsample: int, texture_px: float) -> np.ndarray:
        vo = StereoVO(K, 0.063, VOSettings(rig_stereo_upsample=upsample))
        out = []
        for k in range(1, 8):  # disparities 2 + k/8 px
            left, right = _plane_pair(16 + k, texture_px)
            d = (16 + k) / 8
            kf = SimpleNamespace(ids=np.arange(len(uv)), uv_l=uv, uv_r=uv - [round(4 * d) / 4, 0],  # the VO's match
                                 has_r=np.ones(len(uv), bool), matches={})
            vo.points = np.c_[np.zeros((len(uv), 2)), np.full(len(uv), 300 * 0.063 / d)]  # the map's depths
            vo._fit_matches(kf, np.eye(4), left, right)
            ur, _ = kf.matches[vo.s.rig_stereo_window]
            out.append(np.median(uv[:, 0] - ur[:, 0] - d))
        return np.abs(out)

    soft, softer = leans(1, 0.5), leans(1, 1.0)
    assert soft.max() > 0.03 and softer.max() > 0.015
    assert leans(2, 0.5).max() < 0.35 * soft.max() and leans(2, 1.0).max() < 0.005
