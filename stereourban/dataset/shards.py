"""The Parquet shards: schema, per-clip parts, packing into sized shards, and reading.

The shard stage builds each clip's rows into ``W/samples/<clip_id>.parquet`` (a *part*,
one per clip, so that a re-run only rebuilds what changed), then *packs* all parts into
``W/shards/<split>-NNNNN.parquet`` of about ``target_mb`` each, with ``_dataset.json``
(the dataset record) and ``_metadata`` (Parquet's summary file: every shard's footer)
beside them; the leading underscore makes pyarrow, pandas and Dask skip both when they read
the folder as one dataset. Packing writes a whole new folder and swaps it in, so a reader never sees a
half-written dataset: every ``*.parquet`` under ``W/shards`` is complete. Rows are ordered
by split, clip and time; the same parts and config give byte-identical shards.

Columns: ``schema.COLUMNS`` (CONTRACT.md's columns first, then the documented extras); the
record carries the schema with its shapes (``schema.describe``), and readers check it.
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
from .schema import (COLUMNS, PART_SCHEMA, SCENARIOS, SCHEMA, SCHEMA_VERSION, check_lengths, check_record, describe,
                     dims_for, dims_of)

SHAPED = [c.name for c in COLUMNS if c.part and c.shape and c.shape != ("*",)] + ["clip_id", "timestamp_s"]

__all__ = ["RECORD", "SCENARIOS", "SCHEMA", "SCHEMA_VERSION", "SPLITS", "geometry_differences", "label_geometry",
           "label_stats", "pack", "read_dataset", "read_part", "scenario_counts", "shard_files", "split_of",
           "write_part"]

RECORD = "_dataset.json"
SPLITS = ("train", "val", "test")


def write_part(path: Path, rows: list[dict[str, Any]], compression_level: int = 3) -> None:
    """Write one clip's rows atomically (its sha256, its identity for packing, goes into the
    shard stage's outputs record: ``Stage.digest``)."""
    table = pa.Table.from_pylist(rows, schema=PART_SCHEMA)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd", compression_level=compression_level)


def read_part(path: Path, columns: list[str]) -> list[dict[str, Any]]:
    """One clip's rows (``columns`` of them) in time order; none where the clip has no part file."""
    if not Path(path).is_file():
        return []
    return sorted(pq.read_table(path, columns=columns).to_pylist(), key=lambda r: r["timestamp_s"])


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
    dataset record written to ``out_dir/_dataset.json``, with the schema of the rows' dims
    (read off the first row; every row is checked against them)."""
    target = target_mb * 1e6
    shards: list[dict[str, Any]] = []
    footers: list[pq.FileMetaData] = []
    dims: dict[str, int] | None = None
    with atomic_dir(out_dir) as tmp:
        for split in SPLITS:
            pieces: list[pa.Table] = []  # the next shard's rows, as slices of parts
            size = 0.0
            for _, path in sorted((c, p) for c, s, p in parts if s == split):
                t = pq.read_table(path, schema=PART_SCHEMA)
                shaped = t.select(SHAPED).to_pylist()
                if shaped:
                    dims = dims or dims_of(shaped[0])
                    check_lengths(shaped, dims)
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
                      columns={f.name: str(f.type) for f in SCHEMA}, schema=describe(dims or dims_for(0, 0, 0, False)))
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
    """The shard files of ``shards_dir`` (of one split; None or "all": every one), checked against
    the dataset record and its schema."""
    d = Path(shards_dir)
    split = None if split == "all" else split
    rec = read_dataset(d)
    check_record(rec, str(d))
    files = [d / s["file"] for s in rec["shards"] if split is None or s["split"] == split]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise FileNotFoundError(f"{d}: {RECORD} lists shards that are missing: {', '.join(missing)}")
    return files


GEOMETRY_KEYS = ("rate_hz", "stride_s", "context", "horizon", "arrival", "arrived_prob", "arrived_steps", "far_steps",
                 "arrive_radius_m", "arrive_within", "target_steps", "up")
COORDINATE_FRAME = "current frame's ground plane: x right, y forward, metres"


def label_geometry(record: dict[str, Any]) -> dict[str, Any]:
    """What a model trained on these shards learnt to predict: the label rate and stride, context
    N, horizon H, the arrival rule and its parameters, the image size, the coordinate frame and
    the schema version. A checkpoint records it; evaluate and serve compare it."""
    cfg = record.get("config") or {}
    geo = {k: cfg[k] for k in GEOMETRY_KEYS if k in cfg}
    if geo.get("stride_s") in (0, 0.0) and "rate_hz" in geo:
        geo["stride_s"] = 1.0 / geo["rate_hz"]  # 0 means one label step
    if geo.get("arrival") == "time":
        for k in ("arrive_radius_m", "arrive_within", "target_steps"):
            geo.pop(k, None)
    elif geo.get("arrival") == "distance":
        for k in ("arrived_prob", "arrived_steps", "far_steps"):
            geo.pop(k, None)
    geo["image_size"] = record.get("image_size")
    geo["coordinate_frame"] = COORDINATE_FRAME
    geo["schema_version"] = record.get("schema_version")
    return geo


def geometry_differences(trained: dict[str, Any], here: dict[str, Any]) -> list[str]:
    """'key trained V, here W' for each entry that differs (keys either side lacks included)."""
    out = []
    for k in sorted(set(trained) | set(here)):
        a, b = trained.get(k), here.get(k)
        if isinstance(a, float) or isinstance(b, float):
            same = a is not None and b is not None and abs(float(a) - float(b)) < 1e-9
        else:
            same = (list(a) if isinstance(a, tuple) else a) == (list(b) if isinstance(b, tuple) else b)
        if not same:
            out.append(f"{k} trained {a!r}, here {b!r}")
    return out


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
