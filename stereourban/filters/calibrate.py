"""Calibrate the filter's thresholds on a labelled handful of clips, from cached scores.

``labels.csv``: ``clip_id, start_s, end_s, walking`` (walking: 1/0, yes/no, true/false; start_s
and end_s may be empty for the whole clip). Each scored window takes the label of the span
covering most of it. For each scorer: precision, recall and F1 of "keep" at a sweep of
thresholds (motion: median speed; qwen2vl: P(walking)), and the best-F1 threshold. The
qwen2vl scores exist only for windows the motion check kept (the cascade), so its table
covers those.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np

from ..workspace import Workspace, read_json

TRUE, FALSE = {"1", "yes", "true", "y", "walking"}, {"0", "no", "false", "n", "not"}


class CalibrationError(ValueError):
    pass


def load_labels(path: Path) -> list[dict[str, Any]]:
    try:
        rows = list(csv.DictReader(Path(path).read_text().splitlines()))
    except OSError as e:
        raise CalibrationError(f"{path}: cannot read labels: {e}") from None
    out = []
    for n, r in enumerate(rows, start=2):
        if not r.get("clip_id"):
            raise CalibrationError(f"{path}:{n}: needs columns clip_id, start_s, end_s, walking")
        v = (r.get("walking") or "").strip().lower()
        if v not in TRUE | FALSE:
            raise CalibrationError(f"{path}:{n}: walking must be 1/0, yes/no or true/false, got {v!r}")
        out.append({"clip_id": r["clip_id"], "start_s": float(r["start_s"]) if r.get("start_s") else -np.inf,
                    "end_s": float(r["end_s"]) if r.get("end_s") else np.inf, "walking": v in TRUE})
    return out


def _label(window: dict, labels: list[dict]) -> bool | None:
    best, cover = None, 0.0
    for lab in labels:
        ov = min(window["end_s"], lab["end_s"]) - max(window["start_s"], lab["start_s"])
        if ov > cover:
            best, cover = lab["walking"], ov
    return best if cover >= 0.5 * (window["end_s"] - window["start_s"]) else None


def _table(scores: np.ndarray, truth: np.ndarray, thresholds: np.ndarray) -> list[dict[str, float]]:
    rows = []
    for t in thresholds:
        keep = scores >= t
        tp, fp, fn = int(np.sum(keep & truth)), int(np.sum(keep & ~truth)), int(np.sum(~keep & truth))
        p = tp / (tp + fp) if tp + fp else 1.0
        r = tp / (tp + fn) if tp + fn else 1.0
        rows.append({"threshold": round(float(t), 3), "precision": round(p, 3), "recall": round(r, 3),
                     "f1": round(2 * p * r / (p + r), 3) if p + r else 0.0, "kept": int(keep.sum())})
    return rows


def calibrate(ws: Workspace, labels_path: Path) -> dict[str, Any]:
    labels = load_labels(labels_path)
    by_clip: dict[str, list[dict]] = {}
    for lab in labels:
        by_clip.setdefault(lab["clip_id"], []).append(lab)
    samples: dict[str, list[tuple[float, bool]]] = {"motion": [], "qwen2vl": []}
    for clip_id, labs in by_clip.items():
        f = ws.filter_result(clip_id)
        if not f.is_file():
            raise CalibrationError(f"clip {clip_id} has no filter decisions in {ws.root}: run the filter first")
        for w in read_json(f)["windows"]:
            truth = _label(w, labs)
            if truth is None:
                continue
            m = w["scores"].get("motion") or {}
            if "speed_mps" in m:
                samples["motion"].append((m["speed_mps"] if m.get("forward", 0) > 0 else 0.0, truth))
            q = w["scores"].get("qwen2vl")
            if q:
                samples["qwen2vl"].append((q["walking"], truth))
    sweeps = {"motion": np.round(np.arange(0.1, 1.55, 0.1), 2), "qwen2vl": np.round(np.arange(0.05, 1.0, 0.05), 2)}
    report: dict[str, Any] = {"labels": str(labels_path), "scorers": {}}
    for name, pts in samples.items():
        if not pts:
            continue
        s, t = np.array([p[0] for p in pts]), np.array([p[1] for p in pts])
        rows = _table(s, t, sweeps[name])
        top = max((r["f1"], r["precision"]) for r in rows)
        plateau = [r for r in rows if (r["f1"], r["precision"]) == top]
        best = plateau[len(plateau) // 2]  # the middle of the best plateau: the widest margin
        report["scorers"][name] = {"windows": len(pts), "walking": int(t.sum()), "table": rows, "best": best,
                                   "setting": "filter.motion.min_speed_mps" if name == "motion" else "filter.qwen2vl.threshold"}
    if not report["scorers"]:
        raise CalibrationError("no scored window is covered by a label")
    return report


def print_calibration(report: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    for name, r in report["scorers"].items():
        t = Table(title=f"{name}: {r['windows']} labelled windows ({r['walking']} walking)")
        for col in ("threshold", "precision", "recall", "f1", "kept"):
            t.add_column(col, justify="right")
        for row in r["table"]:
            style = "bold green" if row == r["best"] else None
            t.add_row(*(str(row[c]) for c in ("threshold", "precision", "recall", "f1", "kept")), style=style)
        console.print(t)
        console.print(f"best F1 at {r['setting']} = {r['best']['threshold']}")
