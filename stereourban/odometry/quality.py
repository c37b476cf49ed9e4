"""The odometry stage's per-frame quality file, ``W/odometry/<clip_id>.quality.csv``: one writer
(the stage, and rehydrate from a release) and one reader (the report, ``view``, the annotations
release), so its columns and their types are said once.

Columns: ``timestamp_s`` (source clock), ``segment`` (1-based; 0: a frame outside every kept
segment), ``tracked`` and ``inliers`` (features), ``inlier_ratio``, ``reproj_px`` (median, NaN
where nothing was fitted), ``keyframe`` (0/1), ``event`` (why a frame was skipped or a segment
ended; empty otherwise).
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any, Iterable

COLUMNS = ("timestamp_s", "segment", "tracked", "inliers", "inlier_ratio", "reproj_px", "keyframe", "event")
_TYPES = {"timestamp_s": float, "segment": int, "tracked": int, "inliers": int, "inlier_ratio": float,
          "reproj_px": float, "keyframe": int, "event": str}


def quality_text(rows: Iterable[dict[str, Any]], columns: Iterable[str] = COLUMNS) -> str:
    """The CSV text of quality rows (``columns``: a release's own, when rehydrating one)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(columns), lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def _typed(col: str, value: str) -> Any:
    kind = _TYPES.get(col, str)
    if kind is str:
        return value
    if value in ("", "nan", "NaN"):
        return math.nan if kind is float else 0
    return kind(float(value)) if kind is int else kind(value)


def read_quality(path: Path) -> list[dict[str, Any]]:
    """The rows of a quality file with their columns' types (a column this version does not know
    stays text)."""
    with Path(path).open(newline="") as f:
        return [{k: _typed(k, v if v is not None else "") for k, v in r.items()} for r in csv.DictReader(f)]
