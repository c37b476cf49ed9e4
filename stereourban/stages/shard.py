"""Stage 6, shard: training rows from the rectified pairs and trajectories, as Parquet.

Per clip (a task): every trajectory segment gets a gravity 'up' and its label rows
(``dataset/rows.py``: context images, depth, tracks, people, waypoints, sub-goal, arrival,
scenario tags; the columns of ``dataset/schema.py``). The rows go to ``W/samples/<clip_id>.parquet``. In a rehydrated workspace
the label columns are then taken from the release (``release.apply_labels``; the figures count
the rows whose rebuilt labels differed).

After the clips (``finalize``): every part is assigned its video's split and the parts are
packed into ``W/shards/`` (dataset/shards.py) with ``_dataset.json``: schema (version, dims,
columns), config, sources with licences and URLs, counts per split and scenario, label
statistics. Packing is skipped when neither the parts nor the settings changed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from dataclasses import dataclass, field

import pyarrow.parquet as pq

from ..clips import RectifiedClip
from ..config import ConfigError, setting
from ..dataset.depth import DepthSettings
from ..dataset.labels import ArrivalRule
from ..dataset.people import DetectorUnavailable, PeopleSettings, make_detector
from ..dataset.rows import RowsError, Timer, build_rows, future_steps_needed
from ..dataset.schema import SCHEMA_VERSION
from ..dataset.shards import label_stats, pack, read_dataset, scenario_counts, split_of, write_part
from ..filters.decision import FilterDecision
from ..geometry.poses import read_tum
from ..ledger import DONE, Ledger
from ..manifest import Source
from ..export.release import ReleaseError, apply_labels
from .base import Filtered, ItemFailed, Outcome, Stage, StageContext, Task


def _some_share(fractions: list[float]) -> str:
    return "" if sum(fractions) > 0 else "must give some split a share (train, val, test fractions)"


@dataclass
class ShardConfig(ArrivalRule, DepthSettings):
    """Labels and Parquet shards. The arrival rule's keys (``arrival``, ``arrived_steps``, ...) and the
    depth maps' (``depth_disparities``, ...) are inherited: one ``[shard]`` table holds them all."""

    rate_hz: float = setting(1.0, above=0)  # label rate: context frames and waypoints are 1 / rate_hz apart (the paper: 1 Hz)
    stride_s: float = setting(0.0, at_least=0)  # time between rows; 0 = one label step
    context: int = setting(5, at_least=2)  # N: context frames and positions (the current one last)
    horizon: int = setting(5, at_least=1)  # H: future waypoints
    seed: int = 0  # targets and hash splits depend only on (seed, clip, frame) / (seed, video)
    # gravity estimate: auto (camera down axis, walking direction removed), camera
    up: str = setting("auto", choices=("auto", "camera"), what="up estimate")
    turn_deg: float = 20.0  # 'turn': the H-th waypoint this far off the heading
    detour_deg: float = 45.0  # 'detour': this much between the H-th waypoint and the target
    jpeg_quality: int = setting(90, at_least=1, at_most=100)  # of the stored images
    depth: bool = True  # stereo depth maps (SGBM) of the N context frames
    tracks: bool = True  # point tracks over the context window
    track_grid: list[int] = setting(factory=lambda: [16, 12], at_least=1, size=2)  # columns, rows of the query grid
    # train, val, test by video (hashed)
    splits: list[float] = setting(factory=lambda: [0.8, 0.1, 0.1], at_least=0, size=3, rule=_some_share)
    val_videos: list[str] = field(default_factory=list)  # named videos go to val / test whatever the hash says
    test_videos: list[str] = field(default_factory=list)  # (see val_videos)
    target_mb: float = setting(256.0, above=0)  # shard size
    row_group_rows: int = setting(16, at_least=1)  # rows per Parquet row group: a random read decodes one group
    compression_level: int = setting(3, at_least=1, at_most=22)  # zstd level
    people: PeopleSettings = field(default_factory=PeopleSettings)


def _environment(cfg) -> None:
    try:
        make_detector(cfg.shard.people)
    except DetectorUnavailable as e:
        raise ConfigError(f"shard.people: {e}") from None


