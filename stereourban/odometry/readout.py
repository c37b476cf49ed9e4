"""A clip's rolling-shutter readout from its own footage (``odometry.estimate_rolling_shutter``)."""

from __future__ import annotations

import numpy as np

from .stereo_vo import StereoVO, VOSettings

READOUT_CANDIDATES_MS = (0.0, 10.0, 20.0, 30.0, 40.0, 50.0)


def estimate_readout(frames: list, K: np.ndarray, baseline_m: float, settings: VOSettings, row_time=None,
                     candidates_ms: tuple[float, ...] = READOUT_CANDIDATES_MS, min_gain: float = 0.03) -> dict:
    """The sensor's readout from the footage: ``frames`` [(t, left, right), ...] (a few seconds
    with some turning) tracked once per candidate readout; the readout whose model leaves the
    smallest mean PnP reprojection error wins, refined by a parabola through its neighbours. A
    readout must beat the global shutter's error by ``min_gain`` (3 %) to count: a straight walk
    barely shows a rolling shutter (it is the turning that skews rows), and noise alone moves the
    curve by 1-2 %. Returns the estimate (ms; 0 where no readout counts), the gain and each
    candidate's error (px)."""
    from dataclasses import replace

    errors = []
    for ms in candidates_ms:
        vo = StereoVO(K, baseline_m, replace(settings, rolling_shutter_ms=float(ms), rig_observe_s=0.0), row_time=row_time)
        e = []
        for t, left, right in frames:
            res = vo.process(left, right, t)
            if res.ok and len(vo.kf_of_frame) > 1:
                e.append(res.reproj_px)
            elif not res.ok and not res.skipped:
                break
        errors.append(float(np.mean(e)) if len(e) >= 5 else float("inf"))
    k = int(np.argmin(errors))
    est = float(candidates_ms[k])
    if 0 < k < len(errors) - 1 and np.isfinite(errors[k - 1]) and np.isfinite(errors[k + 1]):
        a, b, c = errors[k - 1], errors[k], errors[k + 1]
        curve = a - 2 * b + c
        if curve > 0:
            step = (candidates_ms[k + 1] - candidates_ms[k - 1]) / 2
            est += step * 0.5 * (a - c) / curve
    gain = 1 - errors[k] / errors[0] if candidates_ms[0] == 0 and np.isfinite(errors[0]) else float("nan")
    evidence = not (gain < min_gain)  # nan (no global-shutter run to compare with): take the minimum
    return {"rolling_shutter_ms": round(max(est, 0.0), 1) if evidence else 0.0, "frames": len(frames),
            "gain_over_global_shutter_pct": round(100 * gain, 2),
            "evidence": "the model's error falls with this readout" if evidence else
            f"none: the best readout ({est:.0f} ms) lowers the error by {100 * gain:.1f} % only (< {100 * min_gain:g} %)",
            "reproj_px_by_candidate_ms": {f"{m:g}": round(e, 4) for m, e in zip(candidates_ms, errors)}}
