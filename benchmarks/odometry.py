"""Odometry benchmark: stereo VO speed (frames/s without and with decoding) and accuracy
(evo ATE / scale / RPE against the renderer's ground truth), with and without the windowed BA,
and the pycolmap fallback beside it.

Clips: the sample's walk and crowd, plus four more renders of the same presets with other
seeds (``data/bench/vo``, made once: about ten minutes), because one clip's scale error moves
by a few tenths of a percent with any small change: a mean over six says more than any one."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np


def accuracy_of(times, poses_wc, gt_tum: Path) -> dict:
    """evo's figures (``evaluate_tum``) of a trajectory held in memory."""
    from stereourban.geometry.poses import write_tum
    from stereourban.odometry.evaluate import evaluate_tum

    with tempfile.TemporaryDirectory() as d:
        est = Path(d) / "est.tum"
        write_tum(est, np.asarray(times), poses_wc)
        return evaluate_tum(est, gt_tum)


def bench_clip(clip_dir: Path, gt_tum: Path, colmap: bool = True) -> list[dict]:
    from stereourban.clips import RectifiedClip
    from stereourban.stages.odometry import OdometryConfig
    from stereourban.geometry.poses import write_tum
    from stereourban.odometry.evaluate import evaluate_tum
    from stereourban.odometry.stereo_vo import StereoVO

    clip = RectifiedClip(clip_dir)
    cal = clip.calib
    fx, fy, cx, cy = cal["K"]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    t0 = time.perf_counter()
    frames = list(clip.pairs(gray=True))
    decode = time.perf_counter() - t0
    out = []
    for ba in (False, True):
        vo = StereoVO(K, cal["baseline_m"], OdometryConfig(bundle_adjustment=ba))
        t0 = time.perf_counter()
        ts = []
        for _, t, left, right in frames:
            if not vo.process(left, right).ok:
                break
            ts.append(t)
        wall = time.perf_counter() - t0
        acc = accuracy_of(ts, vo.poses_wc(), gt_tum)
        out.append({"clip": clip_dir.name, "bundle_adjustment": ba, "frames": len(ts),
                    "vo_fps": round(len(ts) / wall, 1), "with_decode_fps": round(len(ts) / (wall + decode), 1),
                    "ate_pct_of_length": round(acc["ate_se3_pct_of_length"], 3), "ate_m": round(acc["ate_se3_rmse_m"], 4),
                    "scale_error_pct": round(acc["scale_error_pct"], 3), "rpe_m_per_m": round(acc.get("rpe_m_per_m", np.nan), 4),
                    "path_length_m": acc["path_length_m"]})
    if not colmap:
        return out
    # the pycolmap fallback on the same clip: the whole reconstruction (decode, SIFT, matching, mapping)
    from stereourban.odometry.colmap_sfm import ColmapSettings, reconstruct

    t0 = time.perf_counter()
    segs, figs = reconstruct(clip, [[0.0, 1e9]], ColmapSettings())
    wall = time.perf_counter() - t0
    row = {"clip": clip_dir.name, "method": "colmap", "frames": figs.get("frames"), "registered": figs.get("registered"),
           "segments": len(segs), "seconds": round(wall, 1), "fps": round(figs.get("frames", 0) / wall, 2),
           "steps_s": {k: figs[k] for k in ("decode_s", "extract_s", "match_s", "map_s") if k in figs}}
    if segs:
        best = max(segs, key=lambda s: len(s["t"]))
        with tempfile.TemporaryDirectory() as d:
            est = Path(d) / "est.tum"
            write_tum(est, best["t"], best["poses"])
            acc = evaluate_tum(est, gt_tum)
        row.update({"ate_pct_of_length": round(acc["ate_se3_pct_of_length"], 3),
                    "scale_error_pct": round(acc["scale_error_pct"], 3), "path_length_m": acc["path_length_m"]})
    out.append(row)
    return out


EXTRA = {"walk-11": dict(preset="walk", seed=11), "crowd-12": dict(preset="crowd", seed=12, eye_height=1080),
         "walk-13": dict(preset="walk", seed=13), "crowd-14": dict(preset="crowd", seed=14)}


def extra_clips(root: Path = Path("data/bench/vo")) -> list[tuple[Path, Path]]:
    """Render and rectify (through the rectify stage's own function, misalignment estimated)
    the extra clips that are missing; (clip folder, ground truth) of each."""
    from benchmarks.rectify import rectify_first_clip
    from stereourban.clips import RectifiedClip
    from stereourban.synth.video import SynthConfig, render_video
    from stereourban.workspace import atomic_dir

    out = []
    for vid, kw in EXTRA.items():
        mp4 = root / f"{vid}.mp4"
        if not mp4.is_file():
            render_video(SynthConfig(seconds=12.0, **kw), root, vid, jobs=2, progress=False)
        clip = root / "clips" / f"{vid}-c000"
        if not RectifiedClip(clip).exists():
            with atomic_dir(clip) as tmp:
                rectify_first_clip(str(mp4), tmp, 60.0)
        out.append((clip, root / f"{vid}.gt" / "left.tum"))
    return out


def bench(ws_root: Path = Path("data/sample"), gt_dir: Path = Path("data/sample-source"), extra: bool = True) -> dict:
    from stereourban.clips import RectifiedClip

    clips = [(ws_root / "clips" / f"{v}-c000", gt_dir / f"{v}.gt" / "left.tum") for v in ("walk-01", "crowd-01")]
    clips = [(c, g) for c, g in clips if RectifiedClip(c).exists() and g.is_file()]
    if extra:
        clips += extra_clips()
    rows = []
    for i, (clip, gt) in enumerate(clips):
        rows += bench_clip(clip, gt, colmap=i < 2)  # the fallback (90 s a clip) on the sample's two
    summary = {}
    for ba in (False, True):
        sel = [r for r in rows if r.get("bundle_adjustment") is ba]
        if sel:
            summary[f"ba_{'on' if ba else 'off'}"] = {
                "clips": len(sel), **{f"mean_{k}": round(float(np.mean([r[k] for r in sel])), 3)
                                      for k in ("ate_pct_of_length", "scale_error_pct", "rpe_m_per_m", "vo_fps")},
                "max_scale_error_pct": round(float(max(r["scale_error_pct"] for r in sel)), 3),
                "max_ate_pct_of_length": round(float(max(r["ate_pct_of_length"] for r in sel)), 3)}
    return {"clips": rows, "summary": summary}
