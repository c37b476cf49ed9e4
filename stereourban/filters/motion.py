"""The cheap motion check: is the camera walking forward? From rectified stereo frames alone.

For frame pairs ``pair_dt_s`` apart, features of the first left view are triangulated with
the stereo pair (metric: the baseline is known) and tracked into the second left view; PnP
with RANSAC gives the camera's motion between them (movers are RANSAC outliers). Per pair:
speed (m/s), the forward share of the translation (its component along the first view's
optical axis over its length) and the turn rate (deg/s). Walking forward: about 1-1.5 m/s,
forward share near 1. Standing or looking around: near-zero speed. Turning in place: turn
rate without speed. Per window the medians decide (thresholds in ``filter.motion_*``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..config import setting
from ..video.image import match_brightness, track_lk


@dataclass
class MotionFilterConfig:
    """The cheap motion check (``[filter.motion]``). Changing only thresholds re-decides from cache."""

    rate_hz: float = setting(2.0, above=0)  # frame pairs per second; a pair spans 1 / rate_hz seconds
    min_speed_mps: float = 0.5  # median walking speed of a window
    min_forward: float = 0.5  # median share of the motion along the view direction
    min_tracked: float = setting(0.5, at_least=0, at_most=1)  # share of frame pairs that must track


@dataclass(frozen=True)
class PairMotion:
    t0: float
    t1: float
    speed_mps: float | None  # None when the pair could not be tracked
    forward: float | None
    turn_dps: float | None
    inliers: int


def pair_motion(l0: np.ndarray, r0: np.ndarray, l1: np.ndarray, K: np.ndarray, baseline_m: float, dt: float,
                t0: float = 0.0, max_depth_m: float = 30.0) -> PairMotion:
    """Camera motion between two rectified stereo frames (grayscale) ``dt`` seconds apart."""
    fx, cx, cy = K[0, 0], K[0, 2], K[1, 2]
    h, w = l0.shape
    mask = np.zeros_like(l0)
    mask[int(0.05 * h):int(0.95 * h), int(0.05 * w):int(0.95 * w)] = 255
    pts = cv2.goodFeaturesToTrack(l0, maxCorners=500, qualityLevel=0.005, minDistance=8, mask=mask)
    none = PairMotion(t0, t0 + dt, None, None, None, 0)
    if pts is None or len(pts) < 20:
        return none
    pts = pts.astype(np.float32)
    pr, ok_s = track_lk(l0, match_brightness(r0, l0), pts)
    p0 = pts.reshape(-1, 2)
    disp = p0[:, 0] - pr[:, 0]
    ok_s &= (np.abs(p0[:, 1] - pr[:, 1]) < 1.0) & (disp > fx * baseline_m / max_depth_m)
    p1, ok_t = track_lk(l0, l1, pts)
    ok = ok_s & ok_t
    if ok.sum() < 12:
        return none
    z = fx * baseline_m / disp[ok]
    X = np.stack([(p0[ok, 0] - cx) * z / fx, (p0[ok, 1] - cy) * z / K[1, 1], z], axis=1)
    found, rvec, tvec, inl = cv2.solvePnPRansac(X.astype(np.float64), p1[ok].astype(np.float64), K, None,
                                                reprojectionError=1.5, iterationsCount=200, confidence=0.999,
                                                flags=cv2.SOLVEPNP_ITERATIVE)
    if not found or inl is None or len(inl) < 10:
        return none
    R, _ = cv2.Rodrigues(rvec)
    move = -R.T @ tvec.ravel()  # second camera's centre in the first camera's frame
    dist = float(np.linalg.norm(move))
    forward = float(move[2] / dist) if dist > 1e-6 else 0.0
    angle = math.degrees(float(np.linalg.norm(rvec)))
    return PairMotion(t0, t0 + dt, dist / dt, forward, angle / dt, int(len(inl)))


def window_summary(pairs: list[PairMotion]) -> dict:
    valid = [p for p in pairs if p.speed_mps is not None]
    out = {"pairs": len(pairs), "tracked": len(valid),
           "tracked_share": round(len(valid) / len(pairs), 3) if pairs else 0.0}
    if valid:
        out["speed_mps"] = round(float(np.median([p.speed_mps for p in valid])), 3)
        out["forward"] = round(float(np.median([p.forward for p in valid])), 3)
        out["turn_dps"] = round(float(np.median([p.turn_dps for p in valid])), 2)
    return out


def decide(summary: dict, min_speed: float, min_forward: float, min_tracked: float) -> tuple[bool, str]:
    """(keep, reason) for one window's motion summary."""
    if summary.get("tracked_share", 0.0) < min_tracked or "speed_mps" not in summary:
        return False, f"motion unknown: only {100 * summary.get('tracked_share', 0):.0f}% of frame pairs tracked"
    v, f, turn = summary["speed_mps"], summary["forward"], summary["turn_dps"]
    if v < min_speed:
        what = "standing, looking around or turning in place" if turn > 10 else "standing still"
        return False, f"{what}: median speed {v:.2f} m/s < {min_speed:g} m/s (turning {turn:.0f} deg/s)"
    if f < min_forward:
        return False, f"not walking forward: forward share {f:.2f} < {min_forward:g} at {v:.2f} m/s"
    return True, f"walking forward at {v:.2f} m/s (forward share {f:.2f})"
