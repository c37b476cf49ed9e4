"""Waypoint labels from a metric trajectory: ground plane, context and future positions,
sub-goals with arrival labels, and the trajectory's scenario tags (turn, detour).

Conventions (CONTRACT.md "Shard rows"): every ``*_xy`` is in the current frame's ground
plane, x to the right, y forward, metres. The plane is gravity-aligned: 'up' is estimated
per trajectory segment by ``estimate_up`` (see there). Forward is the current camera's
optical axis projected onto that plane; right = forward x up.

Positions are interpolated from the trajectory at the exact label times (linear in
translation, slerp in rotation): a waypoint 1 s ahead is the position 1.000 s ahead, never
that of the nearest video frame.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ..config import setting


class Trajectory:
    """Camera-to-world poses (N, 4, 4) at increasing timestamps (N,), interpolated in between."""

    def __init__(self, t: np.ndarray, poses: np.ndarray):
        t = np.asarray(t, float)
        poses = np.asarray(poses, float)
        if len(t) < 2 or np.any(np.diff(t) <= 0):
            raise ValueError("a trajectory needs at least 2 poses at strictly increasing times")
        self.t, self.poses = t, poses
        self._slerp = Slerp(t, Rotation.from_matrix(poses[:, :3, :3]))

    @property
    def start(self) -> float:
        return float(self.t[0])

    @property
    def end(self) -> float:
        return float(self.t[-1])

    def position(self, times: np.ndarray) -> np.ndarray:
        """(K, 3) positions at ``times`` (inside [start, end], to 1e-6 s)."""
        times = np.atleast_1d(np.asarray(times, float))
        if times.min() < self.start - 1e-6 or times.max() > self.end + 1e-6:
            raise ValueError(f"times {times.min():.3f}..{times.max():.3f} s outside the trajectory "
                             f"{self.start:.3f}..{self.end:.3f} s")
        times = np.clip(times, self.start, self.end)
        return np.stack([np.interp(times, self.t, self.poses[:, i, 3]) for i in range(3)], axis=1)

    def pose(self, time: float) -> np.ndarray:
        T = np.eye(4)
        time = float(np.clip(time, self.start, self.end))
        T[:3, :3] = self._slerp([time]).as_matrix()[0]
        T[:3, 3] = self.position([time])[0]
        return T


def estimate_up(traj: Trajectory, method: str = "auto", step_s: float = 1.0) -> np.ndarray:
    """Gravity 'up' (unit, world frame) of one trajectory segment.

    ``camera``: minus the camera's mean down axis (OpenCV +y) over the segment. A head-worn
    camera is level on average in roll, but often pitched (looking at the ground ahead).
    ``auto`` (default): the camera estimate with its component along the main walking
    direction removed: people walk horizontally, so the dominant motion is perpendicular to
    gravity, which cancels a constant camera pitch. (On a slope this gives the slope's
    normal in the walking direction.) With too little motion (< 0.2 m/s) ``auto`` is ``camera``.
    """
    down = traj.poses[:, :3, 1].mean(axis=0)
    up = -down / max(np.linalg.norm(down), 1e-9)
    if method == "camera":
        return up
    if method != "auto":
        raise ValueError(f"unknown up method {method!r} (auto, camera)")
    ts = np.arange(traj.start, traj.end + 1e-9, step_s)
    if len(ts) < 2:
        return up
    d = np.diff(traj.position(ts), axis=0)
    w, v = np.linalg.eigh(d.T @ d / len(d))
    if math.sqrt(max(w[-1], 0.0)) < 0.2 * step_s:
        return up
    e1 = v[:, -1]
    up = up - (up @ e1) * e1
    return up / np.linalg.norm(up)


def ground_frame(pose: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(2, 3) rows: the right and forward unit vectors of the ground plane at camera ``pose``."""
    fwd = pose[:3, 2] - (pose[:3, 2] @ up) * up
    if np.linalg.norm(fwd) < 1e-6:  # looking straight down or up: take the camera's -y
        fwd = -pose[:3, 1] - (-pose[:3, 1] @ up) * up
    fwd = fwd / np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    return np.stack([right, fwd])


