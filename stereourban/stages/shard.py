"""Stage 6, shard: training rows from the rectified pairs and trajectories, as Parquet.

Per clip (a task): every trajectory segment gets a gravity 'up' (dataset/labels.py); label
frames are chosen at ``shard.stride_s`` where the whole context (N frames, 1 / rate_hz
apart) and enough future for the sub-goal draw lie inside the segment. The clip is decoded
once, in order; for each label frame the row gets the JPEG pair, the N-1 earlier left views,
N stereo depth maps, point tracks over the context, people detections, the positions,
waypoints, sub-goal and arrival, and its scenario tags. The rows go to
``W/samples/<clip_id>.parquet``.

After the clips (``finalize``): every part is assigned its video's split and the parts are
packed into ``W/shards/`` (dataset/shards.py) with ``_dataset.json``: schema version,
config, sources with licences and URLs, counts per split and scenario, label statistics.
Packing is skipped when neither the parts nor the settings changed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from collections import deque
from pathlib import Path

import cv2
import numpy as np

from ..clips import RectifiedClip
from ..config import ConfigError, PipelineConfig, ShardConfig
from ..dataset import depth as depthmod
from ..dataset.labels import ArrivalRule, Trajectory, choose_label_frames, estimate_up, make_label, row_seed
from ..dataset.people import DetectorUnavailable, PeopleSettings, make_detector, people_tags
from ..dataset.shards import (SCENARIOS, SCHEMA_VERSION, label_stats, pack, read_dataset, scenario_counts, split_of,
                              write_part)
from ..dataset.tracks import grid, track_back
from ..executor import Filtered, ItemFailed, Outcome, Stage, StageContext, Task
from ..geometry.poses import read_tum
from ..ledger import DONE, Entry, Ledger
from ..manifest import Source
from ..workspace import Workspace, read_json
from .odometry import tum_paths

SAMPLES = "samples"


def part_path(ws: Workspace, clip_id: str) -> Path:
    return ws.root / SAMPLES / f"{clip_id}.parquet"


def arrival_rule(cfg: ShardConfig) -> ArrivalRule:
    return ArrivalRule(cfg.arrival, cfg.arrived_prob, tuple(cfg.arrived_steps), tuple(cfg.far_steps),
                       cfg.arrive_radius_m, cfg.arrive_within, tuple(cfg.target_steps))


def future_steps_needed(cfg: ShardConfig) -> int:
    """Label steps of future a row needs: its waypoints, and every outcome of the sub-goal draw."""
    return max(cfg.horizon, arrival_rule(cfg).min_future_steps())


def people_settings(cfg: ShardConfig) -> PeopleSettings:
    p = cfg.people
    return PeopleSettings(p.detector, p.weights, p.hit_threshold, p.win_stride, p.scale, p.min_score)


def _tasks(sources: list[Source], ws: Workspace, ledger: Ledger) -> list[Task]:
    wanted = {s.video_id for s in sources}
    return [Task(e.item, e.video_id, "clip") for e in ledger.entries("odometry")
            if e.kind == "clip" and e.status == DONE and e.video_id in wanted]


def _complete(task: Task, ws: Workspace, entry: Entry) -> bool:
    return entry.status != DONE or part_path(ws, task.item).is_file()


def _check(cfg: PipelineConfig) -> None:
    s = cfg.shard
    if s.arrival not in ("time", "distance"):
        raise ConfigError(f"shard.arrival must be 'time' or 'distance', got {s.arrival!r}")
    if s.up not in ("auto", "camera"):
        raise ConfigError(f"shard.up must be 'auto' or 'camera', got {s.up!r}")
    for key in ("arrived_steps", "far_steps", "target_steps", "track_grid"):
        v = getattr(s, key)
        if len(v) != 2 or min(v) < 1 or (key != "track_grid" and v[0] > v[1]):
            raise ConfigError(f"shard.{key} must be two positive integers (low <= high), got {v}")
    if s.context < 2 or s.horizon < 1 or s.rate_hz <= 0:
        raise ConfigError("shard.context must be >= 2, shard.horizon >= 1, shard.rate_hz > 0")
    if len(s.splits) != 3 or min(s.splits) < 0 or sum(s.splits) <= 0:
        raise ConfigError(f"shard.splits must be three non-negative fractions (train, val, test), got {s.splits}")
    if s.depth_disparities % 16 or s.depth_disparities <= 0:
        raise ConfigError(f"shard.depth_disparities must be a positive multiple of 16, got {s.depth_disparities}")
    try:
        make_detector(people_settings(s))
    except DetectorUnavailable as e:
        raise ConfigError(f"shard.people: {e}") from None


def _jpeg(rgb: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def _crossing(filter_json: dict, t: float) -> float:
    """The scorer's P(crossing) of the filter window holding ``t``; NaN when none was asked."""
    for w in filter_json.get("windows", []):
        if w["start_s"] - 1e-6 <= t < w["end_s"]:
            p = w.get("scores", {}).get("qwen2vl", {}).get("crossing")
            return float(p) if p is not None else float("nan")
    return float("nan")


