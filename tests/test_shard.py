"""The shard stage on a rendered walk: contract columns, labels against the renderer's ground
truth, depth and tracks against the true geometry, reproducible and atomic shards, readers."""

import gc
import hashlib

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from stereourban.cli import app
from stereourban.clips import RectifiedClip
from stereourban.dataset import shards as shardmod
from stereourban.dataset.depth import decode_png_mm, disparity
from stereourban.dataset.labels import Trajectory, to_ground
from stereourban.dataset.loader import GroupedSampler, ShardDataset, collate
from stereourban.dataset.people import HOGPeople, PeopleSettings, people_tags
from stereourban.runner.executor import StageContext, run_stage
from stereourban.geometry.camera import Pinhole
from stereourban.geometry.poses import read_tum
from stereourban.manifest import Source
from stereourban.stages import shard
from stereourban.synth.render import Renderer
from stereourban.synth.video import config_from_rig, make_scene
from test_odometry import make_ctx, pipeline

UP = np.array([0.0, 0.0, 1.0])


def shard_ctx(root):
    ctx = make_ctx(root)
    s = ctx.config.shard
    s.rate_hz, s.stride_s, s.arrived_steps, s.far_steps = 2.0, 0.5, [3, 5], [5, 8]
    return ctx


@pytest.fixture(scope="module")
def walk(tmp_path_factory, render):
    mp4 = render("o-walk", preset="walk", eye_width=960, eye_height=960, seconds=6.0, gop_s=1.0)  # as test_odometry
    ctx = shard_ctx(tmp_path_factory.mktemp("shard") / "ws")
    pipeline(ctx, [Source("walk", str(mp4), license="CC-BY-4.0")])
    summary = run_stage(shard.STAGE, [Source("walk", str(mp4), license="CC-BY-4.0")], ctx, progress=False)
    assert summary.done == 1, summary.failures
    df = pd.read_parquet(ctx.workspace.root / "shards")  # pandas reads the folder directly
    return mp4, ctx, df


def gt_scene(mp4):
    cfg = config_from_rig(mp4.with_suffix(".gt"))
    return Renderer(make_scene(cfg)[0])


def test_rows_follow_the_contract(walk):
    mp4, ctx, df = walk
    assert len(df) == 3 and set(df.split) == {"train"}
    for col in ("clip_id", "video_id", "frame_index", "timestamp_s", "left_jpeg", "right_jpeg", "intrinsics",
                "baseline_m", "pose", "past_xy", "future_xy", "target_xy", "arrived", "scenarios"):
        assert col in df.columns
    schema = pq.read_schema(next((ctx.workspace.root / "shards").glob("*.parquet")))
    assert str(schema.field("intrinsics").type) == "list<element: float>" and str(schema.field("pose").type) == "list<element: double>"
    assert (df.clip_id == "walk-c000").all() and (df.video_id == "walk").all()
    assert np.allclose(df.timestamp_s, df.frame_index / 10.0)  # the render is 10 fps: the source clock
    assert np.allclose(df.timestamp_s, [2.0, 2.5, 3.0])
    calib = RectifiedClip(ctx.workspace.clip_dir("walk-c000")).calib
    assert np.allclose(np.stack(df.intrinsics), calib["K"]) and np.allclose(df.baseline_m, 0.063)
    t, poses = read_tum(ctx.workspace.odometry_dir() / "walk-c000.tum")
    for _, r in df.iterrows():
        i = int(np.argmin(np.abs(t - r.timestamp_s)))
        assert np.allclose(np.reshape(r.pose, (4, 4)), poses[i], atol=1e-6)
        assert len(r.past_xy) == 10 and np.allclose(r.past_xy[-2:], 0) and len(r.future_xy) == 10
        assert set(r.scenarios) <= set(shardmod.SCENARIOS) and len(r.scenarios) >= 1
        assert 3 <= r.target_step <= 8 and (r.target_step <= 5 if r.arrived else r.target_step >= 5)
        assert len(r.context_jpeg) == 4 and len(r.depth_png) == 5 and len(r.tracks_vis) == 5 * 16 * 12
    rec = shardmod.read_dataset(ctx.workspace.root / "shards")
    assert rec["counts"] == {"train": 3, "val": 0, "test": 0} and rec["sources"][0]["license"] == "CC-BY-4.0"
    assert rec["config"]["rate_hz"] == 2.0 and rec["schema_version"] == shardmod.SCHEMA_VERSION


