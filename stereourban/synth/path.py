"""Head-mounted camera motion of a walker: a planar path with straight parts and turns, walking
speed with small variations, head bob and sway at step frequency, yaw jitter and glances.

Returns left-eye camera-to-world poses (OpenCV camera axes, world z up) per frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

STEP_HZ = 1.9  # steps per second of a walking adult
DETOUR_HALF_M = 3.0  # a sidestep eases out and back over this many metres each side of the obstacle


@dataclass(frozen=True)
class PathPlan:
    """Where the walker goes: start, first straight, a right turn of ``turn_radius``, then straight;
    on the way, sidesteps around obstacles and stops (waiting at a kerb)."""

    start: tuple[float, float]
    first_straight_m: float
    turn_deg: float  # + = right (towards +x from a northward heading)
    turn_radius_m: float
    standing: bool = False  # stand on the spot and look around instead
    detours: tuple[tuple[float, float], ...] = ()  # (arc length m, offset m to the right): an obstacle passed
    pauses: tuple[tuple[float, float], ...] = ()  # (start s, duration s): the walker stands still


def detour_offset(plan: PathPlan, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lateral offset (m, + right) of the walker at arc length ``s`` and its derivative d/ds:
    a raised-cosine sidestep around each obstacle."""
    d, dd = np.zeros_like(s), np.zeros_like(s)
    L = DETOUR_HALF_M
    for sc, off in plan.detours:
        u = (s - sc) / L
        inside = np.abs(u) < 1
        d += np.where(inside, off * 0.5 * (1 + np.cos(math.pi * u)), 0.0)
        dd += np.where(inside, -off * 0.5 * math.pi / L * np.sin(math.pi * u), 0.0)
    return d, dd


def pace(plan: PathPlan, t: np.ndarray, ease_s: float = 0.7) -> np.ndarray:
    """0..1 walking pace over time: 1 walking, 0 during each pause, eased in and out."""
    m = np.ones_like(t)
    for t0, dur in plan.pauses:
        a = np.clip((t - (t0 - ease_s)) / ease_s, 0, 1)  # slowing down
        b = np.clip(((t0 + dur + ease_s) - t) / ease_s, 0, 1)  # starting again
        m = np.minimum(m, 1 - np.minimum(0.5 - 0.5 * np.cos(math.pi * a), 0.5 - 0.5 * np.cos(math.pi * b)))
    return m


def _smooth_noise(rng: np.random.Generator, t: np.ndarray, amp: float, f_lo: float, f_hi: float, n: int = 5) -> np.ndarray:
    """Band-limited noise: a few sines with random frequency and phase, RMS ~ amp."""
    out = np.zeros_like(t)
    for _ in range(n):
        f = rng.uniform(f_lo, f_hi)
        out += np.sin(2 * math.pi * f * t + rng.uniform(0, 2 * math.pi))
    return out * amp * math.sqrt(2.0 / n)


