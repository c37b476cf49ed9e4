"""Stage 5, odometry: metric trajectories of the filter's kept spans from the rectified pairs.

Each kept span is tracked by the stereo VO (odometry/stereo_vo.py). A segment ends where
tracking is lost, or at a black or frozen frame (no data: motion is never invented across
it); tracking restarts in a new world frame at the next good frame. Segments shorter than
``min_segment_s`` are dropped with the reason. When stereo-vo keeps no segment of a clip
(``odometry.fallback = "colmap"``), or when ``odometry.method = "colmap"``, the clip is
reconstructed by pycolmap with the stereo rig instead (odometry/colmap_sfm.py); the ledger's
``method`` figure says which one made the trajectory, and ``fallback_from`` why.

Outputs (contract): ``W/odometry/<clip_id>.tum`` when the clip was tracked throughout as one
segment, else ``<clip_id>.1.tum``, ``<clip_id>.2.tum``, ... each in its own world frame (its
first left camera): camera-to-world, OpenCV axes, metres, source-clock timestamps. Beside
them ``<clip_id>.quality.csv``: per frame the segment, tracked features, PnP inliers, inlier
ratio, median reprojection error (px), keyframe flag, and why a segment ended or a frame was
skipped (``blurred: ...``: too blurred to track; the segment goes on without its pose).

A rolling shutter is modelled with ``odometry.rolling_shutter_ms`` (the readout; each feature
seen at its row's time, the rows' times from calib.json's ``row_time`` grid), or estimated per
clip with ``estimate_rolling_shutter`` (the ledger's ``rolling_shutter`` figure).
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from ..clips import RectifiedClip
from ..config import setting
from ..filters.decision import FilterDecision
from ..geometry.poses import write_tum
from ..odometry.colmap_sfm import ColmapSettings
from ..odometry.quality import quality_text
from ..odometry.rig import combine, rotation_fields
from ..odometry.readout import estimate_readout
from ..odometry.rolling_shutter import grid_row_time
from ..odometry.stereo_vo import StereoVO, VOSettings
from ..workspace import atomic_write_text
from .base import Filtered, Outcome, Stage, StageContext, Task, show

METHODS = ("stereo-vo", "colmap")


@dataclass
class OdometryConfig(VOSettings):
    """Metric trajectories of the kept spans: the stage's own settings, and (inherited) the stereo
    VO's, all in ``[odometry]``; the pycolmap method's in ``[odometry.colmap]``."""

    # stereo-vo (OpenCV) or colmap (pycolmap SfM with the stereo rig)
    method: str = setting("stereo-vo", choices=METHODS, what="odometry method")
    # when stereo-vo keeps no segment of a clip: colmap, or none
    fallback: str = setting("colmap", choices=("colmap", "none"), what="fallback")
    min_segment_s: float = setting(10.0, at_least=0)  # shorter tracked segments are dropped (the label horizon)
    black_max_mean: float = 8.0  # a left view darker than this (mean, 8-bit) is no data: the segment ends
    frozen_max_diff: float = 0.3  # mean |difference| to the previous frame below this: frozen video, ends
    # estimate the rolling shutter's readout from each clip (its first kept seconds tracked with
    # 0-50 ms candidates) and use it instead of rolling_shutter_ms; the figures report it
    estimate_rolling_shutter: bool = False
    estimate_frames: int = setting(60, at_least=10)  # frames the estimate tracks (6 s at the 10 Hz default)
    # the rig's self-calibration (odometry/rig.py): each tracked segment's bundle adjustment with
    # the right lens's residual rotation as an unknown; its labels come from the refined rig
    self_calibrate: bool = True
    rig_prior_deg: float = setting(0.01, above=0)  # prior standard deviation of each angle around the rectify fit
    # the yaw counts as told by the walk when its posterior standard deviation is below this share of the prior's
    rig_refined_ratio: float = setting(0.5, above=0, at_most=1)
    # the stated standard deviations are the covariance's times this: the residuals' noise model
    # may understate correlated errors (tracking, compression). 1: on make bench ONLY=selfcal's clean
    # beds the 2-sigma covered every clip's scale error
    rig_sigma_inflation: float = setting(1.0, at_least=1)
    # points in the adjustment, the longest tracks first: a 12 s clip has 3,300-4,800, a 48 s one
    # 20,000 (8,000 left its scale sigma at 0.083 % instead of 0.064 %, at about the same time)
    rig_max_points: int = setting(40000, at_least=100)
    # points created with a smaller disparity stay out (the VO's own cut biases disparities near it)
    rig_min_disparity_px: float = setting(3.0, above=0)
    rig_min_path_m: float = setting(2.0, at_least=0)  # a segment that walked less keeps the rectify fit
    # a point leaves the fit when its squared errors together are less likely than this under the
    # residuals' noise (a chi-square test; 0: off): a track that slid along its surface keeps each
    # error under the 3 px cut and pulls the yaw (on the 48 s selfcal beds, half of the worst yaw
    # error; benchmarks/README.md, "Tracks that slide")
    rig_point_reject: float = setting(1e-3, at_least=0, at_most=0.5)
    colmap: ColmapSettings = field(default_factory=ColmapSettings)


def rig_settings(cfg: OdometryConfig) -> dict:
    """``StereoVO.self_calibrate``'s arguments from the stage's settings."""
    return dict(prior_deg=cfg.rig_prior_deg, refined_ratio=cfg.rig_refined_ratio,
                sigma_inflation=cfg.rig_sigma_inflation, max_points=cfg.rig_max_points,
                min_disparity_px=cfg.rig_min_disparity_px, min_path_m=cfg.rig_min_path_m,
                point_reject=cfg.rig_point_reject)


def _in_span(spans: list[list[float]]):
    return lambda t: next((k for k, (a, b) in enumerate(spans) if a - 1e-6 <= t < b), None)


def camera_of(cal: dict):
    """(K, row_time) of a clip's calibration; row_time None (the equirect eye's) for clips
    rectified before calib.json had its ``row_time`` grid."""
    fx, fy, cx, cy = cal["K"]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    return K, grid_row_time(cal["row_time"]) if "row_time" in cal else None


def readout_of(clip: RectifiedClip, spans: list[list[float]], cfg: OdometryConfig) -> dict:
    """``estimate_readout`` on the clip's first ``estimate_frames`` frames inside a kept span."""
    cal = clip.calib
    K, row_time = camera_of(cal)
    span_of, frames = _in_span(spans), []
    for _, t, left, right in clip.pairs(gray=True):
        if span_of(t) is not None:
            frames.append((t, left, right))
            if len(frames) >= cfg.estimate_frames:
                break
    return estimate_readout(frames, K, cal["baseline_m"], cfg, row_time)


