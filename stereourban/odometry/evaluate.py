"""Trajectory accuracy against ground truth with evo (the PyPI package), in TUM format.

ATE RMSE with SE(3) alignment (no scale fitting: the scale must already be right, and its
error stays visible), the same with Sim(3) for reference and the Sim(3) scale factor, and
RPE per metre of travel. Timestamps are associated exactly (both sides are on the source
clock). A top-view PNG per trajectory shows it over the ground truth.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np


def _load(path: Path):
    from evo.tools import file_interface

    return file_interface.read_tum_trajectory_file(str(path))


def evaluate_tum(est_path: Path, gt_path: Path, plot: Path | None = None) -> dict[str, Any]:
    from evo.core import metrics, sync
    from evo.core.units import Unit

    ref, est = sync.associate_trajectories(_load(gt_path), _load(est_path), max_diff=0.005)
    length = float(ref.path_length)
    se3 = copy.deepcopy(est)
    se3.align(ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, se3))
    sim3 = copy.deepcopy(est)
    r, t, scale = sim3.align(ref, correct_scale=True)
    ape_s = metrics.APE(metrics.PoseRelation.translation_part)
    ape_s.process_data((ref, sim3))
    out = {"estimate": str(est_path), "ground_truth": str(gt_path), "poses": int(ref.num_poses),
           "path_length_m": round(length, 4),
           "ate_se3_rmse_m": float(ape.get_statistic(metrics.StatisticsType.rmse)),
           "ate_sim3_rmse_m": float(ape_s.get_statistic(metrics.StatisticsType.rmse)),
           "sim3_scale": float(scale), "scale_error_pct": abs(float(scale) - 1.0) * 100}
    out["ate_se3_pct_of_length"] = 100 * out["ate_se3_rmse_m"] / max(length, 1e-9)
    if length > 1.5:
        from evo.core.filters import FilterException

        rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=1.0, delta_unit=Unit.meters, all_pairs=True)
        try:
            rpe.process_data((ref, se3))
            out["rpe_m_per_m"] = float(rpe.get_statistic(metrics.StatisticsType.rmse))
        except FilterException:  # too few poses a metre apart
            pass
    if plot is not None:
        _plot(ref, se3, plot, out)
    return out


def _plot(ref, est, path: Path, figs: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..workspace import atomic_path

    g, e = ref.positions_xyz, est.positions_xyz
    # top view in the ground truth's horizontal plane (the synthetic world is z-up)
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(g[:, 0], g[:, 1], "k-", lw=2, label="ground truth")
    ax.plot(e[:, 0], e[:, 1], "r--", lw=1.5, label="estimate (SE(3)-aligned)")
    ax.plot(g[0, 0], g[0, 1], "go", label="start")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{Path(figs['estimate']).name}: ATE {figs['ate_se3_rmse_m'] * 100:.1f} cm "
                 f"({figs['ate_se3_pct_of_length']:.2f}% of {figs['path_length_m']:.1f} m), scale {figs['sim3_scale']:.4f}",
                 fontsize=9)
    ax.legend()
    ax.grid(alpha=0.3)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


def find_ground_truth(gt_dir: Path, video_id: str, clip_id: str) -> Path | None:
    """GT for a clip: DIR/<video_id>.gt/left.tum (the synthetic source's), DIR/<clip_id>.tum or DIR/<video_id>.tum."""
    for p in (gt_dir / f"{video_id}.gt" / "left.tum", gt_dir / f"{clip_id}.tum", gt_dir / f"{video_id}.tum"):
        if p.is_file():
            return p
    return None


def summary(rows: list[dict]) -> dict[str, float]:
    if not rows:
        return {}
    return {k: float(np.mean([r[k] for r in rows if k in r])) for k in
            ("ate_se3_pct_of_length", "scale_error_pct", "ate_se3_rmse_m", "rpe_m_per_m") if any(k in r for r in rows)}


def evaluate_workspace(ws, gt_dir: Path) -> dict[str, Any]:
    """Every done clip's trajectories of workspace ``ws`` against the ground truth in ``gt_dir``
    (with a plot beside each); the report is also written to ``W/odometry/eval.json``."""
    from ..ledger import DONE, Ledger
    from ..workspace import atomic_write_json

    rows, missing = [], []
    with Ledger(ws.ledger_path) as led:
        clips = [(e.item, e.video_id) for e in led.entries("odometry") if e.status == DONE]
    for clip_id, video_id in clips:
        ref = find_ground_truth(gt_dir, video_id, clip_id)
        if ref is None:
            missing.append(clip_id)
            continue
        for est in ws.trajectories(clip_id):
            rows.append(evaluate_tum(est, ref, plot=est.with_suffix(".eval.png")))
    report = {"trajectories": rows, "mean": summary(rows), "without_ground_truth": missing}
    atomic_write_json(ws.odometry_eval_path(), report)
    return report


def report_lines(report: dict[str, Any]) -> list[str]:
    """One line per trajectory, for people."""
    return [f"{Path(r['estimate']).name}: ATE {100 * r['ate_se3_rmse_m']:.2f} cm = "
            f"{r['ate_se3_pct_of_length']:.3f}% of {r['path_length_m']:.2f} m (SE3), "
            f"scale error {r['scale_error_pct']:.3f}%, RPE {100 * r.get('rpe_m_per_m', float('nan')):.2f} cm/m"
            for r in report["trajectories"]]
