"""The synthetic VR180 source: the test bed must be right for tests on it to mean anything."""

import json
import math

import av
import cv2
import numpy as np
import pytest

from conftest import small
from stereourban.geometry.camera import Equirect, Pinhole
from stereourban.geometry.poses import euler_xyz_deg, invert_pose, make_pose, read_tum, rot_xyz_deg
from stereourban.synth.render import Renderer
from stereourban.synth.video import SynthConfig, config_from_rig, make_scene, trajectory
from stereourban.video import spherical


def decode_all(path):
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(s)]
        return s, frames


def test_file_decodes_at_stated_size_fps_and_carries_vr180_metadata(render):
    mp4 = render("sbs")
    with av.open(str(mp4)) as c:
        s = c.streams.video[0]
        assert (s.width, s.height) == (640, 320)
        assert float(s.average_rate) == 10.0
        frames = [f for f in c.decode(s)]
    assert len(frames) == 10
    assert [round(f.time, 6) for f in frames] == [i / 10 for i in range(10)]  # the source clock
    info = spherical.read(mp4)
    assert (info.stereo, info.projection, info.bounds) == ("sbs", "equirect", (0.0, 0.0, 0.25, 0.25))
    assert info.hfov_deg == 180.0 and info.vfov_deg == 180.0
    rig = json.loads((mp4.with_suffix(".gt") / "rig.json").read_text())
    assert (rig["frame_width"], rig["frame_height"], rig["fps"], rig["frames"]) == (640, 320, 10.0, 10)


def test_youtube_16x9_layout_with_non_square_eyes(render):
    mp4 = render("wide", eye_width=320, eye_height=360)
    s, frames = decode_all(mp4)
    assert (s.width, s.height) == (640, 360) and frames[0].shape == (360, 640, 3)


def test_ground_truth_rig_matches_the_stated_baseline_and_misalignment(render):
    mp4 = render("sbs")
    gt = mp4.with_suffix(".gt")
    rig = json.loads((gt / "rig.json").read_text())
    tl, left = read_tum(gt / "left.tum")
    tr, right = read_tum(gt / "right.tum")
    assert np.allclose(tl, np.arange(10) / 10) and np.allclose(tl, tr)
    for L, R in zip(left, right):
        rel = invert_pose(L) @ R
        assert np.linalg.norm(rel[:3, 3]) == pytest.approx(rig["baseline_m"], abs=1e-5)
        assert np.allclose(rel[:3, 3], [0.063, 0, 0], atol=1e-5)
        assert np.allclose(euler_xyz_deg(rel[:3, :3]), rig["misalignment_deg_xyz"], atol=1e-4)
    assert config_from_rig(gt) == small()