def track_clip(clip: RectifiedClip, spans: list[list[float]], cfg: OdometryConfig) -> tuple[list[dict], list[dict]]:
    """Segments (timestamps, poses, end reason; ``rig``: the self-calibration's record) and
    per-frame quality rows for the kept spans. Each segment long enough to keep is
    self-calibrated (``self_calibrate``) once it has ended, before its poses are taken."""
    cal = clip.calib
    K, row_time = camera_of(cal)
    segments: list[dict] = []
    quality: list[dict] = []
    vo, times, prev = None, [], None

    def close(reason: str) -> None:
        nonlocal vo, times
        if vo is not None and times:
            seg = {"t": np.array(times), "end": reason}
            if cfg.self_calibrate and _long_enough(seg, cfg):
                fit = vo.self_calibrate(**rig_settings(cfg))
                seg["rig"], seg["rig_fit"] = fit.record(), fit
            seg["poses"] = vo.poses_wc()[: len(times)]
            segments.append(seg)
        vo, times = None, []

    span_of = _in_span(spans)
    current_span = None
    for _, t, left, right in clip.pairs(gray=True):
        k = span_of(t)
        if k is None:
            if vo is not None:
                close(f"end of kept span at {t:.2f} s")
            prev = left
            continue
        if k != current_span:
            close(f"end of kept span at {t:.2f} s")
            current_span = k
        mean = float(left.mean())
        frozen = prev is not None and float(np.mean(np.abs(left.astype(np.int16) - prev.astype(np.int16)))) < cfg.frozen_max_diff
        prev = left
        if mean < cfg.black_max_mean or frozen:
            why = f"{'black' if mean < cfg.black_max_mean else 'frozen'} frame at {t:.2f} s"
            close(why)
            quality.append({"timestamp_s": t, "segment": 0, "tracked": 0, "inliers": 0, "inlier_ratio": 0.0,
                            "reproj_px": float("nan"), "keyframe": 0, "event": why})
            continue
        if vo is None:
            vo = StereoVO(K, cal["baseline_m"], cfg, row_time=row_time)
        res = vo.process(left, right, t)
        if res.skipped:  # too blurred to track: no pose for this frame, the segment goes on
            quality.append({"timestamp_s": t, "segment": len(segments) + 1, "tracked": 0, "inliers": 0,
                            "inlier_ratio": 0.0, "reproj_px": float("nan"), "keyframe": 0, "event": res.reason})
            continue
        if not res.ok:
            close(f"{res.reason} at {t:.2f} s")
            quality.append({"timestamp_s": t, "segment": 0, "tracked": res.tracked, "inliers": res.inliers,
                            "inlier_ratio": 0.0, "reproj_px": float("nan"), "keyframe": 0, "event": res.reason})
            continue
        times.append(t)
        quality.append({"timestamp_s": t, "segment": len(segments) + 1, "tracked": res.tracked, "inliers": res.inliers,
                        "inlier_ratio": round(res.inliers / max(res.tracked, 1), 4), "reproj_px": round(res.reproj_px, 4),
                        "keyframe": int(res.keyframe), "event": ""})
    close("end of clip")
    return segments, quality


