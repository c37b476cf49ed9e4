"""Rectification against the renderer's ground truth, clip planning, and bad input."""

import json

import av
import cv2
import numpy as np
import pytest

from stereourban.clips import RectifiedClip
from stereourban.runner.pipeline import PipelineConfig
from stereourban.stages.rectify import RectifyConfig
from stereourban.runner.executor import StageContext, run_stage
from stereourban.geometry.camera import Equirect, Pinhole
from stereourban.geometry.poses import invert_pose, make_pose
from stereourban.ledger import Ledger
from stereourban.manifest import Source
from stereourban.stages import download, probe, rectify
from stereourban.stages.rectify import plan_clips, rectify_clip
from stereourban.synth.render import Renderer
from stereourban.synth.video import config_from_rig, make_scene, trajectory
from stereourban.video.probe import probe as probe_file
from stereourban.workspace import Workspace

MIS = [0.3, -0.4, 0.25]


def test_plan_clips_lengths_remainders_and_frame_numbers():
    plans, _ = plan_clips("v", 130.0, 30.0, 60.0, 10.0, 10.0)
    assert [(p.start_s, p.end_s) for p in plans] == [(0, 60), (60, 120), (120, 130)]
    assert [p.clip_id for p in plans] == ["v-c000", "v-c001", "v-c002"]
    assert plans[0].frame_index[:4] == [0, 3, 6, 9] and len(plans[0].frame_index) == 600
    plans, _ = plan_clips("v", 125.0, 30.0, 60.0, 10.0, 10.0)
    assert [(p.start_s, p.end_s) for p in plans] == [(0, 60), (60, 125)]  # a 5 s remainder joins
    plans, _ = plan_clips("v", 100.0, 29.97, 60.0, 10.0, 10.0, start_s=12.5, end_s=40.0)
    assert [(p.start_s, p.end_s) for p in plans] == [(12.5, 40.0)]
    assert plans[0].frame_index[:3] == [375, 375 + 3, 375 + 6]  # round(12.5 * 29.97) = 375
    assert plans[0].frame_index[10] == round(13.5 * 29.97)
    plans, notes = plan_clips("v", 8.0, 30.0, 60.0, 10.0, 10.0)
    assert plans == [] and "shorter than rectify.min_clip_s" in notes[0]


def ctx_for(tmp_path, **rect):
    cfg = PipelineConfig()
    cfg.executor.progress = False
    cfg.rectify = RectifyConfig(min_clip_s=1.0, **rect)
    return StageContext(Workspace(tmp_path / "ws"), cfg)


def run_pipeline(ctx, mp4, vid="v", **src):
    sources = [Source(vid, str(mp4), **src)]
    for stage in (download.STAGE, probe.STAGE, rectify.STAGE):
        run_stage(stage, sources, ctx, progress=False)
    with Ledger(ctx.workspace.ledger_path) as led:
        return {e.item: e for e in led.entries("rectify")}


@pytest.fixture(scope="module")
def misaligned(tmp_path_factory, render):
    mp4 = render("rect", eye_width=800, eye_height=800, seconds=3.0, misalignment_deg=MIS, depth_every_s=1.0,
                 gop_s=1.0)
    ctx = ctx_for(tmp_path_factory.mktemp("rect"), preview=True)
    return mp4, ctx, run_pipeline(ctx, mp4)


def test_misalignment_is_estimated_within_0_05_degrees(misaligned):
    _, _, led = misaligned
    clip = led["v-c000"]
    assert clip.status == "done", clip.reason
    est = clip.figures["misalignment"]["euler_xyz_deg"]
    assert np.allclose(est, MIS, atol=0.05), est
    assert clip.figures["residual_dy_px"]["p90"] < 1.0


def _gt_points(mp4, frame):
    gt = mp4.with_suffix(".gt")
    cfg = config_from_rig(gt)
    t, left, right = trajectory(cfg)
    rng = np.load(gt / "depth" / f"{frame:06d}.npz")["left"].astype(np.float32)
    eye = Equirect(cfg.eye_width, cfg.eye_height)
    ok = np.isfinite(rng) & (rng > 2) & (rng < 40)
    rays = eye.rays()[ok]
    pts_cam = rays * rng[ok][:, None]
    return cfg, left[frame], right[frame], pts_cam[::37]