def centreline(plan: PathPlan, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arc length s -> x, y, heading (radians clockwise from north)."""
    x0, y0 = plan.start
    s1 = plan.first_straight_m
    r = plan.turn_radius_m
    phi = math.radians(plan.turn_deg)
    s2 = s1 + abs(phi) * r
    x, y, psi = np.empty_like(s), np.empty_like(s), np.empty_like(s)
    a = s <= s1
    x[a], y[a], psi[a] = x0, y0 + s[a], 0.0
    b = (s > s1) & (s <= s2)
    sign = 1.0 if phi >= 0 else -1.0
    ang = (s[b] - s1) / r  # turned so far
    cx = x0 + sign * r
    x[b] = cx - sign * r * np.cos(ang)
    y[b] = y0 + s1 + r * np.sin(ang)
    psi[b] = sign * ang
    c = s > s2
    xe = cx - sign * r * math.cos(abs(phi))
    ye = y0 + s1 + r * math.sin(abs(phi))
    x[c] = xe + (s[c] - s2) * math.sin(phi)
    y[c] = ye + (s[c] - s2) * math.cos(phi)
    psi[c] = phi
    return x, y, psi


def heading_rotation(psi: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """Camera-to-world rotation for heading ``psi`` (clockwise from north), pitch (+ up), roll."""
    c, s = math.cos(psi), math.sin(psi)
    base = np.array([[c, 0.0, s], [-s, 0.0, c], [0.0, -1.0, 0.0]])  # columns: right, down, forward
    cp, sp = math.cos(pitch), math.sin(pitch)
    rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    cr, sr = math.cos(roll), math.sin(roll)
    rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return base @ rx @ rz


def camera_poses(plan: PathPlan, times: np.ndarray, speed: float, height: float, seed: int,
                 span: tuple[float, float] | None = None) -> np.ndarray:
    """(N, 4, 4) left-eye camera-to-world poses at ``times``. ``span`` = (first, last) frame time
    of the video when ``times`` is a finer grid around it (sub-frame poses of a rolling shutter
    or an exposure): the walk starts and its glances fall as they do on the frames' own grid."""
    rng = np.random.default_rng(seed + 7919)
    t = np.asarray(times, float)
    t0, t1 = span if span is not None else ((t[0], t[-1]) if len(t) else (0.0, 0.0))
    if plan.standing:
        x = np.full_like(t, plan.start[0]) + _smooth_noise(rng, t, 0.012, 0.05, 0.4)
        y = np.full_like(t, plan.start[1]) + _smooth_noise(rng, t, 0.012, 0.05, 0.4)
        z = height + _smooth_noise(rng, t, 0.006, 0.1, 0.6)
        yaw = np.radians(55.0) * np.sin(2 * math.pi * 0.11 * t + rng.uniform(0, 6)) + _smooth_noise(rng, t, math.radians(4), 0.2, 0.8)
        pitch = np.radians(6.0) * np.sin(2 * math.pi * 0.07 * t) + _smooth_noise(rng, t, math.radians(1.5), 0.2, 1.0)
        roll = _smooth_noise(rng, t, math.radians(0.8), 0.1, 0.6)
        psi = yaw
    else:
        # speed varies a little; arc length is its integral
        m = pace(plan, t)
        v = speed * (1.0 + 0.05 * np.sin(2 * math.pi * 0.17 * t + rng.uniform(0, 6))) * m

        def integral(f: np.ndarray) -> np.ndarray:
            out = np.concatenate([[0.0], np.cumsum(0.5 * (f[1:] + f[:-1]) * np.diff(t))]) if len(t) > 1 else np.zeros_like(t)
            return out - np.interp(t0, t, out) if span is not None else out  # 0 at the first frame

        s = integral(v)
        x, y, psi = centreline(plan, s)
        off, doff = detour_offset(plan, s)
        # the step cycle advances only while walking: a standing walker does not bob
        step = 2 * math.pi * STEP_HZ * (integral(m) if plan.pauses else t)
        right = np.stack([np.cos(psi), -np.sin(psi)], axis=1)
        sway = 0.022 * np.sin(step / 2 + 0.3) * m  # lateral, one cycle per two steps
        x = x + right[:, 0] * (sway + off)
        y = y + right[:, 1] * (sway + off)
        psi = psi + np.arctan(doff)  # facing along the sidestep
        z = height + 0.022 * np.cos(step) * m + _smooth_noise(rng, t, 0.004, 0.2, 1.0)  # vertical bob per step
        glance = np.zeros_like(t)
        for tc in rng.uniform(t0, t1, size=max(1, int((t1 - t0) / 8))) if len(t) > 1 else []:
            glance += math.radians(rng.uniform(-14, 14)) * np.exp(-0.5 * ((t - tc) / 0.6) ** 2)
        psi = psi + _smooth_noise(rng, t, math.radians(1.2), 0.1, 0.8) + glance
        pitch = math.radians(-4.0) + math.radians(0.6) * np.sin(step + 0.8) + _smooth_noise(rng, t, math.radians(0.7), 0.1, 0.7)
        roll = math.radians(0.8) * np.sin(step / 2) + _smooth_noise(rng, t, math.radians(0.4), 0.1, 0.7)
    poses = np.tile(np.eye(4), (len(t), 1, 1))
    for i in range(len(t)):
        poses[i, :3, :3] = heading_rotation(float(psi[i]), float(pitch[i]), float(roll[i]))
        poses[i, :3, 3] = (x[i], y[i], z[i])
    return poses


def path_length_m(plan: PathPlan, seconds: float, speed: float) -> float:
    return 0.0 if plan.standing else seconds * speed