def _long_enough(segment: dict, cfg) -> bool:
    return segment["t"][-1] - segment["t"][0] >= cfg.min_segment_s - 1e-6


def _unrefined(why: str) -> dict:
    """rig.json of a clip no self-calibration ran on: rectify's fit stands, of unknown certainty."""
    return {"status": "kept", "why": why, "yaw_deg": 0.0, "pitch_deg": 0.0, "roll_deg": 0.0,
            "yaw_sigma_deg": None, "scale_sigma_pct": None, "segments": []}


def rig_record(segments: list[dict], cfg: OdometryConfig) -> dict:
    """The clip's rig (``W/odometry/<clip_id>.rig.json``): the inverse-variance mean of its kept
    segments' refined rotations (each segment's labels come from its own), the largest of their
    scale uncertainties, and each segment's record."""
    fits = [s["rig_fit"] for s in segments if "rig_fit" in s]
    if not fits:
        return _unrefined("self-calibration off (odometry.self_calibrate)" if not cfg.self_calibrate
                          else "no segment to calibrate")
    sig = [float(f.scale_sigma_pct) for f in fits]
    return {"status": "refined" if any(f.status == "refined" for f in fits) else "kept",
            "why": "; ".join(f.why for f in fits), **rotation_fields(*combine(fits)),
            # unknown (None) when a segment's fit could not state it: that segment's labels are unrated
            "scale_sigma_pct": round(max(sig), 4) if all(np.isfinite(sig)) else None,
            "segments": [f.record() for f in fits]}


def _describe(segments: list[dict]) -> list[str]:
    return [f"{s['t'][0]:.2f}-{s['t'][-1]:.2f} s ({s['end']})" for s in segments]


def colmap_clip(clip: RectifiedClip, spans: list[list[float]], cfg: OdometryConfig, work) -> tuple[list[dict], list[dict], dict]:
    """The pycolmap method: segments, quality rows (one per reconstructed frame), figures."""
    from ..odometry.colmap_sfm import reconstruct

    segments, figs = reconstruct(clip, spans, cfg.colmap, work)
    quality = [{"timestamp_s": float(t), "segment": k, "tracked": 0, "inliers": 0, "inlier_ratio": 0.0,
                "reproj_px": figs.get("reprojection_px", float("nan")), "keyframe": 1, "event": "colmap"}
               for k, s in enumerate(segments, start=1) for t in s["t"]]
    return segments, quality, figs