class Timer:
    """Seconds spent per part of the work (reported by the stage and the benchmark)."""

    def __init__(self):
        self.s: dict[str, float] = {}

    def add(self, key: str, t0: float) -> None:
        self.s[key] = self.s.get(key, 0.0) + time.perf_counter() - t0


def build_rows(clip: RectifiedClip, clip_id: str, video_id: str, segments: list[tuple[np.ndarray, np.ndarray]],
               cfg: ShardConfig, filter_json: dict | None = None, timer: Timer | None = None) -> list[dict]:
    """The rows of one clip from its trajectory ``segments`` [(timestamps, poses)], in time order."""
    timer = timer or Timer()
    step = 1.0 / cfg.rate_hz
    stride = cfg.stride_s or step
    rule = arrival_rule(cfg)
    need = future_steps_needed(cfg)
    cal, fr = clip.calib, clip.frames
    fx, fy, cx, cy = cal["K"]
    W, H = cal["width"], cal["height"]
    ftimes = np.asarray(fr["timestamp_s"], float)
    findex = fr["frame_index"]

    def clip_pos(t: float) -> int:
        i = int(np.argmin(np.abs(ftimes - t)))
        if abs(ftimes[i] - t) > 1e-4:
            raise ItemFailed(f"trajectory time {t:.6f} s is no frame of {clip.root / 'frames.json'}")
        return i

    # plan: label frames and their context, as positions in the clip's frame list
    plans = []  # (segment number, Trajectory, up, clip pos of current, clip pos of context frames)
    for si, (t, poses) in enumerate(segments, start=1):
        if len(t) < 2:
            continue
        traj = Trajectory(t, poses)
        up = estimate_up(traj, cfg.up, step)
        for cur, ctx in choose_label_frames(t, traj.start, traj.end, cfg.context, step, stride, need):
            plans.append((si, traj, up, clip_pos(t[cur]), [clip_pos(t[j]) for j in ctx]))
    if not plans:
        return []
    plans.sort(key=lambda p: p[3])
    context_at = {c for p in plans for c in p[4]}
    first_needed = min(min(p[4]) for p in plans)
    last_needed = max(p[3] for p in plans)
    detector = make_detector(people_settings(cfg))
    dset = depthmod.DepthSettings(cfg.depth_disparities, 5, 10, cfg.depth_max_m, cfg.depth_min_disparity_px,
                                  cfg.depth_width)
    query = grid(W, H, *cfg.track_grid)
    # a window of gray frames for the tracks, and per context frame its JPEG and depth PNG
    window: deque = deque()
    window_len = max(p[3] - min(p[4]) for p in plans) + 1
    jpeg_at: dict[int, bytes] = {}
    depth_at: dict[int, bytes] = {}
    dw, dh = cfg.depth_width, max(1, round(H * cfg.depth_width / W))
    rows: list[dict] = []
    todo = deque(plans)
    t0 = time.perf_counter()
    for pos, (_, _, left, right) in enumerate(clip.pairs()):
        timer.add("decode", t0)
        if pos > last_needed:
            break
        if pos < first_needed:
            t0 = time.perf_counter()
            continue
        gray = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)
        window.append((pos, gray))
        while len(window) > window_len:
            window.popleft()
        if pos in context_at:
            t1 = time.perf_counter()
            jpeg_at[pos] = _jpeg(left, cfg.jpeg_quality)
            timer.add("jpeg", t1)
            if cfg.depth:
                t1 = time.perf_counter()
                d = depthmod.stereo_depth(gray, cv2.cvtColor(right, cv2.COLOR_RGB2GRAY), fx, cal["baseline_m"], dset)
                depth_at[pos] = depthmod.encode_png_mm(depthmod.reduce(d, dw))
                timer.add("depth", t1)
        while todo and todo[0][3] == pos:
            si, traj, up, cur, ctx = todo.popleft()
            t1 = time.perf_counter()
            right_jpeg = _jpeg(right, cfg.jpeg_quality)
            timer.add("jpeg", t1)
            t1 = time.perf_counter()
            boxes = detector(left)
            timer.add("people", t1)
            t1 = time.perf_counter()
            if cfg.tracks:
                frames = [g for p, g in window if p >= ctx[0]]
                first = pos - len(frames) + 1
                txy, tvis = track_back(frames, query, [c - first for c in ctx])
            else:
                txy, tvis = np.zeros((0, 2), np.float32), np.zeros(0, bool)
            timer.add("tracks", t1)
            t = float(ftimes[cur])
            lab = make_label(traj, up, t, ftimes[ctx], step, cfg.horizon, rule, row_seed(cfg.seed, clip_id, findex[cur]),
                             cfg.turn_deg, cfg.detour_deg)
            crossing = _crossing(filter_json or {}, t)
            tags = lab.tags + people_tags(boxes, W, H, cfg.people.crowd_min, cfg.people.proximity_area_px)
            if not math.isnan(crossing) and crossing >= 0.5:
                tags.append("crossing")
            tags = [s for s in SCENARIOS if s in tags] or ["other"]
            areas = boxes[:, 2] * boxes[:, 3] if len(boxes) else np.zeros(1)
            rows.append({
                "clip_id": clip_id, "video_id": video_id, "frame_index": int(findex[cur]), "timestamp_s": t,
                "left_jpeg": jpeg_at[cur], "right_jpeg": right_jpeg,
                "intrinsics": [float(fx), float(fy), float(cx), float(cy)], "baseline_m": float(cal["baseline_m"]),
                "pose": lab.pose.ravel().tolist(),
                "past_xy": lab.past_xy.ravel().tolist(), "future_xy": lab.future_xy.ravel().tolist(),
                "target_xy": lab.target_xy.tolist(), "arrived": lab.arrived, "scenarios": tags,
                "segment": si, "context_frame_index": [int(findex[c]) for c in ctx],
                "context_timestamp_s": [float(ftimes[c]) for c in ctx],
                "context_jpeg": [jpeg_at[c] for c in ctx[:-1]],
                "depth_png": [depth_at[c] for c in ctx] if cfg.depth else [],
                "depth_size": [dw, dh] if cfg.depth else [],
                "tracks_xy": txy.ravel().tolist(), "tracks_vis": tvis.ravel().tolist(),
                "target_step": lab.target_step, "people": int(len(boxes)),
                "people_max_area_px": float(areas.max()), "crossing_prob": crossing, "up": up.tolist()})
        for k in [k for k in jpeg_at if todo and k < todo[0][4][0]]:  # older than the next row's context
            jpeg_at.pop(k)
            depth_at.pop(k, None)
        t0 = time.perf_counter()
    if todo:
        raise ItemFailed(f"{clip.video}: the video ended before frame {todo[0][3]} (of {len(ftimes)} in frames.json)")
    return rows


