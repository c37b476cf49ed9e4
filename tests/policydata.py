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