def test_waypoints_agree_with_the_ground_truth_trajectory(walk):
    mp4, ctx, df = walk
    gt_t, gt_poses = read_tum(mp4.with_suffix(".gt") / "left.tum")
    gt = Trajectory(gt_t, gt_poses)
    for _, r in df.iterrows():
        t = r.timestamp_s
        true_future = to_ground(gt.position(t + 0.5 * np.arange(1, 6)), gt.pose(t), UP)
        true_past = to_ground(gt.position(np.asarray(r.context_timestamp_s)), gt.pose(t), UP)
        ours = np.reshape(r.future_xy, (5, 2))
        dist = np.linalg.norm(true_future, axis=1)
        # the odometry's error over a few metres (~1 %) plus the 'up' estimate's: 3 % + 3 cm
        assert np.all(np.linalg.norm(ours - true_future, axis=1) < 0.03 * dist + 0.03), (ours, true_future)
        assert np.allclose(np.reshape(r.past_xy, (5, 2)), true_past, atol=0.06)
        assert abs(np.dot(r.up, [0, -1, 0])) > 0.99  # the first camera looked level: up is its -y


def test_depth_agrees_with_the_rendered_geometry(walk):
    mp4, ctx, df = walk
    gt_t, gt_poses = read_tum(mp4.with_suffix(".gt") / "left.tum")
    cal = RectifiedClip(ctx.workspace.clip_dir("walk-c000")).calib
    cam = Pinhole(cal["width"], cal["height"], *cal["K"])
    r = df.iloc[1]
    i = int(np.argmin(np.abs(gt_t - r.timestamp_s)))
    _, rng = gt_scene(mp4).render(cam, gt_poses[i], float(gt_t[i]))
    true_z = rng * cam.rays()[..., 2]  # range along the ray -> depth along the optical axis
    ours = decode_png_mm(r.depth_png[-1])
    h, w = ours.shape
    assert (w, h) == (160, 120) and list(r.depth_size) == [160, 120]
    import cv2

    ref = cv2.resize(np.where(np.isfinite(true_z), true_z, 0).astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    near = (ref > 0) & (ref < 6)  # where a 6 cm baseline measures depth (NOTES: ~0.3 m noise at 5 m)
    ok = near & (ours > 0)
    assert ok.sum() > 0.7 * near.sum()
    rel = np.abs(ours[ok] - ref[ok]) / ref[ok]
    assert np.median(rel) < 0.05, np.median(rel)
    assert not (ours > 25).any()  # no made-up far depth: beyond ~20 m (1 px disparity) it is invalid


def test_tracks_follow_projected_ground_truth_points(walk):
    mp4, ctx, df = walk
    gt_t, gt_poses = read_tum(mp4.with_suffix(".gt") / "left.tum")
    cal = RectifiedClip(ctx.workspace.clip_dir("walk-c000")).calib
    cam = Pinhole(cal["width"], cal["height"], *cal["K"])
    renderer = gt_scene(mp4)
    r = df.iloc[2]
    xy = np.reshape(r.tracks_xy, (5, -1, 2))
    vis = np.reshape(r.tracks_vis, (5, -1))
    cur = int(np.argmin(np.abs(gt_t - r.timestamp_s)))
    _, rng = renderer.render(cam, gt_poses[cur], float(gt_t[cur]))
    q = xy[-1]  # the query grid in the current frame
    rays = np.stack([(q[:, 0] - cam.cx) / cam.fx, (q[:, 1] - cam.cy) / cam.fy, np.ones(len(q))], 1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)  # through the exact sub-pixel query
    dist = rng[np.round(q[:, 1]).astype(int), np.round(q[:, 0]).astype(int)]
    dist = np.where(np.isfinite(dist), dist, 0.0)  # sky: no point
    world = gt_poses[cur][:3, :3] @ (rays * dist[:, None]).T + gt_poses[cur][:3, 3:4]  # (3, P)
    errs = []
    for k, ts in enumerate(r.context_timestamp_s[:-1]):
        j = int(np.argmin(np.abs(gt_t - ts)))
        Tcw = np.linalg.inv(gt_poses[j])
        pc = (Tcw[:3, :3] @ world + Tcw[:3, 3:4]).T
        good = vis[k] & (dist > 0) & (pc[:, 2] > 0.5)
        errs.append(np.linalg.norm(cam.project(pc[good]) - xy[k][good], axis=1))
    assert vis[0].mean() > 0.3  # 2 s back, a good share of the grid is still tracked
    e = np.concatenate(errs)
    # LK over 5-20 frames of a compressed video: ~1 px (near ground points lag most)
    assert np.median(e) < 1.5 and np.percentile(e, 80) < 3.5, (np.median(e), np.percentile(e, 80))


def test_rerun_skips_and_a_forced_rerun_is_byte_identical(walk):
    mp4, ctx, df = walk
    out = ctx.workspace.root / "shards"
    digest = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(out.iterdir())}
    src = [Source("walk", str(mp4), license="CC-BY-4.0")]
    again = run_stage(shard.STAGE, src, ctx, progress=False)
    assert again.skipped == 1 and "up to date" in again.note
    forced = run_stage(shard.STAGE, src, StageContext(ctx.workspace, ctx.config, force=True), progress=False)
    assert forced.done == 1 and "packed 3 rows" in forced.note
    assert {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(out.iterdir())} == digest


