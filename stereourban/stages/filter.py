"""Stage 4, filter: keep the windows of each rectified clip that show egocentric forward walking.

Each clip is cut into windows of ``filter.window_s``. The scorers of ``filter.scorers`` run as
a cascade: ``motion`` (stereo PnP speed and direction, filters/motion.py) on every window,
then ``qwen2vl`` (filters/qwen2vl.py) on the windows still kept, which also answers the
scenario questions (crossing, crowd) for the labels. A window is kept when every scorer
keeps it; consecutive kept windows form spans, and spans of at least ``min_span_s`` go on
to odometry. The rectified clip is decoded at most once for all scorers.

Scores are cached in ``W/clips/<clip_id>/scores/<scorer>.json`` under a key of the settings
that change them (not the thresholds), so changing a threshold re-decides without
re-scoring. Decisions go to ``W/clips/<clip_id>/filter.json`` and the ledger.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..clips import RectifiedClip
from ..config import ConfigError, setting
from ..filters import motion
from ..filters.motion import MotionFilterConfig
from ..filters.qwen2vl import Qwen2VLFilterConfig
from ..manifest import Source
from ..workspace import ClipFiles, Workspace, atomic_write_json, read_json
from .base import Filtered, Outcome, Stage, StageContext, StageOption, Task

SCORERS = ("motion", "qwen2vl")
QWEN_PROMPT_VERSION = 1


@dataclass
class FilterConfig:
    """Which clip windows are egocentric forward walking; the kept spans go on to odometry."""

    window_s: float = setting(10.0, above=0)  # decision windows; a remainder under half a window joins the last one
    # the cascade, in order: motion, qwen2vl
    scorers: list[str] = setting(factory=lambda: ["motion"], choices=SCORERS, what="scorer(s)")
    min_span_s: float = setting(10.0, at_least=0)  # kept spans shorter than this are dropped (the label horizon is 10 s)
    motion: MotionFilterConfig = field(default_factory=MotionFilterConfig)
    qwen2vl: Qwen2VLFilterConfig = field(default_factory=Qwen2VLFilterConfig)


def plan_windows(start: float, end: float, window_s: float) -> list[tuple[float, float]]:
    """Windows of ``window_s`` over [start, end); a remainder under half a window joins the last."""
    if end <= start:
        return []
    edges = list(np.arange(start, end, window_s)) + [end]
    if len(edges) > 2 and edges[-1] - edges[-2] < window_s / 2:
        edges.pop(-2)
    return [(round(float(a), 6), round(float(b), 6)) for a, b in zip(edges[:-1], edges[1:])]


def merge_spans(windows: list[dict], min_span_s: float) -> tuple[list[list[float]], list[list[float]]]:
    """(kept spans, dropped short spans) from consecutive kept windows."""
    spans: list[list[float]] = []
    for w in windows:
        if not w["keep"]:
            continue
        if spans and abs(spans[-1][1] - w["start_s"]) < 1e-6:
            spans[-1][1] = w["end_s"]
        else:
            spans.append([w["start_s"], w["end_s"]])
    kept = [s for s in spans if s[1] - s[0] >= min_span_s - 1e-6]
    return kept, [s for s in spans if s not in kept]


def _args(item: str, source: Source, ws: Workspace) -> dict[str, Any]:
    """The title and caption the scorer reads: the manifest's, else the downloaded metadata's."""
    info = ws.info_path(source.video_id)
    meta = read_json(info) if info.is_file() else {}
    return {"title": source.title or meta.get("title", ""),
            "caption": source.caption or (meta.get("description") or "").strip()[:500]}


def _uses_model(cfg) -> bool:
    return "qwen2vl" in cfg.filter.scorers


def _environment(cfg) -> None:
    if "qwen2vl" in cfg.filter.scorers:
        from ..filters.qwen2vl import ScorerUnavailable, check_available

        try:
            check_available(cfg.filter.qwen2vl.model)
        except ScorerUnavailable as e:
            raise ConfigError(f"filter.qwen2vl: {e}") from None


# ----------------------------------------------------------------------------- scoring, cached
def _cache(path: Path, key: dict) -> dict | None:
    if path.is_file():
        data = read_json(path)
        if data.get("key") == key:
            return data
    return None


def _decode(clip: RectifiedClip, gray_at: set[int], colour_at: set[int]) -> tuple[dict, dict]:
    """One pass over the clip: grayscale pairs at ``gray_at`` and colour left views at ``colour_at``
    (indices into the clip's frame list)."""
    import cv2

    gray, colour = {}, {}
    last = max(gray_at | colour_at, default=-1)
    for i, (_, _, left, right) in enumerate(clip.pairs()):
        if i > last:
            break
        if i in gray_at:
            gray[i] = (cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), cv2.cvtColor(right, cv2.COLOR_RGB2GRAY))
        if i in colour_at:
            colour[i] = left
    return gray, colour


