"""The shard schema as data: every column's type, shape, unit and meaning, and ``make_row``.

Shapes are written in the dataset's dimensions (``DIMS``), resolved per dataset and stored in
``_dataset.json`` (``schema``: version, dims, columns), so a reader learns them from the record,
never from the writer's config. ``check_record`` is what every reader calls first.

The flattened list columns are row-major: ``past_xy`` ``[N, 2]`` is x0, y0, x1, y1, ...
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import pyarrow as pa

SCHEMA_VERSION = 2  # 2: _dataset.json carries the schema (columns, dims); the columns are those of 1
SCENARIOS = ("turn", "crossing", "detour", "proximity", "crowd", "other")

DIMS = {
    "N": "context frames (shard.context; the current one last)",
    "H": "future waypoints (shard.horizon)",
    "P": "tracked points (shard.track_grid columns x rows; 0 without tracks)",
    "D": "stored depth maps per row (N, or 0 without depth)",
    "S": "entries of depth_size (2, or 0 without depth)",
}

f32, f64 = pa.float32(), pa.float64()


@dataclass(frozen=True)
class Column:
    name: str
    type: pa.DataType
    shape: tuple[str | int, ...]  # () scalar; dimensions of a flattened list ("N", 2 ...); ("*",) any length
    unit: str
    doc: str
    contract: bool = False  # one of CONTRACT.md's columns
    part: bool = True  # stored in a clip's part (``split`` is added when packing)


COLUMNS: tuple[Column, ...] = (
    Column("clip_id", pa.string(), (), "", "a clip id starts with its video id (walk-01-c000)", True),
    Column("video_id", pa.string(), (), "", "the source video", True),
    Column("frame_index", pa.int64(), (), "frame", "frame number in the source video", True),
    Column("timestamp_s", f64, (), "s", "seconds on the source video's clock", True),
    Column("left_jpeg", pa.binary(), (), "JPEG", "rectified left pinhole view of the current frame", True),
    Column("right_jpeg", pa.binary(), (), "JPEG", "rectified right pinhole view of the current frame", True),
    Column("intrinsics", pa.list_(f32), (4,), "px", "fx, fy, cx, cy of the stored images", True),
    Column("baseline_m", f32, (), "m", "stereo baseline", True),
    Column("pose", pa.list_(f64), (4, 4), "m", "left camera-to-world, row-major, OpenCV camera axes", True),
    Column("past_xy", pa.list_(f32), ("N", 2), "m", "positions of the N context frames, oldest first, the current = 0,0", True),
    Column("future_xy", pa.list_(f32), ("H", 2), "m", "the next H waypoints (1..H label steps ahead)", True),
    Column("target_xy", pa.list_(f32), (2,), "m", "the sub-goal", True),
    Column("arrived", pa.bool_(), (), "", "arrival label for that sub-goal", True),
    Column("scenarios", pa.list_(pa.string()), ("*",), "", f"subset of {', '.join(SCENARIOS)}", True),
    Column("split", pa.string(), (), "", "train / val / test, by video", part=False),
    Column("segment", pa.int32(), (), "", "trajectory segment of the clip (1-based)"),
    Column("context_frame_index", pa.list_(pa.int64()), ("N",), "frame", "the N context frames, oldest first, the last is this row's"),
    Column("context_timestamp_s", pa.list_(f64), ("N",), "s", "their source-clock times"),
    Column("context_jpeg", pa.list_(pa.binary()), ("N-1",), "JPEG", "the N-1 earlier left views, oldest first"),
    Column("depth_png", pa.list_(pa.binary()), ("D",), "mm", "left-view depth maps of the context, 16-bit PNG, 0 = invalid"),
    Column("depth_size", pa.list_(pa.int32()), ("S",), "px", "width, height of the depth maps"),
    Column("tracks_xy", pa.list_(f32), ("N", "P", 2), "px", "point tracks over the context, frame-major, pixels of the stored images"),
    Column("tracks_vis", pa.list_(pa.bool_()), ("N", "P"), "", "track visibility"),
    Column("target_step", pa.int32(), (), "step", "label steps from now to the sub-goal"),
    Column("people", pa.int32(), (), "", "people detected in the current left view"),
    Column("people_max_area_px", f32, (), "px^2", "largest person box (0 when none)"),
    Column("crossing_prob", f32, (), "", "the scorer's P(crossing) for this time; NaN without a scorer"),
    Column("up", pa.list_(f64), (3,), "", "the segment's gravity 'up' in its world frame"),
)
BY_NAME = {c.name: c for c in COLUMNS}
SCHEMA = pa.schema([pa.field(c.name, c.type) for c in COLUMNS])
PART_SCHEMA = pa.schema([pa.field(c.name, c.type) for c in COLUMNS if c.part])


class SchemaMismatch(ValueError):
    """Shards this version cannot read as they are; the message says what to run."""


def dims_for(context: int, horizon: int, track_points: int, depth: bool) -> dict[str, int]:
    return {"N": context, "H": horizon, "P": track_points, "D": context if depth else 0, "S": 2 if depth else 0}


def dims_of(row: dict[str, Any]) -> dict[str, int]:
    """The dims a row was built with (packing reads them off the first row and checks the rest)."""
    n = len(row["past_xy"]) // 2
    return dims_for(n, len(row["future_xy"]) // 2, len(row["tracks_vis"]) // max(n, 1), bool(row["depth_png"]))


def length(col: Column, dims: dict[str, int]) -> int | None:
    """Number of list elements of ``col`` (None: any)."""
    n = 1
    for d in col.shape:
        if d == "*":
            return None
        n *= d if isinstance(d, int) else (dims["N"] - 1 if d == "N-1" else dims[d])
    return n


def describe(dims: dict[str, int]) -> dict[str, Any]:
    """The ``schema`` entry of ``_dataset.json``."""
    return {"version": SCHEMA_VERSION, "dims": dict(dims), "dim_docs": DIMS,
            "columns": [{"name": c.name, "dtype": str(c.type), "shape": list(c.shape), "length": length(c, dims),
                         "unit": c.unit, "doc": c.doc, "contract": c.contract} for c in COLUMNS]}


def check_record(record: dict[str, Any], where: str) -> dict[str, int]:
    """The dataset's dims, after checking that its schema is the one this version reads."""
    version = record.get("schema_version")
    if version != SCHEMA_VERSION or "schema" not in record:
        raise SchemaMismatch(f"{where}: shards of schema version {version}, this stereourban reads version "
                             f"{SCHEMA_VERSION}: repack them with `stereourban shard --manifest M --workspace W` "
                             "(the per-clip rows are kept; only the packing is redone)")
    stored = {c["name"]: c for c in record["schema"]["columns"]}
    missing = [c.name for c in COLUMNS if c.name not in stored]
    if missing:
        raise SchemaMismatch(f"{where}: the shards lack columns {', '.join(missing)}: rebuild them with "
                             "`stereourban shard --force`")
    dims = record["schema"]["dims"]
    for c in COLUMNS:
        if stored[c.name]["length"] != length(c, dims):
            raise SchemaMismatch(f"{where}: column {c.name} holds {stored[c.name]['length']} values a row, the "
                                 f"schema says {length(c, dims)} for dims {dims}: rebuild with `stereourban shard --force`")
    return dims


def make_row(**values: Any) -> dict[str, Any]:
    """One part row: every part column, in schema order. Raises ValueError naming a missing or
    unknown column (a list's length is checked against the dataset's dims when packing)."""
    names = [c.name for c in COLUMNS if c.part]
    unknown = sorted(set(values) - set(names))
    missing = [n for n in names if n not in values]
    if unknown or missing:
        raise ValueError(f"shard row: unknown columns {unknown}, missing {missing}")
    return {n: values[n] for n in names}


def check_lengths(rows: list[dict[str, Any]], dims: dict[str, int]) -> None:
    """Every list column of every row has the length the schema gives for ``dims``."""
    for c in COLUMNS:
        n = length(c, dims) if c.shape else None
        if not c.part or n is None:
            continue
        bad = [r for r in rows if len(r[c.name]) != n]
        if bad:
            raise ValueError(f"shard row {bad[0]['clip_id']} @ {bad[0]['timestamp_s']:.2f} s: {c.name} has "
                             f"{len(bad[0][c.name])} values, the schema says {n} ({c.shape} with {dims})")
