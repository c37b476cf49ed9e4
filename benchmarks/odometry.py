"""Odometry benchmark: stereo VO speed (frames/s without and with decoding) and accuracy
(evo ATE / scale / RPE against the renderer's ground truth), with and without the windowed BA."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np


def bench_clip(clip_dir: Path, gt_tum: Path) -> list[dict]:
    from stereourban.clips import RectifiedClip
    from stereourban.config import OdometryConfig
    from stereourban.geometry.poses import write_tum
    from stereourban.odometry.evaluate import evaluate_tum
    from stereourban.odometry.stereo_vo import StereoVO
    from stereourban.stages.odometry import vo_settings

    clip = RectifiedClip(clip_dir)
    cal = clip.calib
    fx, fy, cx, cy = cal["K"]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    t0 = time.perf_counter()
    frames = list(clip.pairs(gray=True))
    decode = time.perf_counter() - t0
    out = []
    for ba in (False, True):
        vo = StereoVO(K, cal["baseline_m"], vo_settings(OdometryConfig(bundle_adjustment=ba)))
        t0 = time.perf_counter()
        ts = []
        for _, t, left, right in frames:
            if not vo.process(left, right).ok:
                break
            ts.append(t)
        wall = time.perf_counter() - t0
        with tempfile.TemporaryDirectory() as d:
            est = Path(d) / "est.tum"
            write_tum(est, np.array(ts), vo.poses_wc())
            acc = evaluate_tum(est, gt_tum)
        out.append({"clip": clip_dir.name, "bundle_adjustment": ba, "frames": len(ts),
                    "vo_fps": round(len(ts) / wall, 1), "with_decode_fps": round(len(ts) / (wall + decode), 1),
                    "ate_pct_of_length": round(acc["ate_se3_pct_of_length"], 3), "ate_m": round(acc["ate_se3_rmse_m"], 4),
                    "scale_error_pct": round(acc["scale_error_pct"], 3), "rpe_m_per_m": round(acc.get("rpe_m_per_m", np.nan), 4),
                    "path_length_m": acc["path_length_m"]})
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


def bench(ws_root: Path = Path("data/sample"), gt_dir: Path = Path("data/sample-source")) -> list[dict]:
    rows = []
    for vid in ("walk-01", "crowd-01"):
        clip = ws_root / "clips" / f"{vid}-c000"
        gt = gt_dir / f"{vid}.gt" / "left.tum"
        if (clip / "rectified.mp4").is_file() and gt.is_file():
            rows += bench_clip(clip, gt)
    return rows