def _warp_error(left_img, right_img, rng_left, pose_l, pose_r, eye):
    """Median |left - right warped into left| over textured near pixels, using depth and poses."""
    h, w = rng_left.shape
    rays = eye.rays()
    ok = np.isfinite(rng_left) & (rng_left < 40)
    pts_cam = rays * np.where(ok, rng_left, 0)[..., None]
    pts_w = pts_cam @ pose_l[:3, :3].T + pose_l[:3, 3]
    Tr = invert_pose(pose_r)
    in_r = pts_w @ Tr[:3, :3].T + Tr[:3, 3]
    uv = eye.project(in_r).astype(np.float32)
    warped = cv2.remap(right_img, uv[..., 0], uv[..., 1], cv2.INTER_LINEAR)
    gl = cv2.cvtColor(left_img, cv2.COLOR_RGB2GRAY).astype(np.float32)
    gw = cv2.cvtColor(warped, cv2.COLOR_RGB2GRAY).astype(np.float32)
    grad = np.hypot(cv2.Sobel(gl, cv2.CV_32F, 1, 0), cv2.Sobel(gl, cv2.CV_32F, 0, 1))
    sel = ok & (grad > 40)
    sel[: h // 8] = sel[-h // 8:] = False
    return float(np.median(np.abs(gl - gw)[sel])), int(sel.sum())


def test_both_eyes_see_the_same_world_through_the_ground_truth_poses(render):
    """Warping the decoded right eye into the left with GT depth and poses lines up; ignoring
    the stated misalignment or baseline does not. So the file holds what the GT says."""
    mis = [0.6, -0.8, 0.5]
    mp4 = render("warp", eye_width=640, eye_height=640, seconds=0.2, misalignment_deg=mis, depth_every_s=0.1)
    gt = mp4.with_suffix(".gt")
    _, frames = decode_all(mp4)
    _, left, right = trajectory(config_from_rig(gt))
    eye = Equirect(640, 640)
    rng_l = np.load(gt / "depth" / "000000.npz")["left"].astype(np.float32)
    li, ri = frames[0][:, :640], frames[0][:, 640:]
    err, n = _warp_error(li, ri, rng_l, left[0], right[0], eye)
    no_mis = left[0] @ make_pose(np.eye(3), np.array([0.063, 0, 0]))
    no_base = left[0] @ make_pose(rot_xyz_deg(mis), np.zeros(3))
    err_mis, _ = _warp_error(li, ri, rng_l, left[0], no_mis, eye)
    err_base, _ = _warp_error(li, ri, rng_l, left[0], no_base, eye)
    assert n > 5000
    assert err < 12.0, err
    assert err < 0.6 * err_mis and err < 0.8 * err_base, (err, err_mis, err_base)


def test_range_of_ground_pixels_is_exact():
    cfg = small()
    scene, _ = make_scene(cfg)
    _, left, _ = trajectory(cfg)
    eye = Equirect(200, 200)
    _, rng = Renderer(scene).render(eye, left[0], 0.0)
    d = eye.rays() @ left[0][:3, :3].T
    down = d[..., 2] < -0.3
    t_ground = -left[0][2, 3] / d[..., 2]
    assert np.all(rng[down] <= t_ground[down] + 1e-3)  # nothing is ever seen through the ground
    assert np.mean(np.abs(rng[down] - t_ground[down]) < 1e-3) > 0.8
    assert np.isinf(rng[d[..., 2] > 0.995]).all()  # straight up: sky


def test_pinhole_and_equirect_renders_agree_on_shared_rays():
    """The same world point seen by two camera models has the same colour: one renderer for both."""
    cfg = small()
    scene, _ = make_scene(cfg)
    _, left, _ = trajectory(cfg)
    r = Renderer(scene)
    eq, ph = Equirect(720, 720), Pinhole.from_hfov(320, 240, 80)
    img_eq, _ = r.render(eq, left[0], 0.0)
    img_ph, _ = r.render(ph, left[0], 0.0)
    uv = eq.project(ph.rays()).astype(np.float32)
    resampled = cv2.remap(img_eq, uv[..., 0], uv[..., 1], cv2.INTER_LINEAR)
    assert np.median(np.abs(resampled - img_ph)) < 0.03


def test_walking_presets_move_like_a_walker():
    cfg = SynthConfig(preset="walk", seconds=12.0, fps=30.0)
    t, left, _ = trajectory(cfg)
    xyz = left[:, :3, 3]
    length = np.linalg.norm(np.diff(xyz[:, :2], axis=0), axis=1).sum()
    assert length == pytest.approx(1.3 * 12, rel=0.08)
    fwd = left[:, :3, 2]
    heading = np.degrees(np.arctan2(fwd[:, 0], fwd[:, 1]))
    assert abs(heading[0]) < 15 and heading[-1] == pytest.approx(90, abs=20)  # the right turn
    assert xyz[:, 2].mean() == pytest.approx(1.6, abs=0.03)
    assert 0.008 < xyz[:, 2].std() < 0.04  # head bob
    # bob at step frequency: the dominant vertical frequency is ~1.9 Hz
    z = xyz[:, 2] - xyz[:, 2].mean()
    f = np.fft.rfftfreq(len(z), 1 / 30)[np.argmax(np.abs(np.fft.rfft(z))[1:]) + 1]
    assert f == pytest.approx(1.9, abs=0.2)
    # gravity: the camera's down axis stays within a few degrees of world -z
    down = left[:, :3, 1]
    assert np.degrees(np.arccos(np.clip(-down[:, 2], -1, 1))).max() < 8


def test_standing_preset_looks_around_without_walking():
    t, left, _ = trajectory(SynthConfig(preset="stand", seconds=8.0))
    xyz = left[:, :3, 3]
    assert np.linalg.norm(xyz[:, :2] - xyz[0, :2], axis=1).max() < 0.1
    fwd = left[:, :3, 2]
    heading = np.degrees(np.unwrap(np.arctan2(fwd[:, 0], fwd[:, 1])))
    assert heading.max() - heading.min() > 60


def test_crowd_preset_has_moving_pedestrians():
    scene, _ = make_scene(SynthConfig(preset="crowd"))
    assert len(scene.pedestrians) >= 20
    a, b = scene.pedestrians[0].boxes(0.0), scene.pedestrians[0].boxes(1.0)
    moved = np.linalg.norm(((a[1].lo + a[1].hi) - (b[1].lo + b[1].hi))[:2] / 2)
    assert 0.8 < moved < 1.7  # walking speed: 0.9-1.6 m/s
    scene_w, _ = make_scene(SynthConfig(preset="walk"))
    assert 3 <= len(scene_w.pedestrians) < len(scene.pedestrians)


def test_rendering_is_deterministic(render, synth_dir):
    a = render("sbs")
    b = render("sbs-again")
    _, fa = decode_all(a)
    _, fb = decode_all(b)
    assert all(np.array_equal(x, y) for x, y in zip(fa, fb))


def test_scene_scale_is_metric():
    """Photo textures are at metric scale: a brick course ~ 10 cm, not a repeat of the whole photo."""
    from stereourban.synth import textures as tx

    m = tx.material("brick_red")
    assert 250 < m.texels_per_m < 500  # 512 px photo over 1.4 m
    assert math.isclose(tx.material("asphalt").texels_per_m, 512 / 1.2, rel_tol=1e-6)


def test_corpus_layouts_mirror_detour_and_pause_do_what_they_say():
    import dataclasses

    from stereourban.synth import video as V
    from stereourban.synth.corpus import CorpusConfig, corpus_configs

    base = SynthConfig(preset="walk", seconds=16.0, fps=5.0, eye_width=96, eye_height=96, seed=3, noise_sigma=0.0,
                       first_straight_m=10.0, street_half_m=10.0)
    # mirror: the ground truth is the mirror image (a left turn), and the left eye sees the flipped view
    _, left, right = trajectory(base)
    mir = dataclasses.replace(base, mirror=True)
    _, mleft, mright = trajectory(mir)
    S = np.diag([-1.0, 1, 1, 1])
    assert np.allclose(mleft, S @ left @ S)
    assert mleft[0, 0, 3] == pytest.approx(-6.5, abs=0.03) and mleft[-1, 0, 3] < -8  # starts 1.5 m from the west kerb, turns west
    assert np.allclose(np.linalg.det(mleft[:, :3, :3]), 1.0)  # proper rotations
    assert np.allclose(np.linalg.inv(mleft[5]) @ mright[5], V.rig_transform(base))  # the rig is the rig
    frames = {}
    for cfg in (base, mir):
        V._init_worker(dataclasses.asdict(cfg))
        frames[cfg.mirror] = V._render_frame(40)[0]
    w = base.eye_width
    assert np.array_equal(frames[True][:, :w], frames[False][:, :w][:, ::-1])
    # a detour: the sidestep reaches its offset at the obstacle, which stands on the walker's line
    det = dataclasses.replace(base, detours=[[5.0, 0.8]])
    _, dleft, _ = trajectory(det)
    plan, _ = V._plan(det)
    s = np.cumsum(np.r_[0, np.linalg.norm(np.diff(left[:, :2, 3], axis=0), axis=1)])
    at = int(np.argmin(np.abs(s - 5.0)))
    assert dleft[at, 0, 3] - left[at, 0, 3] == pytest.approx(0.8, abs=0.03)  # 0.8 m to the right (east) of the line
    box = V.obstacles(plan)[0]
    assert box.lo[0] < 6.5 < box.hi[0] and box.lo[1] < 2.0 + 5.0 < box.hi[1]
    assert any(np.allclose(b.lo, box.lo) for b in V.make_scene(det)[0].boxes)
    # a pause: the walker stands still (and stops bobbing) for its duration
    pz = dataclasses.replace(base, pauses=[[6.0, 3.0]])
    t, pleft, _ = trajectory(pz)
    still = (t > 6.0) & (t < 9.0)
    steps = np.linalg.norm(np.diff(pleft[:, :2, 3], axis=0), axis=1) * base.fps
    assert steps[still[1:]].max() < 0.05 and steps[~still[1:]].mean() > 1.0
    # the corpus's split is the one its pipeline config names, which shard splits by
    from stereourban.runner.pipeline import load_config

    sh = load_config("pipelines/corpus.toml").shard
    cc = CorpusConfig().with_split(sh.val_videos, sh.test_videos)
    assert [n for n in cc.names() if cc.split_of(n) == "test"] == sh.test_videos == [f"corpus-{i:03d}" for i in range(14, 18)]
    assert cc.split_of("corpus-012") == "val" and cc.split_of("corpus-000") == "train"
    with pytest.raises(ValueError, match="in both val_videos and test_videos"):
        cc.with_split(["corpus-001"], ["corpus-001"])
    kinds = [(c.turn_deg, c.mirror, bool(c.detours), bool(c.pauses), c.preset) for c, _ in corpus_configs(cc).values()]
    assert {k[0] for k in kinds} == {0.0, 90.0} and {k[1] for k in kinds} == {False, True}
    assert any(k[2] for k in kinds) and any(k[3] for k in kinds) and {k[4] for k in kinds} == {"walk", "crowd"}


def test_rolling_shutter_renders_each_row_from_its_own_time():
    """Row v of a rolling-shutter image is exactly the global-shutter image taken at that row's
    time, t + ((v + 1/2) / H - 1/2) R: per-row rays, not a warp of one frame."""
    from stereourban.synth.video import fine_poses

    cfg = SynthConfig(preset="crowd", seconds=2.0, eye_width=96, eye_height=96, seed=3)
    scene, _ = make_scene(cfg)
    ft, fl = fine_poses(cfg)
    step = ft[1] - ft[0]
    pose_at = lambda t: fl[int(round((t - ft[0]) / step))]
    eye, r = Equirect(96, 96, 180.0, 180.0), Renderer(scene)
    t, R = 1.0, 0.03
    rs_rgb, rs_range = r.render_rolling(eye, pose_at, t, R)
    _, still = r.render(eye, pose_at(t), t)
    moved = 0
    for v in (3, 30, 48, 70, 93):
        tv = t + ((v + 0.5) / 96 - 0.5) * R
        _, at_tv = r.render(eye, pose_at(tv), tv)
        fin = np.isfinite(at_tv[v]) & np.isfinite(rs_range[v])
        static = fin & np.isfinite(still[v])
        static[static] = np.abs(at_tv[v][static] - still[v][static]) < 0.5  # pedestrians move linearly over the readout
        assert np.allclose(rs_range[v][static], at_tv[v][static], atol=2e-3)
        moved += int(np.sum(np.abs(still[v][fin] - at_tv[v][fin]) > 1e-3))
    assert moved > 20  # and the rows differ from the middle row's frame: the camera moved


def test_camera_nuisances_are_rendered_and_recorded(render):
    """Blur softens, auto exposure steps the brightness by the recorded gains, the right eye has
    its recorded colour, and the streamed copy is VP9 at the scaled bitrate with its metadata."""
    _, clean = decode_all(render("nuis-clean", fps=30.0, seconds=0.5, eye_width=128, eye_height=128))
    # a long exposure of a fast turn, so that the blur spans pixels at this size
    _, blur = decode_all(render("nuis-blur", preset="stand", seconds=0.5, eye_width=128, eye_height=128,
                                exposure_ms=90.0, exposure_samples=5, noise_sigma=0.0))
    _, sharp = decode_all(render("nuis-sharp", preset="stand", seconds=0.5, eye_width=128, eye_height=128, noise_sigma=0.0))
    lap = lambda f: float(cv2.Laplacian(cv2.cvtColor(f, cv2.COLOR_RGB2GRAY), cv2.CV_32F).var())
    assert np.mean([lap(b) for b in blur]) < 0.9 * np.mean([lap(s) for s in sharp])
    mp4 = render("nuis-exp", fps=30.0, seconds=2.0, eye_width=64, eye_height=64, exposure_steps=3,
                 eye_colour=[1.1, 1.0, 0.9])
    gt = mp4.with_suffix(".gt")
    gains = np.loadtxt(gt / "exposure.csv", delimiter=",", skiprows=1)
    assert gains.shape == (60, 4) and gains[:, 1].max() / gains[:, 1].min() > 1.09
    _, frames = decode_all(mp4)
    lum = np.array([f[:, :64].astype(float).mean() for f in frames])
    k = np.argmax(np.abs(np.log(gains[:, 1])))
    assert lum[k] / lum[0] == pytest.approx(gains[k, 1] / gains[0, 1], rel=0.06)
    rgb_l, rgb_r = frames[0][:, :64].reshape(-1, 3).mean(0), frames[0][:, 64:].reshape(-1, 3).mean(0)
    assert rgb_r[0] / rgb_l[0] > rgb_r[2] / rgb_l[2] * 1.12  # the right eye: redder, less blue
    # and the probe's content check still takes the halves for two views of one scene
    from stereourban.video.content import stereo_evidence

    assert np.median([stereo_evidence(f[:, :64], f[:, 64:])["hist_corr"] for f in frames[::10]]) > 0.6  # refused below 0.5
    rig = json.loads((gt / "rig.json").read_text())
    assert rig["nuisances"]["exposure_steps"] == 3 and rig["nuisances"]["right_eye_gain_rgb"][0] == pytest.approx(1.1385)
    streamed = render("nuis-stream", fps=30.0, seconds=0.5, eye_width=128, eye_height=128, stream_mbps_4k=12.0)
    with av.open(str(streamed)) as c:
        assert c.streams.video[0].codec_context.name == "vp9"
    info = spherical.read(streamed)
    assert info.stereo == "sbs", info
    assert info.projection == "equirect"
    rig = json.loads((streamed.with_suffix(".gt") / "rig.json").read_text())
    assert rig["nuisances"]["stream"]["kbps"] == round(12000 * 256 * 128 * 30 / (3840 * 2160 * 30))
    assert not (streamed.with_suffix(".gt") / "master.mp4").exists()
    assert len(clean) == len(decode_all(streamed)[1]) == 15


def test_nuisance_settings_are_checked():
    from stereourban.config import ConfigError

    for bad in (dict(rolling_shutter_ms=40.0), dict(exposure_ms=-1.0), dict(stream_codec="h264"),
                dict(eye_colour=[1.0, 1.0])):
        with pytest.raises(ConfigError):
            small(fps=30.0, **bad).validate()


def test_pixel_samples_average_the_pixel_area():
    """n x n rays per pixel give the pixel's mean colour (a sensor integrates its area) and the
    range of the rays' mean inverse range; one ray per pixel aliases, the average does not."""
    from stereourban.config import ConfigError
    from stereourban.synth.video import eye_model, pixel_area

    # a pixel half sky, half a wall at 2 m: the mean disparity is that of 4 m
    rgb = np.zeros((2, 2, 3), np.float32)
    rgb[0] = 1.0
    rng = np.array([[np.inf, np.inf], [2.0, 2.0]], np.float32)
    col, r = pixel_area(rgb, rng, 2)
    assert col.shape == (1, 1, 3) and col[0, 0, 0] == pytest.approx(0.5)
    assert r[0, 0] == pytest.approx(4.0)
    assert np.isinf(pixel_area(rgb, np.full((2, 2), np.inf, np.float32), 2)[1]).all()
    cfg = small()
    assert eye_model(cfg, 2).width == 2 * eye_model(cfg).width
    # the same view rendered both ways: the 2 x 2 image is the finer render's block mean, and it is
    # smoother than the one-ray render of the same pixels (less aliasing of far texture)
    scene, _ = make_scene(cfg)
    _, left, _ = trajectory(cfg)
    r = Renderer(scene)
    one, _ = r.render(Equirect(160, 160), left[0], 0.0)
    fine, fine_rng = r.render(Equirect(320, 320), left[0], 0.0)
    avg, avg_rng = pixel_area(fine, fine_rng, 2)
    assert avg.shape == one.shape and avg_rng.shape == one.shape[:2]
    assert np.allclose(avg[10, 20], fine[20:22, 40:42].reshape(-1, 3).mean(0), atol=1e-6)
    assert np.median(np.abs(avg - one)) < 0.03  # the same picture
    hf = lambda img: float(np.abs(cv2.Laplacian(img.mean(-1), cv2.CV_32F)).mean())
    assert hf(avg) < hf(one)
    with pytest.raises(ConfigError, match="pixel_samples"):
        small(pixel_samples=5).validate()
