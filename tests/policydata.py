"""Tiny synthetic shards for policy tests: hand-made walks (straight, or turning towards the
sub-goal) with textured images that show the turn (a bright band on the side the walk bends
to), written through the project's own shard packer."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from stereourban.dataset.depth import encode_png_mm
from stereourban.dataset.labels import trajectory_tags
from stereourban.dataset.shards import pack, write_part

N, H, W_IMG, H_IMG = 5, 5, 160, 120


def _jpeg(img: np.ndarray) -> bytes:
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()


def walk_rows(clip_id: str, video_id: str, rng: np.random.Generator, n_rows: int) -> list[dict]:
    rows = []
    for k in range(n_rows):
        speed = rng.uniform(0.9, 1.5)
        turn = rng.choice([-1.0, 0.0, 1.0]) * rng.uniform(0.15, 0.35)  # rad per step, towards the target
        past = np.stack([np.zeros(N), speed * (np.arange(N) - (N - 1))], 1)
        heading, pos, fut = 0.0, np.zeros(2), []
        for _ in range(12):
            heading += turn
            pos = pos + speed * np.array([math.sin(heading), math.cos(heading)])
            fut.append(pos.copy())
        fut = np.array(fut)
        step = int(rng.integers(6, 12))
        target = fut[step - 1]
        tags = trajectory_tags(fut, target, H) or ["other"]
        img = np.full((H_IMG, W_IMG, 3), 90, np.uint8)
        img += rng.integers(0, 30, img.shape, dtype=np.uint8)
        if turn:
            x0 = W_IMG - 40 if turn > 0 else 0
            img[:, x0:x0 + 40] = 220
        rows.append({
            "clip_id": clip_id, "video_id": video_id, "frame_index": 30 * k, "timestamp_s": float(k),
            "left_jpeg": _jpeg(img), "right_jpeg": _jpeg(img), "intrinsics": [80.0, 80.0, 79.5, 59.5],
            "baseline_m": 0.063, "pose": np.eye(4).ravel().tolist(), "past_xy": past.ravel().tolist(),
            "future_xy": fut[:H].ravel().tolist(), "target_xy": target.tolist(), "arrived": step <= 8,
            "scenarios": tags, "segment": 1, "context_frame_index": [30 * k] * N,
            "context_timestamp_s": [float(k)] * N, "context_jpeg": [_jpeg(img)] * (N - 1),
            "depth_png": [encode_png_mm(np.full((30, 40), 5.0, np.float32))] * N, "depth_size": [40, 30],
            "tracks_xy": rng.uniform(0, 1, N * 16 * 2).tolist(), "tracks_vis": [True] * (N * 16),
            "target_step": step, "people": 0, "people_max_area_px": 0.0, "crossing_prob": float("nan"),
            "up": [0.0, -1.0, 0.0]})
    return rows


def make_shards(root: Path, train_videos: int = 6, test_videos: int = 3, rows: int = 40, seed: int = 0,
                rate_hz: float = 1.0) -> Path:
    rng = np.random.default_rng(seed)
    parts = []
    for i in range(train_videos + test_videos):
        vid = f"syn-{i:02d}"
        split = "train" if i < train_videos - 1 else "val" if i < train_videos else "test"
        p = root / "samples" / f"{vid}-c000.parquet"
        write_part(p, walk_rows(f"{vid}-c000", vid, rng, rows))
        parts.append((f"{vid}-c000", split, p))
    cfg = {"context": N, "horizon": H, "depth": True, "tracks": True, "track_grid": [4, 4], "rate_hz": rate_hz,
           "stride_s": 0.0, "arrival": "time", "arrived_prob": 0.3, "arrived_steps": [6, 11], "far_steps": [11, 50]}
    pack(parts, root / "shards", 256, 16, 3, {"config": cfg, "image_size": [W_IMG, H_IMG],
                                               "sources": [{"video_id": c[:-5], "split": s} for c, s, _ in parts]})
    return root / "shards"


def corpus_shards(root: Path, videos: int = 8, seconds: float = 30.0, val: int = 1, test: int = 2,
                  stride_s: float = 0.5, seed: int = 4) -> Path:
    """A tiny corpus: the training corpus's own walks (``stereourban.synth.corpus``: turns either
    way, crossings, detours, pauses, crowds), labelled by the project's label code from their
    ground-truth poses at 1 Hz, each label frame rendered directly as a 160x120 pinhole view
    (with its range map for depth, and tracks of scene points projected over the context).
    The last ``test`` walks are held out, the ``val`` before them validate."""
    from stereourban.dataset.labels import (ArrivalRule, Trajectory, choose_label_frames, estimate_up, make_label,
                                            row_seed)
    from stereourban.geometry.camera import Pinhole
    from stereourban.synth.corpus import CorpusConfig, corpus_configs
    from stereourban.synth.render import Renderer
    from stereourban.synth.video import make_scene, render_poses, trajectory

    names = CorpusConfig(videos=videos).names()
    cc = CorpusConfig(videos=videos, seconds=seconds, fps=2.0, seed=seed).with_split(
        names[videos - test - val:videos - test], names[videos - test:])
    cam = Pinhole.from_hfov(W_IMG, H_IMG, 90.0)
    ray_z = cam.rays()[..., 2]  # range along a ray -> depth along the optical axis
    rule, parts = ArrivalRule(), []
    for vid, (cfg, _) in corpus_configs(cc).items():
        times, left, _right = trajectory(cfg)
        scene_left, _ = render_poses(cfg, left, _right)
        renderer = Renderer(make_scene(cfg)[0])
        traj = Trajectory(times, left)
        up = estimate_up(traj)
        frames: dict[int, tuple[bytes, bytes, np.ndarray]] = {}

        def frame(i: int) -> tuple[bytes, bytes, np.ndarray]:
            """(JPEG, depth PNG) of the image as the walk sees it, and the depth of the view as rendered."""
            if i not in frames:
                rgb, rng_m = renderer.render(cam, scene_left[i], float(times[i]))
                z = rng_m * ray_z
                shown, zs = (rgb[:, ::-1], z[:, ::-1]) if cfg.mirror else (rgb, z)
                img = cv2.cvtColor(np.clip(shown * 255, 0, 255).astype(np.uint8), cv2.COLOR_RGB2BGR)
                small = cv2.resize(np.where(np.isfinite(zs), zs, 0).astype(np.float32), (40, 30),
                                   interpolation=cv2.INTER_NEAREST)
                frames[i] = (_jpeg(img), encode_png_mm(small), z)
            return frames[i]

        grid = np.stack(np.meshgrid(np.linspace(10, W_IMG - 10, 4), np.linspace(10, H_IMG - 10, 4)), -1).reshape(-1, 2)
        rows = []
        clip = f"{vid}-c000"
        for cur, ctx in choose_label_frames(times, times[0], times[-1], N, 1.0, stride_s, rule.min_future_steps()):
            lab = make_label(traj, up, float(times[cur]), times[ctx], 1.0, H, rule, row_seed(0, clip, cur))
            imgs = [frame(j) for j in ctx]
            # tracks: the current view's grid points lifted with their depth and seen from each context camera
            # (in the scene as rendered; a mirrored walk's image positions are flipped after)
            z0 = imgs[-1][2][grid[:, 1].astype(int), grid[:, 0].astype(int)]
            solid = np.isfinite(z0)  # sky has no point to track
            z0 = np.where(solid, z0, 1.0)
            pts = np.stack([(grid[:, 0] - cam.cx) / cam.fx * z0, (grid[:, 1] - cam.cy) / cam.fy * z0, z0], 1)
            world = pts @ scene_left[cur][:3, :3].T + scene_left[cur][:3, 3]
            xy, vis = [], []
            for j in ctx:
                pc = (world - scene_left[j][:3, 3]) @ scene_left[j][:3, :3]
                with np.errstate(invalid="ignore", divide="ignore"):
                    uv = cam.project(pc) / [W_IMG, H_IMG]
                ok = solid & np.isfinite(uv).all(1) & (pc[:, 2] > 0.2) & (uv >= 0).all(1) & (uv <= 1).all(1)
                uv = np.where(ok[:, None], uv, 0.5)
                if cfg.mirror:
                    uv[:, 0] = 1 - uv[:, 0]
                xy.append(uv), vis.append(ok)
            tags = lab.tags or ["other"]
            rows.append({
                "clip_id": clip, "video_id": vid, "frame_index": int(cur), "timestamp_s": float(times[cur]),
                "left_jpeg": imgs[-1][0], "right_jpeg": imgs[-1][0], "intrinsics": [cam.fx, cam.fy, cam.cx, cam.cy],
                "baseline_m": cfg.baseline_m, "pose": lab.pose.ravel().tolist(), "past_xy": lab.past_xy.ravel().tolist(),
                "future_xy": lab.future_xy.ravel().tolist(), "target_xy": lab.target_xy.tolist(), "arrived": bool(lab.arrived),
                "scenarios": tags, "segment": 1, "context_frame_index": [int(j) for j in ctx],
                "context_timestamp_s": [float(times[j]) for j in ctx], "context_jpeg": [f[0] for f in imgs[:-1]],
                "depth_png": [f[1] for f in imgs], "depth_size": [40, 30],
                "tracks_xy": np.asarray(xy, np.float32).ravel().tolist(), "tracks_vis": np.asarray(vis).ravel().tolist(),
                "target_step": int(lab.target_step), "people": 0, "people_max_area_px": 0.0, "crossing_prob": float("nan"),
                "up": up.tolist()})
        p = root / "samples" / f"{clip}.parquet"
        write_part(p, rows)
        parts.append((clip, cc.split_of(vid), p))
    cfg = {"context": N, "horizon": H, "depth": True, "tracks": True, "track_grid": [4, 4], "rate_hz": 1.0,
           "stride_s": stride_s, "arrival": "time", "arrived_prob": 0.3, "arrived_steps": [6, 11], "far_steps": [11, 50]}
    pack(parts, root / "shards", 256, 16, 3, {"config": cfg, "image_size": [W_IMG, H_IMG],
                                               "sources": [{"video_id": c[:-5], "split": s} for c, s, _ in parts]})
    return root / "shards"