def test_a_killed_packer_leaves_the_published_shards_alone(walk, monkeypatch, tmp_path):
    mp4, ctx, df = walk
    out = ctx.workspace.root / "shards"
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    real = pq.write_table

    def dies_halfway(table, where, **kw):
        real(table, where, **kw)
        data = open(where, "rb").read()
        open(where, "wb").write(data[: len(data) // 2])  # the process is killed mid-write
        raise KeyboardInterrupt

    monkeypatch.setattr(shardmod.pq, "write_table", dies_halfway)
    parts = [("walk-c000", "train", ctx.workspace.part_path("walk-c000"))]
    with pytest.raises(KeyboardInterrupt):
        shardmod.pack(parts, out, 256, 16, 3, {"sources": []})
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # nothing published changed
    assert len(pd.read_parquet(out)) == 3
    # and a torn Parquet file is one no reader accepts
    torn = tmp_path / "torn.parquet"
    real(pq.read_table(next(out.glob("*.parquet"))), torn)
    torn.write_bytes(torn.read_bytes()[:-100])
    with pytest.raises(Exception, match="(?i)parquet|magic|footer"):
        pq.read_table(torn)


def test_the_torch_dataset_reads_rows_at_random(walk):
    mp4, ctx, df = walk
    ds = ShardDataset(ctx.workspace.root / "shards", "train", reduce=4)
    assert len(ds) == 3 and ShardDataset(ctx.workspace.root / "shards", "test").__len__() == 0
    s = ds[2]
    assert s["images"].shape == (5, 3, 120, 160) and s["images"].dtype == torch.float32
    assert s["depth"].shape == (5, 1, 120, 160) and float(s["depth"].max()) > 1.0
    assert s["tracks"].shape == (5, 192, 2) and s["vis"].shape == (5, 192)
    assert float(s["tracks"][s["vis"]].min()) >= 0 and float(s["tracks"][s["vis"]].max()) <= 1
    assert torch.allclose(s["future"].flatten(), torch.tensor(df.future_xy.iloc[2], dtype=torch.float32))
    assert s["timestamp_s"] == pytest.approx(3.0)
    loader = torch.utils.data.DataLoader(ds, batch_size=2, sampler=GroupedSampler(ds, seed=1), num_workers=2,
                                         collate_fn=collate)
    # the workers are forked: garbage an earlier test left (a PyAV decoder with its threads, in a
    # kept traceback's cycle) is freed here, not in a worker, where its threads do not exist and
    # freeing it waited forever (seen once in a whole-suite run)
    gc.collect()
    seen = sorted(t for b in loader for t in b["timestamp_s"])
    assert seen == pytest.approx([2.0, 2.5, 3.0])


def test_inspect_shards_prints_the_mix_and_draws_a_contact_sheet(walk, tmp_path):
    mp4, ctx, df = walk
    png = tmp_path / "sheet.png"
    res = CliRunner().invoke(app, ["inspect", "--shards", str(ctx.workspace.root / "shards"), "--sheet", str(png)])
    assert res.exit_code == 0, res.output
    assert "train" in res.output and "turn" in res.output and str(png) in res.output
    import cv2

    img = cv2.imread(str(png))
    assert img.shape == (480, 3 * 640, 3)  # three samples in one row
    # the drawn waypoints are green: some pixels are pure-ish green now
    assert ((img[..., 1] > 180) & (img[..., 0] < 90) & (img[..., 2] < 90)).sum() > 50


def test_splits_are_by_video_and_stable():
    ids = [f"v{i:04d}" for i in range(2000)]
    s = [shardmod.split_of(v, (0.8, 0.1, 0.1), 0) for v in ids]
    assert s.count("test") / len(s) == pytest.approx(0.1, abs=0.02) and s.count("train") / len(s) == pytest.approx(0.8, abs=0.03)
    assert [shardmod.split_of(v, (0.8, 0.1, 0.1), 0) for v in ids[:50]] == s[:50]  # independent of the rest
    assert shardmod.split_of("v0001", (1, 0, 0), 0, test_videos=["v0001"]) == "test"


def test_depth_on_the_middlebury_pair():
    """scikit-image's Middlebury motorcycle pair with its ground-truth disparity."""
    import skimage.data

    left, right, gt = skimage.data.stereo_motorcycle()
    d = disparity(left, right)
    truth = np.isfinite(gt) & (gt > 0)
    ok = truth & (d > 0)
    bad = (np.abs(d - gt) > 2.0)[ok].mean()  # Middlebury's bad-2.0 rate on matched pixels
    assert ok.sum() / truth.sum() > 0.7 and bad < 0.1, (ok.sum() / truth.sum(), bad)


def test_hog_finds_the_rendered_pedestrians():
    from stereourban.synth.scene import Pedestrian, build_scene

    scene = build_scene(1, 40.0, 80.0, 40.0, 0, 1.5)
    scene.pedestrians = [Pedestrian(np.array([x, y, 0.0]), np.array([0.0, 1.0, 0]), 1.2, 1000.0, 1.75, shirt, "denim", 0.0)
                         for x, y, shirt in [(-1.2, 5.0, "cloth_a"), (1.2, 5.0, "cloth_b")]]
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([[1, 0, 0], [0, 0, -1], [0, 1, 0]])  # looking north, level
    pose[:3, 3] = [0, 0, 1.6]
    rgb, _ = Renderer(scene).render(Pinhole.from_hfov(640, 480, 90.0), pose, 0.0)
    boxes = HOGPeople(PeopleSettings())((np.clip(rgb, 0, 1) * 255).astype(np.uint8))
    assert len(boxes) == 2
    assert people_tags(boxes, 640, 480) == []  # 5 m away: not yet 'proximity' at 640x480


def test_kill_9_during_packing_publishes_nothing_and_the_rerun_packs(walk, tmp_path):
    """A real SIGKILL in the middle of writing a shard: the published folder is untouched, the
    leftovers are only a temporary folder beside it, and a re-run packs the same bytes."""
    import os
    import signal
    import subprocess
    import sys

    mp4, ctx, df = walk
    out = ctx.workspace.root / "shards"
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    part = ctx.workspace.part_path("walk-c000")
    code = f"""
import time, pyarrow.parquet as pq
from pathlib import Path
from stereourban.dataset import shards
real = pq.write_table
def slow(table, where, **kw):
    real(table, where, **kw)
    data = Path(where).read_bytes()
    Path(where).write_bytes(data[: len(data) // 2])
    print("WRITING", flush=True)
    time.sleep(60)
shards.pq.write_table = slow
shards.pack([("walk-c000", "train", Path({str(part)!r}))], Path({str(out)!r}), 256, 16, 3, {{"sources": []}})
"""
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "WRITING"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    leftovers = list(ctx.workspace.root.glob(".tmp-shards-*"))
    assert leftovers and list(leftovers[0].glob("*.parquet"))  # the torn shard lies outside W/shards
    assert len(pd.read_parquet(out)) == 3
    assert ctx.workspace.clean_temporaries() >= 1 and not list(ctx.workspace.root.glob(".tmp-shards-*"))
    forced = run_stage(shard.STAGE, [Source("walk", str(mp4), license="CC-BY-4.0")],
                       StageContext(ctx.workspace, ctx.config, force=True), progress=False)
    assert forced.failed == 0
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
