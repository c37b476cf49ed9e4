"""The filter's decision for one clip (``W/clips/<clip_id>/filter.json``), as later stages read it.

Written by the filter stage: per window its scores and keep/drop reason, and the kept ``spans``
(source-clock seconds) that go on to odometry. Odometry reads the spans, the shard stage the
scorer's crossing answers; neither spells the file's keys.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..workspace import read_json


@dataclass
class FilterDecision:
    windows: list[dict[str, Any]]
    spans: list[list[float]]

    @classmethod
    def load(cls, path: Path) -> "FilterDecision":
        data = read_json(path)
        return cls(data.get("windows", []), data["spans"])

    def crossing_prob(self, t: float) -> float:
        """The scorer's P(crossing) of the window holding ``t``; NaN when no scorer answered it."""
        for w in self.windows:
            if w["start_s"] - 1e-6 <= t < w["end_s"]:
                p = w.get("scores", {}).get("qwen2vl", {}).get("crossing")
                return float(p) if p is not None else float("nan")
        return float("nan")