def _nearest(times: np.ndarray, t: float) -> int:
    return int(np.argmin(np.abs(times - t)))


def score_clip(clip: RectifiedClip, cfg, title: str, caption: str, windows: list[tuple[float, float]]) -> list[dict[str, Any]]:
    """Run (or load) every scorer of the cascade; returns per-window records with decisions.
    The clip is decoded at most once, for every scorer that has something left to score."""
    fr = clip.frames
    times = np.asarray(fr["timestamp_s"], float)
    cal = clip.calib
    fx, fy, cx, cy = cal["K"]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    recs = [{"start_s": a, "end_s": b, "keep": True, "reason": "", "scores": {}} for a, b in windows]

    # what has to be decoded: motion pairs (if not cached) and qwen frames (decided after motion)
    mkey = {"rate_hz": cfg.motion.rate_hz, "version": 1}
    mcache = _cache(ClipFiles.score(clip.root, "motion"), mkey) if "motion" in cfg.scorers else None
    pair_idx: list[tuple[int, int]] = []
    if "motion" in cfg.scorers and mcache is None:
        step = 1.0 / cfg.motion.rate_hz
        t = times[0]
        while t + step <= times[-1] + 1e-6:
            a, b = _nearest(times, t), _nearest(times, t + step)
            if b > a:
                pair_idx.append((a, b))
            t += step
    q = cfg.qwen2vl
    qkey = {"model": q.model, "frames": q.frames, "max_pixels": q.max_pixels, "prompt": QWEN_PROMPT_VERSION,
            "questions": ["walking", *q.questions], "title": title, "caption": caption}
    qcache = (_cache(ClipFiles.score(clip.root, "qwen2vl"), qkey) or {"key": qkey, "windows": {}}) if "qwen2vl" in cfg.scorers else None

    # the frames the VLM would need for every window it has no cached score for: which of them it
    # scores depends on the motion decisions below, but decoding them now keeps it to one pass
    qwen_frames: dict[tuple[float, float], list[int]] = {}
    if qcache is not None:
        from ..filters.qwen2vl import frames_for_window

        qwen_frames = {(r["start_s"], r["end_s"]): [_nearest(times, t) for t in
                                                    frames_for_window(r["start_s"], r["end_s"], q.frames)]
                       for r in recs if f"{r['start_s']}-{r['end_s']}" not in qcache["windows"]}
    gray_at = {i for p in pair_idx for i in p}
    colour_at = {i for v in qwen_frames.values() for i in v}
    gray, colour = _decode(clip, gray_at, colour_at) if gray_at or colour_at else ({}, {})
    if "motion" in cfg.scorers:
        if mcache is None:
            pairs = [motion.pair_motion(gray[a][0], gray[a][1], gray[b][0], K, cal["baseline_m"],
                                        float(times[b] - times[a]), float(times[a])) for a, b in pair_idx]
            mcache = {"key": mkey, "pairs": [p.__dict__ for p in pairs]}
            atomic_write_json(ClipFiles.score(clip.root, "motion"), mcache)
        pairs = [motion.PairMotion(**p) for p in mcache["pairs"]]

    for name in cfg.scorers:
        if name == "motion":
            for r in recs:
                summary = motion.window_summary([p for p in pairs if r["start_s"] <= p.t0 < r["end_s"]])
                keep, why = motion.decide(summary, cfg.motion.min_speed_mps, cfg.motion.min_forward, cfg.motion.min_tracked)
                r["scores"]["motion"] = summary
                if r["keep"] and not keep:
                    r["keep"], r["reason"] = False, f"motion: {why}"
        elif name == "qwen2vl":
            todo = [r for r in recs if r["keep"] and f"{r['start_s']}-{r['end_s']}" not in qcache["windows"]]
            if todo:
                from ..filters.qwen2vl import get_scorer

                scorer = get_scorer(q.model, q.device, q.dtype, q.max_pixels)
                batch = [([colour[i] for i in qwen_frames[(r["start_s"], r["end_s"])]], title, caption) for r in todo]
                answers = {qn: scorer.score(batch, qn, q.batch_size) for qn in ["walking", *q.questions]}
                for k, r in enumerate(todo):
                    qcache["windows"][f"{r['start_s']}-{r['end_s']}"] = {qn: round(v[k], 6) for qn, v in answers.items()}
                atomic_write_json(ClipFiles.score(clip.root, "qwen2vl"), qcache)
            for r in recs:
                got = qcache["windows"].get(f"{r['start_s']}-{r['end_s']}")
                if got is None:
                    continue  # dropped earlier in the cascade: never scored
                r["scores"]["qwen2vl"] = got
                if r["keep"] and got["walking"] < q.threshold:
                    r["keep"], r["reason"] = False, f"qwen2vl: P(walking) {got['walking']:.2f} < {q.threshold:g}"
    return recs