def run(task: Task, ctx: StageContext) -> Outcome:
    ws, cfg = ctx.workspace, ctx.config.shard
    clip = RectifiedClip(ws.clip_dir(task.item))
    segments = [read_tum(p) for p in ws.trajectories(task.item)]
    if not segments:
        raise ItemFailed(f"no trajectory for {task.item} in {ws.odometry_dir()}")
    fj = ws.filter_result(task.item)
    timer = Timer()
    t0 = time.perf_counter()
    try:
        rp = ws.rig_path(task.item)
        rows = build_rows(clip, task.item, task.video_id, segments, cfg,
                          FilterDecision.load(fj) if fj.is_file() else None, timer,
                          rig=json.loads(rp.read_text()) if rp.is_file() else None)
    except RowsError as e:
        raise ItemFailed(str(e)) from None
    relabelled = None
    released = task.args.get("released_rows")
    if released:  # rehydrate: the labels are the release's, byte for byte
        try:
            relabelled = apply_labels(rows, pq.read_table(released).to_pylist(), released)
        except ReleaseError as e:
            raise ItemFailed(str(e)) from None
    seconds = time.perf_counter() - t0
    out = ws.part_path(task.item)
    if not rows:
        out.unlink(missing_ok=True)
        span = f"{cfg.context - 1} steps of context and {future_steps_needed(cfg)} of future"
        raise Filtered(f"no segment is long enough for a label ({span} at {cfg.rate_hz:g} Hz)")
    write_part(out, rows, cfg.compression_level)
    tags = scenario_counts([r["scenarios"] for r in rows])
    figures = {"rows": len(rows), "bytes": out.stat().st_size,
               "scenarios": {k: v for k, v in tags.items() if v}, "arrived": sum(r["arrived"] for r in rows),
               "seconds": {k: round(v, 3) for k, v in timer.s.items()}, "rows_per_s": round(len(rows) / seconds, 2)}
    if relabelled is not None:
        figures["release_rows_recomputed_differently"] = relabelled
    return Outcome(figures=figures, outputs=[out])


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
    ws, cfg = ctx.workspace, ctx.config.shard
    by_video = {s.video_id: s for s in sources}
    with Ledger(ws.ledger_path) as led:
        entries = [e for e in led.entries("shard") if e.status == DONE and e.video_id in by_video
                   and ws.outputs_intact("shard", e.item)]
    splits = {v: split_of(v, tuple(cfg.splits), cfg.seed, cfg.val_videos, cfg.test_videos) for v in by_video}
    # a part's identity is its sha256 from the outputs record (written when the part was)
    parts = sorted((e.item, splits[e.video_id], ws.outputs("shard", e.item)[ws.relative(ws.part_path(e.item))]["sha256"])
                   for e in entries)
    used = sorted({e.video_id for e in entries})
    inputs = {"name": ctx.config.name,
              "sources": [{"video_id": v, "url": by_video[v].url, "title": by_video[v].title,
                           "license": by_video[v].license, "city": by_video[v].city, "split": splits[v]} for v in used],
              "crossing_source": "qwen2vl" if "qwen2vl" in ctx.config.filter.scorers else "none (no scorer answers)"}
    key = _pack_key(cfg, parts, inputs)
    out = ws.shards_dir()
    try:
        old = read_dataset(out)
        if not ctx.force and old.get("pack_key") == key and all((out / s["file"]).is_file() for s in old["shards"]):
            return f"shards up to date ({sum(s['rows'] for s in old['shards'])} rows)"
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        pass
    tables = {s: [pq.read_table(ws.part_path(c), columns=["future_xy", "target_xy", "arrived", "people", "scenarios"])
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
    rec = pack([(c, sp, ws.part_path(c)) for c, sp, _ in parts], out, cfg.target_mb, cfg.row_group_rows,
               cfg.compression_level, meta)
    rows = sum(s["rows"] for s in rec["shards"])
    return f"packed {rows} rows into {len(rec['shards'])} shard(s) in {out}"


def summary(f: dict) -> list[str]:
    return [f"rows={f['rows']}"] if "rows" in f else []


STAGE = Stage("shard", "clip", run, upstream="odometry", settings=ShardConfig, summary=summary, digest=True,
              outputs="samples/<clip_id>.parquet; packed: shards/<split>-NNNNN.parquet, _dataset.json",
              help="Waypoint labels, sub-goals, scenarios, depth and tracks as Parquet shards.",
              environment=_environment, finalize=finalize)
