"""The Parquet shards: schema, per-clip parts, packing into sized shards, and reading.

The shard stage builds each clip's rows into ``W/samples/<clip_id>.parquet`` (a *part*,
one per clip, so that a re-run only rebuilds what changed), then *packs* all parts into
``W/shards/<split>-NNNNN.parquet`` of about ``target_mb`` each, with ``_dataset.json``
(the dataset record) and ``_metadata`` (Parquet's summary file: every shard's footer)
beside them; the leading underscore makes pyarrow, pandas and Dask skip both when they read
the folder as one dataset. Packing writes a whole new folder and swaps it in, so a reader never sees a
half-written dataset: every ``*.parquet`` under ``W/shards`` is complete. Rows are ordered
by split, clip and time; the same parts and config give byte-identical shards.

Columns: ``SCHEMA`` (CONTRACT.md's columns first, then the documented extras).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..workspace import atomic_dir, atomic_path

SCHEMA_VERSION = 1
RECORD = "_dataset.json"
SCENARIOS = ("turn", "crossing", "detour", "proximity", "crowd", "other")
SPLITS = ("train", "val", "test")

f32, f64 = pa.float32(), pa.float64()
CONTRACT_FIELDS = [
    pa.field("clip_id", pa.string()), pa.field("video_id", pa.string()),
    pa.field("frame_index", pa.int64()), pa.field("timestamp_s", f64),
    pa.field("left_jpeg", pa.binary()), pa.field("right_jpeg", pa.binary()),
    pa.field("intrinsics", pa.list_(f32)), pa.field("baseline_m", f32),
    pa.field("pose", pa.list_(f64)),
    pa.field("past_xy", pa.list_(f32)), pa.field("future_xy", pa.list_(f32)), pa.field("target_xy", pa.list_(f32)),
    pa.field("arrived", pa.bool_()), pa.field("scenarios", pa.list_(pa.string())),
]
# extras, documented in the README ("Shard columns")
EXTRA_FIELDS = [
    pa.field("split", pa.string()),  # train / val / test, by video
    pa.field("segment", pa.int32()),  # trajectory segment of the clip (1-based)
    pa.field("context_frame_index", pa.list_(pa.int64())),  # N context frames, oldest first, the last is this row's
    pa.field("context_timestamp_s", pa.list_(f64)),
    pa.field("context_jpeg", pa.list_(pa.binary())),  # the N-1 earlier left views, oldest first
    pa.field("depth_png", pa.list_(pa.binary())),  # N left-view depth maps, 16-bit PNG, mm, 0 = invalid
    pa.field("depth_size", pa.list_(pa.int32())),  # width, height of the depth maps
    pa.field("tracks_xy", pa.list_(f32)),  # N x P x 2 (frame-major), pixels of the stored images
    pa.field("tracks_vis", pa.list_(pa.bool_())),  # N x P
    pa.field("target_step", pa.int32()),  # label steps from now to the sub-goal
    pa.field("people", pa.int32()),  # people detected in the current left view
    pa.field("people_max_area_px", f32),  # largest person box, px^2 (0 when none)
    pa.field("crossing_prob", f32),  # the scorer's P(crossing) for this time; NaN without a scorer
    pa.field("up", pa.list_(f64)),  # the segment's gravity 'up' in its world frame
]
PART_SCHEMA = pa.schema([f for f in CONTRACT_FIELDS + EXTRA_FIELDS if f.name != "split"])
SCHEMA = pa.schema(CONTRACT_FIELDS + EXTRA_FIELDS)


def write_part(path: Path, rows: list[dict[str, Any]], compression_level: int = 3) -> str:
    """Write one clip's rows atomically; returns the file's sha256 (its identity for packing)."""
    table = pa.Table.from_pylist(rows, schema=PART_SCHEMA)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd", compression_level=compression_level)
    return hashlib.sha256(path.read_bytes()).hexdigest()


def split_of(video_id: str, fractions: tuple[float, float, float], seed: int, val_videos: Iterable[str] = (),
             test_videos: Iterable[str] = ()) -> str:
    """The split of a video: named ones first, else a hash of (seed, video id) against the
    train/val/test fractions. Stable as a dataset grows: adding videos never moves others."""
    if video_id in set(test_videos):
        return "test"
    if video_id in set(val_videos):
        return "val"
    total = sum(fractions)
    u = int.from_bytes(hashlib.sha256(f"{seed}:{video_id}".encode()).digest()[:8], "little") / 2**64
    train, val, _ = (f / total for f in fractions)
    return "train" if u < train else "val" if u < train + val else "test"


def _row_bytes(table: pa.Table) -> list[int]:
    """Approximate stored bytes per row: the images and depth maps, plus labels and tracks."""
    cols = [table[n].to_pylist() for n in ("left_jpeg", "right_jpeg", "context_jpeg", "depth_png")]
    return [len(l) + len(r) + sum(map(len, c)) + sum(map(len, d)) + 2048 for l, r, c, d in zip(*cols)]


def _write_shard(folder: Path, split: str, pieces: list[pa.Table], row_group_rows: int, compression_level: int,
                 shards: list[dict[str, Any]], footers: list[pq.FileMetaData]) -> None:
    """Write the next shard of ``split`` from ``pieces``; its entry goes to ``shards``, its footer to ``footers``."""
    name = f"{split}-{sum(s['split'] == split for s in shards):05d}.parquet"
    table = pa.concat_tables(pieces)
    pq.write_table(table, folder / name, row_group_size=row_group_rows, compression="zstd",
                   compression_level=compression_level, write_statistics=["clip_id", "timestamp_s"],
                   metadata_collector=footers)
    footers[-1].set_file_path(name)  # _metadata refers to the shard by its name in the folder
    data = (folder / name).read_bytes()
    shards.append({"file": name, "split": split, "rows": table.num_rows, "bytes": len(data),
                   "sha256": hashlib.sha256(data).hexdigest(), "clips": sorted(set(table["clip_id"].to_pylist()))})


def pack(parts: list[tuple[str, str, Path]], out_dir: Path, target_mb: float, row_group_rows: int,
         compression_level: int, meta: dict[str, Any]) -> dict[str, Any]:
    """Pack (clip_id, split, part path) into sized shards in a new ``out_dir``; returns the
    dataset record written to ``out_dir/_dataset.json``."""
    target = target_mb * 1e6
    shards: list[dict[str, Any]] = []
    footers: list[pq.FileMetaData] = []
    with atomic_dir(out_dir) as tmp:
        for split in SPLITS:
            pieces: list[pa.Table] = []  # the next shard's rows, as slices of parts
            size = 0.0
            for _, path in sorted((c, p) for c, s, p in parts if s == split):
                t = pq.read_table(path, schema=PART_SCHEMA)
                t = t.append_column(pa.field("split", pa.string()), pa.array([split] * t.num_rows, pa.string()))
                t = t.select(SCHEMA.names).cast(SCHEMA)
                start = 0
                for i, nbytes in enumerate(_row_bytes(t)):  # cut inside a clip too: no shard grows past the target
                    if size > 0 and size + nbytes > target:
                        if i > start:
                            pieces.append(t.slice(start, i - start))
                        _write_shard(tmp, split, pieces, row_group_rows, compression_level, shards, footers)
                        pieces, size, start = [], 0.0, i
                    size += nbytes
                if t.num_rows > start:
                    pieces.append(t.slice(start, t.num_rows - start))
            if pieces:
                _write_shard(tmp, split, pieces, row_group_rows, compression_level, shards, footers)
        record = dict(meta, schema_version=SCHEMA_VERSION, shards=shards,
                      columns={f.name: str(f.type) for f in SCHEMA})
        (tmp / RECORD).write_text(json.dumps(record, indent=2, sort_keys=False) + "\n")
        if footers:
            pq.write_metadata(SCHEMA, tmp / "_metadata", metadata_collector=footers)
    return record


def read_dataset(shards_dir: str | Path) -> dict[str, Any]:
    p = Path(shards_dir) / RECORD
    if not p.is_file():
        raise FileNotFoundError(f"{shards_dir}: no {RECORD} (not a shard folder, or not packed yet)")
    return json.loads(p.read_text())


def shard_files(shards_dir: str | Path, split: str | None = None) -> list[Path]:
    """The shard files of ``shards_dir`` (of one split), checked against the dataset record."""
    d = Path(shards_dir)
    rec = read_dataset(d)
    files = [d / s["file"] for s in rec["shards"] if split is None or s["split"] == split]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise FileNotFoundError(f"{d}: {RECORD} lists shards that are missing: {', '.join(missing)}")
    return files


def label_stats(tables: list[pa.Table], horizon: int) -> dict[str, Any]:
    """Counts and label statistics of packed rows (for the dataset record and inspect)."""
    if not tables or not sum(t.num_rows for t in tables):
        return {"rows": 0}
    t = pa.concat_tables(tables)
    fut = np.asarray(t["future_xy"].to_pylist(), np.float32).reshape(t.num_rows, -1, 2)
    step = np.linalg.norm(np.diff(np.concatenate([np.zeros((len(fut), 1, 2)), fut], axis=1), axis=1), axis=2)
    tgt = np.asarray(t["target_xy"].to_pylist(), np.float32)
    arrived = np.asarray(t["arrived"].to_pylist(), bool)

    def q(a: np.ndarray) -> dict[str, float]:
        return {"mean": round(float(a.mean()), 4), "p10": round(float(np.percentile(a, 10)), 4),
                "p50": round(float(np.median(a)), 4), "p90": round(float(np.percentile(a, 90)), 4)}

    return {"rows": t.num_rows, "arrived_share": round(float(arrived.mean()), 4),
            "step_m": q(step.ravel()), "horizon_m": q(np.linalg.norm(fut[:, horizon - 1], axis=1)),
            "target_m": q(np.linalg.norm(tgt, axis=1)),
            "people": q(np.asarray(t["people"].to_pylist(), np.float32))}


def scenario_counts(scenarios: list[list[str]]) -> dict[str, int]:
    out = {s: 0 for s in SCENARIOS}
    for tags in scenarios:
        for s in tags:
            out[s] = out.get(s, 0) + 1
    return out