def test_world_points_land_on_one_row_at_disparity_f_b_over_z(misaligned):
    mp4, ctx, _ = misaligned
    _assert_rows_and_disparity(mp4, ctx)


def test_rows_and_disparity_without_misalignment(tmp_path, render):
    mp4 = render("rect0", eye_width=640, eye_height=640, seconds=2.0, misalignment_deg=[0, 0, 0], gop_s=1.0)
    ctx = ctx_for(tmp_path)
    run_pipeline(ctx, mp4)
    _assert_rows_and_disparity(mp4, ctx)


def _assert_rows_and_disparity(mp4, ctx):
    clip = RectifiedClip(ctx.workspace.clip_dir("v-c000"))
    cal = clip.calib
    fx, fy, cx, cy = cal["K"]
    R_est = np.array(cal["R_right_in_left"])
    cfg, L, Rp, pts = _gt_points(mp4, 0)
    pts = pts[pts[:, 2] > 1.0]
    pts = pts[(np.abs(pts[:, 0] / pts[:, 2]) < 0.95) & (np.abs(pts[:, 1] / pts[:, 2]) < 0.7)]  # inside the view
    ul, vl = fx * pts[:, 0] / pts[:, 2] + cx, fy * pts[:, 1] / pts[:, 2] + cy
    # where the rectified right image shows them: true ray in the right lens, rotated by our estimate
    rel = invert_pose(Rp) @ L
    in_right = pts @ rel[:3, :3].T + rel[:3, 3]
    d = in_right @ R_est.T
    ur, vr = fx * d[:, 0] / d[:, 2] + cx, fy * d[:, 1] / d[:, 2] + cy
    assert len(pts) > 200
    assert np.percentile(np.abs(vl - vr), 95) < 0.25
    disparity_true = fx * cfg.baseline_m / pts[:, 2]
    assert np.percentile(np.abs((ul - ur) - disparity_true), 95) < 0.25


def test_rectified_images_agree_with_direct_pinhole_renders(misaligned):
    mp4, ctx, _ = misaligned
    clip = RectifiedClip(ctx.workspace.clip_dir("v-c000"))
    cal = clip.calib
    pin = Pinhole(cal["width"], cal["height"], *cal["K"])
    cfg = config_from_rig(mp4.with_suffix(".gt"))
    scene, _ = make_scene(cfg)
    _, left, _ = trajectory(cfg)
    r = Renderer(scene)
    idx, ts, li, ri = next(clip.pairs())
    assert idx == 0 and ts == 0.0
    want_l = (np.clip(r.render(pin, left[0], 0.0)[0], 0, 1) * 255).astype(np.float32)
    right_rect_pose = left[0] @ make_pose(np.eye(3), np.array([cfg.baseline_m, 0, 0]))
    want_r = (np.clip(r.render(pin, right_rect_pose, 0.0)[0], 0, 1) * 255).astype(np.float32)
    g = lambda x: cv2.cvtColor(x.astype(np.uint8), cv2.COLOR_RGB2GRAY).astype(np.float32)
    win = cv2.createHanningWindow((pin.width, pin.height), cv2.CV_32F)
    for got, want in ((li, want_l), (ri, want_r)):
        (dx, dy), peak = cv2.phaseCorrelate(g(want), g(got), win)
        assert np.hypot(dx, dy) < 0.1 and peak > 0.8, (dx, dy, peak)  # registered to a tenth of a pixel
        assert np.median(np.abs(g(got) - g(want))) < 4  # and the same picture (noise, codec, resampling aside)


def test_outputs_timestamps_and_preview(misaligned):
    mp4, ctx, led = misaligned
    clip = RectifiedClip(ctx.workspace.clip_dir("v-c000"))
    fr = clip.frames
    assert fr["frame_index"] == list(range(30)) and np.allclose(fr["timestamp_s"], np.arange(30) / 10)
    with av.open(str(clip.video)) as c:
        s = c.streams.video[0]
        assert (s.width, s.height) == (1280, 480) and s.frames == 30
    assert clip.calib["baseline_m"] == 0.063 and np.allclose(clip.calib["K"], [320.0, 320.0, 319.5, 239.5])
    for name in ("preview.png", "anaglyph.png"):
        img = cv2.imread(str(clip.root / name))
        assert img is not None and img.shape[0] == 480
    assert led["v"].figures["clips_done"] == ["v-c000"]


