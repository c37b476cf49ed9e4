"""Baselines that need no training, evaluated by the same code as the policy.

Both predict arrival by the paper's distance idea: 'arrived' when the sub-goal lies within
the distance the walker covers in the next H steps at the recent speed.
"""

from __future__ import annotations

import numpy as np


def recent_step(past: np.ndarray) -> np.ndarray:
    """(S, N, 2) context positions -> (S,) mean distance per label step over the context."""
    return np.linalg.norm(np.diff(past, axis=1), axis=-1).mean(axis=1)


def _arrival(target: np.ndarray, step: np.ndarray, horizon: int) -> np.ndarray:
    return (np.linalg.norm(target, axis=-1) <= step * horizon).astype(np.float32)


def constant_velocity(past: np.ndarray, target: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Keep the last step's velocity: waypoint k = k * (p[-1] - p[-2])."""
    v = past[:, -1] - past[:, -2]  # (S, 2)
    k = np.arange(1, horizon + 1)[None, :, None]
    return k * v[:, None], _arrival(target, recent_step(past), horizon)


def straight_to_goal(past: np.ndarray, target: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Walk straight at the sub-goal at the recent speed, stopping on it."""
    step = recent_step(past)
    dist = np.linalg.norm(target, axis=-1)
    unit = target / np.maximum(dist, 1e-9)[:, None]
    k = np.arange(1, horizon + 1)[None, :]
    along = np.minimum(k * step[:, None], dist[:, None])  # (S, H)
    return along[..., None] * unit[:, None], _arrival(target, step, horizon)


BASELINES = {"constant-velocity": constant_velocity, "straight-to-goal": straight_to_goal}