def run(task: Task, ctx: StageContext) -> Outcome:
    ws, cfg = ctx.workspace, ctx.config.odometry
    clip = RectifiedClip(ws.clip_dir(task.item))
    spans = FilterDecision.load(ws.filter_result(task.item)).spans
    d = ws.odometry_dir()
    d.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    method, extra = cfg.method, {}
    if method == "stereo-vo" and cfg.estimate_rolling_shutter:
        extra["rolling_shutter"] = readout_of(clip, spans, cfg)
        cfg = dataclasses.replace(cfg, rolling_shutter_ms=extra["rolling_shutter"]["rolling_shutter_ms"])
    if method == "stereo-vo":
        segments, quality = track_clip(clip, spans, cfg)
        if cfg.fallback == "colmap" and not any(_long_enough(s, cfg) for s in segments):
            # stereo-vo kept nothing of this clip: reconstruct it with pycolmap instead
            why = "; ".join(_describe(segments)) or "nothing tracked"
            method, extra = "colmap", dict(extra, fallback_from=f"stereo-vo: {why[:300]}")
    if method == "colmap":
        segments, quality, extra["colmap"] = colmap_clip(clip, spans, cfg, d)
    seconds = time.perf_counter() - t0
    kept = [s for s in segments if _long_enough(s, cfg)]
    dropped = _describe([s for s in segments if not _long_enough(s, cfg)])
    old = set(ws.trajectories(task.item))
    paths = [ws.trajectory(task.item)] if len(kept) == 1 and len(segments) == 1 else \
        [ws.trajectory(task.item, i + 1) for i in range(len(kept))]
    for path, seg in zip(paths, kept):
        write_tum(path, seg["t"], seg["poses"])
    for p in old - set(paths):
        p.unlink()  # stale segments of an earlier run
    atomic_write_text(ws.quality_path(task.item), quality_text(quality))
    rig = rig_record(kept, cfg) if method == "stereo-vo" else _unrefined(f"made by {method}")
    atomic_write_text(ws.rig_path(task.item), json.dumps(rig, indent=1) + "\n")
    lengths = [float(np.linalg.norm(np.diff(s["poses"][:, :3, 3], axis=0), axis=1).sum()) for s in kept]
    ok_rows = [q for q in quality if q["segment"]]
    figures = {"method": method, **extra, "rolling_shutter_ms": cfg.rolling_shutter_ms,
               "skipped_blurred": sum(1 for q in quality if q["event"].startswith("blurred")),
               "segments": len(kept), "frames": sum(len(s["t"]) for s in kept), "length_m": round(sum(lengths), 3),
               "rig": rig["status"], "yaw_deg": rig["yaw_deg"], "yaw_sigma_deg": rig["yaw_sigma_deg"],
               "scale_sigma_pct": rig["scale_sigma_pct"],
               "rig_seconds": round(sum(s["rig_fit"].seconds for s in kept if "rig_fit" in s), 3),
               "dropped": dropped, "ends": [s["end"] for s in segments], "fps": round(len(ok_rows) / max(seconds, 1e-6), 1),
               "median_inliers": float(np.median([q["inliers"] for q in ok_rows])) if ok_rows else 0.0,
               "median_reproj_px": float(np.nanmedian([q["reproj_px"] for q in ok_rows])) if ok_rows else None}
    if not kept:
        tried = f"{extra['fallback_from']}; colmap fallback: " if "fallback_from" in extra else ""
        raise Filtered(f"no tracked segment of {cfg.min_segment_s:g} s: {tried}" + ("; ".join(dropped) or "nothing tracked"),
                       figures)
    return Outcome(figures=figures, outputs=[*paths, ws.quality_path(task.item), ws.rig_path(task.item)])


STAGE = Stage("odometry", "clip", run, upstream="filter", settings=OdometryConfig,
              outputs="odometry/<clip_id>[.k].tum, <clip_id>.quality.csv, <clip_id>.rig.json",
              help="Metric trajectories of the kept spans by stereo visual odometry, pycolmap as the fallback (TUM files).",
              summary=partial(show, ("segments", "length_m", "scale_sigma_pct")))