def to_ground(points: np.ndarray, pose: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(K, 3) world points -> (K, 2) x right, y forward of the camera at ``pose``, metres."""
    return (np.asarray(points, float) - pose[:3, 3]) @ ground_frame(pose, up).T


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Unsigned angle between 2-D vectors, degrees (0 when either is zero)."""
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    if na < 1e-9 or nb < 1e-9:
        return 0.0
    return math.degrees(math.acos(float(np.clip(np.dot(a, b) / (na * nb), -1.0, 1.0))))


@dataclass
class ArrivalRule:
    """How sub-goals are drawn and labelled (see ``draw_target``); ``[shard]`` holds these keys
    (ShardConfig extends this class)."""

    arrival: str = setting("time", choices=("time", "distance"), what="arrival rule")  # time: the reference code; distance: the paper's text
    arrived_prob: float = setting(0.3, at_least=0, at_most=1)  # time rule: share of arrived samples
    arrived_steps: list[int] = setting(factory=lambda: [6, 11], at_least=1, pair=True)  # time rule: an arrived target lies this many steps ahead
    far_steps: list[int] = setting(factory=lambda: [11, 50], at_least=1, pair=True)  # time rule: a not-arrived one this many (capped by the data)
    arrive_radius_m: float = setting(5.0, above=0)  # distance rule: arrived when a true waypoint of the next ``arrive_within`` comes this close
    arrive_within: int = setting(5, at_least=1)  # distance rule: how many steps ahead arrive_radius_m is looked for
    target_steps: list[int] = setting(factory=lambda: [1, 50], at_least=1, pair=True)  # distance rule: the target's step ahead, uniform

    def min_future_steps(self) -> int:
        """Future label steps a row needs so that every outcome of the draw is possible."""
        if self.arrival == "time":
            return max(self.arrived_steps[1], self.far_steps[0])
        return max(self.arrive_within, self.target_steps[0])

    def max_future_steps(self) -> int:
        return self.far_steps[1] if self.arrival == "time" else max(self.target_steps[1], self.arrive_within)


def draw_target(rule: ArrivalRule, future: np.ndarray, rng: np.random.Generator) -> tuple[int, bool]:
    """(step ahead, arrived) of the sub-goal, given the (S, 2) ground-plane future positions
    at steps 1..S. Time rule (CityWalker's code): with probability ``arrived_prob`` the target
    is 6-11 steps ahead and 'arrived', else 11..min(50, S) steps and not. Distance rule (the
    paper's text): the target is uniform in ``target_steps`` and 'arrived' when one of the next
    ``within`` true waypoints lies within ``radius_m`` of it."""
    S = len(future)
    if rule.arrival == "time":
        if rng.random() < rule.arrived_prob:
            return int(rng.integers(rule.arrived_steps[0], rule.arrived_steps[1] + 1)), True
        return int(rng.integers(rule.far_steps[0], min(rule.far_steps[1], S) + 1)), False
    if rule.arrival == "distance":
        k = int(rng.integers(rule.target_steps[0], min(rule.target_steps[1], S) + 1))
        target = future[k - 1]
        near = np.linalg.norm(future[: rule.arrive_within] - target, axis=1).min()
        return k, bool(near <= rule.arrive_radius_m)
    raise ValueError(f"unknown arrival rule {rule.arrival!r} (time, distance)")


def trajectory_tags(future_xy: np.ndarray, target_xy: np.ndarray, horizon: int, turn_deg: float = 20.0,
                    detour_deg: float = 45.0, min_dist_m: float = 1.0) -> list[str]:
    """'turn': the H-th waypoint more than ``turn_deg`` off the current heading (+y);
    'detour': more than ``detour_deg`` between the H-th waypoint and the target. A walker who
    stays within ``min_dist_m`` has no direction: neither tag (as MAOE leaves such rows out)."""
    last = np.asarray(future_xy, float).reshape(-1, 2)[horizon - 1]
    tags = []
    if np.linalg.norm(last) >= min_dist_m:
        if angle_deg(last, np.array([0.0, 1.0])) > turn_deg:
            tags.append("turn")
        if np.linalg.norm(target_xy) >= min_dist_m and angle_deg(last, target_xy) > detour_deg:
            tags.append("detour")
    return tags


@dataclass
class Label:
    """One row's geometry; times on the source clock."""

    time: float
    pose: np.ndarray  # (4, 4) the current camera, world frame of the segment
    past_times: np.ndarray  # (N,) the context frames' times, oldest first (the last is ``time``)
    past_xy: np.ndarray  # (N, 2)
    future_xy: np.ndarray  # (H, 2) at time + k * step, k = 1..H
    target_step: int
    target_xy: np.ndarray  # (2,)
    arrived: bool
    tags: list[str]


def make_label(traj: Trajectory, up: np.ndarray, time: float, past_times: np.ndarray, step_s: float, horizon: int,
               rule: ArrivalRule, rng: np.random.Generator, turn_deg: float = 20.0, detour_deg: float = 45.0) -> Label:
    """The label of the frame at ``time`` (a trajectory sample), with context frames at
    ``past_times``. The future is read as far as the rule may need and the data allows."""
    pose = traj.pose(time)
    avail = int(math.floor((traj.end - time) / step_s + 1e-6))
    steps = min(avail, rule.max_future_steps())
    if steps < max(horizon, rule.min_future_steps()):
        raise ValueError(f"{time:.3f} s: {avail} future steps left, the labels need "
                         f"{max(horizon, rule.min_future_steps())}")
    future = to_ground(traj.position(time + step_s * np.arange(1, steps + 1)), pose, up)
    past = to_ground(traj.position(past_times), pose, up)
    k, arrived = draw_target(rule, future, rng)
    target = future[k - 1]
    tags = trajectory_tags(future, target, horizon, turn_deg, detour_deg)
    return Label(time, pose, np.asarray(past_times, float), past, future[:horizon], k, target, arrived, tags)


def row_seed(seed: int, clip_id: str, frame_index: int) -> np.random.Generator:
    """A generator that depends only on (seed, clip, frame): rows are reproducible whatever
    the order or the machine they are built on."""
    h = hashlib.sha256(f"{seed}:{clip_id}:{frame_index}".encode()).digest()
    return np.random.default_rng(int.from_bytes(h[:8], "little"))


def choose_label_frames(times: np.ndarray, start: float, end: float, context: int, step_s: float, stride_s: float,
                        future_steps: int) -> list[tuple[int, list[int]]]:
    """Label frames among the frame ``times`` of a segment [start, end]: (index of the
    current frame, indices of its N context frames oldest first). Context frames are the
    frames nearest to t - k * step (they must lie within half a frame interval of it); a
    row needs its whole context and ``future_steps`` steps of future inside the segment.
    Rows are at least ``stride_s`` apart."""
    times = np.asarray(times, float)
    dt = float(np.median(np.diff(times))) if len(times) > 1 else step_s
    out: list[tuple[int, list[int]]] = []
    last = -np.inf
    for i, t in enumerate(times):
        if t - (context - 1) * step_s < start - 1e-6 or t + future_steps * step_s > end + 1e-6:
            continue
        if t < last + stride_s - 1e-6:
            continue
        ctx = []
        for k in range(context - 1, 0, -1):
            j = int(np.argmin(np.abs(times - (t - k * step_s))))
            if abs(times[j] - (t - k * step_s)) > 0.5 * dt + 1e-6:
                break
            ctx.append(j)
        else:
            out.append((i, ctx + [i]))
            last = t
    return out
