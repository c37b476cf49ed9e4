"""The paper's metrics, as the reference code computes them (NOTES.md "Metrics").

Per sample, with predicted and true waypoints (H, 2) in the current ground plane:

- ``l2_m``: the largest Euclidean error over the H steps (the reference's Euclidean variant;
  ``l2_maxabs_m``, its other variant, the largest absolute coordinate error, is kept too).
- ``maoe_deg``: the largest angle over the H steps between the predicted and the true
  waypoint vectors from the current position; samples whose H-th true waypoint lies within
  1 m are left out of MAOE (their direction is noise).
- ``arrival_acc``: (predicted probability >= 0.5) == label, in percent.

Tables: per scenario (a sample counts in each of its tags), their unweighted ``mean`` over
the scenarios that have samples, and ``all`` (mean over samples).
"""

from __future__ import annotations

import math

import numpy as np

from ..dataset.shards import SCENARIOS

MAOE_MIN_DIST_M = 1.0


def per_sample(pred: np.ndarray, true: np.ndarray, arrived_prob: np.ndarray, arrived: np.ndarray) -> dict[str, np.ndarray]:
    """pred, true (S, H, 2); arrived_prob, arrived (S,). Per-sample metrics (NaN MAOE where left out)."""
    pred, true = np.asarray(pred, float), np.asarray(true, float)
    err = np.linalg.norm(pred - true, axis=-1)  # (S, H)
    l2 = err.max(axis=1)
    l2_maxabs = np.abs(pred - true).max(axis=(1, 2))
    dot = (pred * true).sum(-1)
    norms = np.linalg.norm(pred, axis=-1) * np.linalg.norm(true, axis=-1)
    cos = np.where(norms > 1e-9, dot / np.maximum(norms, 1e-12), 1.0)
    ang = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    # a predicted zero vector has no direction: count it as the worst case (90 deg) unless the truth is zero too
    ang = np.where((np.linalg.norm(pred, axis=-1) < 1e-9) & (np.linalg.norm(true, axis=-1) > 1e-9), 90.0, ang)
    maoe = np.where(np.linalg.norm(true[:, -1], axis=-1) >= MAOE_MIN_DIST_M, ang.max(axis=1), np.nan)
    correct = ((np.asarray(arrived_prob) >= 0.5) == np.asarray(arrived, bool)).astype(float)
    return {"l2_m": l2, "l2_maxabs_m": l2_maxabs, "maoe_deg": maoe, "arrival_ok": correct}


def _summary(m: dict[str, np.ndarray], sel: np.ndarray) -> dict[str, float | int | None]:
    n = int(sel.sum())
    if n == 0:
        return {"l2_m": None, "maoe_deg": None, "arrival_acc": None, "count": 0}
    maoe = m["maoe_deg"][sel]
    maoe = maoe[np.isfinite(maoe)]

    def r(x: float) -> float:
        return round(float(x), 4)

    return {"l2_m": r(m["l2_m"][sel].mean()), "maoe_deg": r(maoe.mean()) if len(maoe) else None,
            "arrival_acc": r(100.0 * m["arrival_ok"][sel].mean()), "count": n}


def scenario_table(m: dict[str, np.ndarray], scenarios: list[list[str]]) -> dict[str, dict]:
    """scenario -> {l2_m, maoe_deg, arrival_acc, count} for SCENARIOS, 'mean' and 'all'."""
    out = {}
    for s in SCENARIOS:
        out[s] = _summary(m, np.array([s in tags for tags in scenarios], bool))
    have = [out[s] for s in SCENARIOS if out[s]["count"]]

    def mean_of(key: str):
        vals = [v[key] for v in have if v[key] is not None]
        return round(float(np.mean(vals)), 4) if vals else None

    out["mean"] = {"l2_m": mean_of("l2_m"), "maoe_deg": mean_of("maoe_deg"), "arrival_acc": mean_of("arrival_acc"),
                   "count": len(have)}
    out["all"] = _summary(m, np.ones(len(scenarios), bool))
    return out


def format_table(results: dict[str, dict]) -> str:
    """The paper's layout: a block per method, rows L2 / MAOE / Arrival, columns the scenarios."""
    cols = [*SCENARIOS, "mean", "all"]
    lines = [f"{'method':18} {'metric':12} " + " ".join(f"{c:>9}" for c in cols)]
    for method, table in results.items():
        for key, label in (("l2_m", "L2 (m)"), ("maoe_deg", "MAOE (deg)"), ("arrival_acc", "Arrival (%)")):
            vals = []
            for c in cols:
                v = table[c][key]
                vals.append(f"{v:9.2f}" if isinstance(v, (int, float)) and v is not None and not math.isnan(v) else f"{'-':>9}")
            lines.append(f"{method:18} {label:12} " + " ".join(vals))
        lines.append(f"{'':18} {'count':12} " + " ".join(f"{table[c]['count']:>9}" for c in cols))
    return "\n".join(lines)