def run(task: Task, ctx: StageContext) -> Outcome:
    cfg = ctx.config.filter
    clip = RectifiedClip(ctx.workspace.clip_dir(task.item))
    fr = clip.frames
    rate = clip.calib["rate_hz"]
    windows = plan_windows(fr["timestamp_s"][0], fr["timestamp_s"][-1] + 1.0 / rate, cfg.window_s)
    recs = score_clip(clip, cfg, task.args.get("title", ""), task.args.get("caption", ""), windows)
    spans, short = merge_spans(recs, cfg.min_span_s)
    kept_s = sum(b - a for a, b in spans)
    speeds = [r["scores"]["motion"].get("speed_mps") for r in recs if "motion" in r["scores"]]
    figures = {"windows": len(recs), "windows_kept": sum(r["keep"] for r in recs), "kept_s": round(kept_s, 3),
               "spans": spans, "scorers": list(cfg.scorers)}
    if _uses_model(ctx.config):  # which process scored, and how many models it has loaded
        from ..filters import qwen2vl

        figures["scorer_process"] = {"pid": os.getpid(), "model_loads": qwen2vl.LOADS}
    if any(v is not None for v in speeds):
        figures["speed_mps"] = round(float(np.median([v for v in speeds if v is not None])), 3)
    decision = {"clip_id": task.item, "windows": recs, "spans": spans, "short_spans_dropped": short,
                "config": json.loads(json.dumps(cfg, default=lambda o: o.__dict__))}
    out = ctx.workspace.filter_result(task.item)
    atomic_write_json(out, decision)
    if not spans:
        refused = [r["reason"] for r in recs if not r["keep"]]
        why = refused[0] if refused else f"kept windows form no span of {cfg.min_span_s:g} s"
        raise Filtered(f"no walking span kept ({figures['windows_kept']}/{len(recs)} windows): {why}", figures)
    scores = [p for p in (ClipFiles.score(clip.root, n) for n in cfg.scorers) if p.is_file()]
    return Outcome(figures=figures, outputs=[out, *scores])


def summary(f: dict) -> list[str]:
    parts = []
    if "windows" in f and "windows_kept" in f:
        parts.append(f"kept={f['windows_kept']}/{f['windows']}win {f.get('kept_s', 0):g}s")
    if "speed_mps" in f:
        parts.append(f"speed={f['speed_mps']:.2f}m/s")
    return parts


def _calibrate(ws: Workspace, labels: Path | None) -> None:
    """``--calibrate labels.csv``: precision/recall per threshold against hand labels."""
    if labels is None:
        return
    from ..filters.calibrate import calibrate, print_calibration

    report = calibrate(ws, labels)  # CalibrationError (a ValueError) names the bad line
    atomic_write_json(ws.filter_calibration_path(), report)
    print_calibration(report)


CALIBRATE = StageOption("--calibrate", "labels.csv (clip_id,start_s,end_s,walking): print precision/recall "
                        "per threshold", Path, after=_calibrate)

STAGE = Stage("filter", "clip", run, upstream="rectify", args=_args, settings=FilterConfig, summary=summary,
              outputs="clips/<clip_id>/filter.json, scores/<scorer>.json",
              help="Keep the windows of egocentric forward walking (motion check, optional Qwen2-VL scorer).",
              environment=_environment, model_backed=_uses_model, options=(CALIBRATE,))