def run(task: Task, ctx: StageContext) -> Outcome:
    ws, cfg = ctx.workspace, ctx.config.shard
    clip = RectifiedClip(ws.clip_dir(task.item))
    segments = [read_tum(p) for p in tum_paths(ws, task.item)]
    if not segments:
        raise ItemFailed(f"no trajectory for {task.item} in {ws.odometry_dir()}")
    fj = clip.root / "filter.json"
    timer = Timer()
    t0 = time.perf_counter()
    rows = build_rows(clip, task.item, task.video_id, segments, cfg, read_json(fj) if fj.is_file() else None, timer)
    seconds = time.perf_counter() - t0
    out = part_path(ws, task.item)
    if not rows:
        out.unlink(missing_ok=True)
        span = f"{cfg.context - 1} steps of context and {future_steps_needed(cfg)} of future"
        raise Filtered(f"no segment is long enough for a label ({span} at {cfg.rate_hz:g} Hz)")
    sha = write_part(out, rows, cfg.compression_level)
    tags = scenario_counts([r["scenarios"] for r in rows])
    figures = {"rows": len(rows), "bytes": out.stat().st_size, "sha256": sha,
               "scenarios": {k: v for k, v in tags.items() if v}, "arrived": sum(r["arrived"] for r in rows),
               "seconds": {k: round(v, 3) for k, v in timer.s.items()}, "rows_per_s": round(len(rows) / seconds, 2)}
    return Outcome(figures=figures)