def test_without_misalignment_the_estimate_is_zero(tmp_path, render):
    mp4 = render("rect0", eye_width=640, eye_height=640, seconds=2.0, misalignment_deg=[0, 0, 0], gop_s=1.0)
    led = run_pipeline(ctx_for(tmp_path), mp4)
    est = led["v-c000"].figures["misalignment"]["euler_xyz_deg"]
    assert np.allclose(est, 0, atol=0.05), est


def test_uncorrected_misalignment_fails_the_residual_check(tmp_path, render):
    mp4 = render("rect-big", eye_width=640, eye_height=640, seconds=2.0, misalignment_deg=[0.8, -0.5, 0.6], gop_s=1.0)
    led = run_pipeline(ctx_for(tmp_path, estimate_misalignment=False), mp4)
    assert led["v-c000"].status == "failed"
    assert "residual vertical disparity p90" in led["v-c000"].reason
    assert led["v"].status == "failed"


def test_top_bottom_source_and_source_clock_with_start_s(tmp_path, render):
    mp4 = render("rect-tb", layout="tb", eye_width=640, eye_height=640, seconds=3.0, fps=20.0,
                 misalignment_deg=MIS, gop_s=1.0)
    led = run_pipeline(ctx_for(tmp_path, rate_hz=5.0), mp4, start_s=1.0)
    assert led["v-c000"].status == "done", led["v-c000"].reason
    assert np.allclose(led["v-c000"].figures["misalignment"]["euler_xyz_deg"], MIS, atol=0.08)
    fr = RectifiedClip(Workspace(tmp_path / "ws").clip_dir("v-c000")).frames
    assert fr["frame_index"] == list(range(20, 60, 4))
    assert np.allclose(fr["timestamp_s"], np.array(fr["frame_index"]) / 20.0)


def test_a_view_wider_than_the_eye_fails_the_clip(tmp_path, render):
    mp4 = render("sbs")
    p = probe_file(mp4).to_dict()
    p["eye_hfov_deg"] = 60.0
    plans, _ = plan_clips("v", p["duration_s"], p["fps"], 60, 0.5, 10)
    with pytest.raises(Exception, match="does not fit in the eye's 60x180 deg field of view"):
        rectify_clip(str(mp4), p, plans[0], RectifyConfig(), tmp_path, 0.063, False)


def _damaged_copy(src, dst, change) -> None:
    """``src`` remuxed into ``dst``, each packet replaced by ``change(packet, time_s)`` (None drops it)."""
    with av.open(str(src)) as i, av.open(str(dst), "w", format="mp4") as o:
        ist = i.streams.video[0]
        ost = o.add_stream_from_template(ist)
        for pkt in i.demux(ist):
            if pkt.dts is None:
                continue
            pkt = change(pkt, float(pkt.pts * ist.time_base))
            if pkt is not None:
                pkt.stream = ost
                o.mux(pkt)


def test_a_gap_in_the_source_keeps_the_source_clock(tmp_path, render):
    """Packets lost mid-clip (a damaged upload): the frames after the gap keep their own times."""
    src = render("gappy", seconds=3.0, fps=10.0, gop_s=1.0, eye_width=480, eye_height=480)
    gappy = tmp_path / "gappy.mp4"
    _damaged_copy(src, gappy, lambda pkt, t: None if 1.0 <= t < 2.0 else pkt)  # one whole GOP gone
    with pytest.raises(Exception, match="truncated or corrupt"):
        probe_file(gappy)  # probe already refuses such a file; rectify must still be safe with one
    p = probe_file(src).to_dict()
    plans, _ = plan_clips("v", 3.0, 10.0, 60, 0.5, 10)
    (tmp_path / "out").mkdir()
    with pytest.raises(Exception, match="frames missing"):
        rectify_clip(str(gappy), p, plans[0], RectifyConfig(), tmp_path / "out", 0.063, False)
    fr = json.loads((tmp_path / "out" / "frames.json").read_text())
    assert fr["frame_index"] == [*range(0, 10), *range(20, 30)]
    assert fr["timestamp_s"][10] == 2.0


