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
from pathlib import Path
from typing import Any

import numpy as np

from ..clips import RectifiedClip
from ..config import ConfigError, PipelineConfig
from ..executor import Filtered, Outcome, Stage, StageContext, Task
from ..filters import motion
from ..ledger import DONE, Entry, Ledger
from ..manifest import Source
from ..workspace import Workspace, atomic_write_json, read_json

SCORERS = ("motion", "qwen2vl")
QWEN_PROMPT_VERSION = 1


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


def _tasks(sources: list[Source], ws: Workspace, ledger: Ledger) -> list[Task]:
    wanted = {s.video_id: s for s in sources}
    out = []
    for e in ledger.entries("rectify"):
        if e.kind == "clip" and e.status == DONE and e.video_id in wanted:
            info = ws.info_path(e.video_id)
            meta = read_json(info) if info.is_file() else {}
            src = wanted[e.video_id]
            out.append(Task(e.item, e.video_id, "clip", {
                "title": src.title or meta.get("title", ""),
                "caption": src.caption or (meta.get("description") or "").strip()[:500]}))
    return out


def _complete(task: Task, ws: Workspace, entry: Entry) -> bool:
    return (ws.clip_dir(task.item) / "filter.json").is_file()


def _uses_model(cfg: PipelineConfig) -> bool:
    return "qwen2vl" in cfg.filter.scorers


def _check(cfg: PipelineConfig) -> None:
    unknown = [s for s in cfg.filter.scorers if s not in SCORERS]
    if unknown:
        raise ConfigError(f"filter.scorers: unknown scorer(s) {', '.join(unknown)} (choose from {', '.join(SCORERS)})")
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
    scores_dir = clip.root / "scores"
    recs = [{"start_s": a, "end_s": b, "keep": True, "reason": "", "scores": {}} for a, b in windows]

    # what has to be decoded: motion pairs (if not cached) and qwen frames (decided after motion)
    mkey = {"rate_hz": cfg.motion.rate_hz, "version": 1}
    mcache = _cache(scores_dir / "motion.json", mkey) if "motion" in cfg.scorers else None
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
    qcache = (_cache(scores_dir / "qwen2vl.json", qkey) or {"key": qkey, "windows": {}}) if "qwen2vl" in cfg.scorers else None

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
            atomic_write_json(scores_dir / "motion.json", mcache)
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
                atomic_write_json(scores_dir / "qwen2vl.json", qcache)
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
    atomic_write_json(clip.root / "filter.json", decision)
    if not spans:
        refused = [r["reason"] for r in recs if not r["keep"]]
        why = refused[0] if refused else f"kept windows form no span of {cfg.min_span_s:g} s"
        raise Filtered(f"no walking span kept ({figures['windows_kept']}/{len(recs)} windows): {why}", figures)
    return Outcome(figures=figures)


STAGE = Stage("filter", "clip", _tasks, run, _complete,
              help="Keep the windows of egocentric forward walking (motion check, optional Qwen2-VL scorer).",
              check=_check, model_backed=_uses_model)