def _pack_key(cfg: ShardConfig, parts: list[tuple[str, str, str]], record: dict) -> str:
    """What the packed folder depends on: the parts, the packing settings, and the record's
    own inputs (a corrected licence in the manifest must reach _dataset.json)."""
    settings = {k: getattr(cfg, k) for k in ("splits", "val_videos", "test_videos", "target_mb", "row_group_rows",
                                              "compression_level", "seed")}
    blob = json.dumps({"settings": settings, "parts": parts, "record": record, "schema": SCHEMA_VERSION},
                      sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def finalize(sources: list[Source], ctx: StageContext) -> str:
    """Pack every finished part into ``W/shards`` (skipped when nothing changed)."""
    import pyarrow.parquet as pq

    ws, cfg = ctx.workspace, ctx.config.shard
    by_video = {s.video_id: s for s in sources}
    with Ledger(ws.ledger_path) as led:
        entries = [e for e in led.entries("shard") if e.status == DONE and e.video_id in by_video
                   and part_path(ws, e.item).is_file()]
    splits = {v: split_of(v, tuple(cfg.splits), cfg.seed, cfg.val_videos, cfg.test_videos) for v in by_video}
    parts = sorted((e.item, splits[e.video_id], e.figures.get("sha256", "")) for e in entries)
    used = sorted({e.video_id for e in entries})
    inputs = {"name": ctx.config.name,
              "sources": [{"video_id": v, "url": by_video[v].url, "title": by_video[v].title,
                           "license": by_video[v].license, "city": by_video[v].city, "split": splits[v]} for v in used],
              "crossing_source": "qwen2vl" if "qwen2vl" in ctx.config.filter.scorers else "none (no scorer answers)"}
    key = _pack_key(cfg, parts, inputs)
    out = ws.root / "shards"
    try:
        old = read_dataset(out)
        if not ctx.force and old.get("pack_key") == key and all((out / s["file"]).is_file() for s in old["shards"]):
            return f"shards up to date ({sum(s['rows'] for s in old['shards'])} rows)"
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        pass
    tables = {s: [pq.read_table(part_path(ws, c), columns=["future_xy", "target_xy", "arrived", "people", "scenarios"])
                  for c, sp, _ in parts if sp == s] for s in ("train", "val", "test")}
    meta = {
        "name": inputs["name"], "created_by": "stereourban shard", "pack_key": key,
        "config": dataclasses.asdict(cfg), "image_size": None, "sources": inputs["sources"],
        "counts": {s: sum(t.num_rows for t in tables[s]) for s in tables},
        "clips": {s: sum(1 for _, sp, _ in parts if sp == s) for s in tables},
        "scenarios": {s: scenario_counts([tags for t in tables[s] for tags in t["scenarios"].to_pylist()])
                      for s in tables},
        "label_stats": {s: label_stats(tables[s], cfg.horizon) for s in tables},
        "crossing_source": inputs["crossing_source"],
    }
    if entries:
        cal = RectifiedClip(ws.clip_dir(entries[0].item)).calib
        meta["image_size"] = [cal["width"], cal["height"]]
    rec = pack([(c, sp, part_path(ws, c)) for c, sp, _ in parts], out, cfg.target_mb, cfg.row_group_rows,
               cfg.compression_level, meta)
    rows = sum(s["rows"] for s in rec["shards"])
    return f"packed {rows} rows into {len(rec['shards'])} shard(s) in {out}"


STAGE = Stage("shard", "clip", _tasks, run, _complete,
              help="Waypoint labels, sub-goals, scenarios, depth and tracks as Parquet shards.", check=_check,
              finalize=finalize)