def test_undecodable_data_mid_clip_fails_the_clip_with_where_it_is(tmp_path, render):
    """Packets 1.2-1.5 s overwritten with noise (a damaged download): the clip fails, naming the
    spot and the last good frame, and writes no frame list that could shift time."""
    src = render("gappy", seconds=3.0, fps=10.0, gop_s=1.0, eye_width=480, eye_height=480)
    bad = tmp_path / "bad.mp4"
    rng = np.random.default_rng(0)

    def noise(pkt, t):
        if not 1.2 <= t < 1.5:
            return pkt
        data = bytearray(bytes(pkt))
        data[8:] = rng.integers(0, 256, len(data) - 8, dtype=np.uint8).tobytes()  # NAL sizes kept
        out = av.Packet(bytes(data))
        out.pts, out.dts, out.time_base, out.is_keyframe = pkt.pts, pkt.dts, pkt.time_base, pkt.is_keyframe
        return out

    _damaged_copy(src, bad, noise)
    p = probe_file(src).to_dict()
    plans, _ = plan_clips("v", 3.0, 10.0, 60, 0.5, 10)
    (tmp_path / "out").mkdir()
    with pytest.raises(Exception, match=r"undecodable data near 1\.[0-4]\d s .*the last frame decoded before it is at "
                                        r"(0\.[5-9]|1\.[01])0 s"):
        rectify_clip(str(bad), p, plans[0], RectifyConfig(), tmp_path / "out", 0.063, False)
    assert not (tmp_path / "out" / "frames.json").exists()


def test_ffvhuff_stores_exactly_the_remap_and_h264_is_near_it(misaligned, tmp_path):
    """codec ffvhuff stores exactly what the remap made (rectified.avi); the default h264
    (rectified.mp4) is within x264's CRF 12 of it. Both read back through the same reader."""
    from stereourban.geometry.rectify import build_map
    from stereourban.video.probe import eye_rects

    mp4, ctx, _ = misaligned
    h264 = RectifiedClip(ctx.workspace.clip_dir("v-c000"))
    assert h264.video.name == "rectified.mp4"
    cal = h264.calib
    p = probe_file(mp4).to_dict()
    plans, _ = plan_clips("v", p["duration_s"], p["fps"], 60, 0.5, 10)
    rectify_clip(str(mp4), p, plans[0], RectifyConfig(codec="ffvhuff"), tmp_path, 0.063, False)
    lossless = RectifiedClip(tmp_path)
    assert lossless.video.name == "rectified.avi" and lossless.exists()
    assert lossless.calib["R_right_in_left"] == cal["R_right_in_left"]  # the same estimate, the same maps
    # what the remap makes of source frame 0, with the clip's own rotation
    eye = Equirect(p["eye_width"], p["eye_height"], p["eye_hfov_deg"], p["eye_vfov_deg"])
    pin = Pinhole(cal["width"], cal["height"], *cal["K"])
    (lx, ly, _, _), (rx, ry, _, _) = eye_rects(p["layout"], p["width"], p["height"])
    R = np.array(cal["R_right_in_left"])

    def luma(path):  # frame 0's Y plane as stored (no range conversion)
        with av.open(str(path)) as c:
            f = next(c.decode(video=0))
        return np.frombuffer(f.planes[0], np.uint8).reshape(f.height, f.planes[0].line_size)[:, :f.width]

    y = luma(mp4)
    want = [build_map(eye, pin, np.eye(3), (lx, ly)).apply(y), build_map(eye, pin, R.T, (rx, ry)).apply(y)]
    got, near = luma(lossless.video), luma(h264.video)
    assert np.array_equal(got, np.hstack(want))
    for h, ref in ((near[:, :640], want[0]), (near[:, 640:], want[1])):
        mse = np.mean((h.astype(float) - ref) ** 2)
        assert 10 * np.log10(255 ** 2 / mse) > 40  # CRF 12: near-lossless luma
    assert len(list(h264.pairs())) == len(list(lossless.pairs())) == 30


def test_an_unknown_codec_is_a_config_error(tmp_path):
    from stereourban.config import ConfigError

    ctx = ctx_for(tmp_path, codec="prores")
    with pytest.raises(ConfigError, match="rectify.codec: unknown codec 'prores' .choose from h264, ffvhuff"):
        rectify.STAGE.check(ctx.config)
