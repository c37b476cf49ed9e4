"""A clip's training rows: label frames, context images, depth, tracks, people and labels.

``build_rows`` decodes the clip once, in order. For each label frame (chosen at ``shard.stride_s``
where the whole context, N frames 1 / rate_hz apart, and enough future for the sub-goal draw lie
inside a trajectory segment) the row gets the JPEG pair, the N-1 earlier left views, N stereo
depth maps, point tracks over the context, people detections, the positions, waypoints,
sub-goal and arrival, and its scenario tags: the columns of ``schema.COLUMNS``, via ``make_row``.
"""

from __future__ import annotations

import math
import time
from collections import deque

import cv2
import numpy as np

from ..clips import RectifiedClip
from ..filters.decision import FilterDecision
from ..workspace import ClipFiles
from . import depth as depthmod
from .labels import Trajectory, choose_label_frames, estimate_up, make_label, row_seed
from .people import make_detector, people_tags
from .schema import SCENARIOS, make_row
from .tracks import grid, track_back


class RowsError(ValueError):
    """The clip's files disagree (a trajectory time that is no frame, a video shorter than its frame list)."""


def future_steps_needed(cfg) -> int:
    """Label steps of future a row needs: its waypoints, and every outcome of the sub-goal draw."""
    return max(cfg.horizon, cfg.min_future_steps())


def _jpeg(rgb: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


class Timer:
    """Seconds spent per part of the work (reported by the stage and the benchmark)."""

    def __init__(self):
        self.s: dict[str, float] = {}

    def add(self, key: str, t0: float) -> None:
        self.s[key] = self.s.get(key, 0.0) + time.perf_counter() - t0


def build_rows(clip: RectifiedClip, clip_id: str, video_id: str, segments: list[tuple[np.ndarray, np.ndarray]],
               cfg, decision: FilterDecision | None = None, timer: Timer | None = None,
               rig: dict | None = None) -> list[dict]:
    """The rows of one clip from its trajectory ``segments`` [(timestamps, poses)], in time order.
    ``rig``: the odometry's refined rig (``<clip_id>.rig.json``): when refined, the depth maps'
    disparities are corrected by the right lens's rotation, as the trajectory was.
    ``cfg``: the shard stage's settings (``stages.shard.ShardConfig``: it is the arrival rule and
    the depth settings too); ``decision``: the filter's, for the scorer's crossing answers."""
    timer = timer or Timer()
    step = 1.0 / cfg.rate_hz
    stride = cfg.stride_s or step
    need = future_steps_needed(cfg)
    cal, fr = clip.calib, clip.frames
    fx, fy, cx, cy = cal["K"]
    W, H = cal["width"], cal["height"]
    ftimes = np.asarray(fr["timestamp_s"], float)
    findex = fr["frame_index"]
    offset = None
    if rig and rig.get("status") == "refined":
        from ..odometry.rig import disparity_offset

        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        offset = disparity_offset(K, np.radians([rig["pitch_deg"], rig["yaw_deg"], rig["roll_deg"]]), W, H)

    def clip_pos(t: float) -> int:
        i = int(np.argmin(np.abs(ftimes - t)))
        if abs(ftimes[i] - t) > 1e-4:
            raise RowsError(f"trajectory time {t:.6f} s is no frame of {clip.root / ClipFiles.FRAMES}")
        return i

    # plan: label frames and their context, as positions in the clip's frame list
    plans = []  # (segment number, Trajectory, up, clip pos of current, clip pos of context frames)
    for si, (t, poses) in enumerate(segments, start=1):
        if len(t) < 2:
            continue
        traj = Trajectory(t, poses)
        up = estimate_up(traj, cfg.up, step)
        for cur, ctx in choose_label_frames(t, traj.start, traj.end, cfg.context, step, stride, need):
            plans.append((si, traj, up, clip_pos(t[cur]), [clip_pos(t[j]) for j in ctx]))
    if not plans:
        return []
    plans.sort(key=lambda p: p[3])
    context_at = {c for p in plans for c in p[4]}
    first_needed = min(min(p[4]) for p in plans)
    last_needed = max(p[3] for p in plans)
    detector = make_detector(cfg.people)
    query = grid(W, H, *cfg.track_grid)
    # a window of gray frames for the tracks, and per context frame its JPEG and depth PNG
    window: deque = deque()
    window_len = max(p[3] - min(p[4]) for p in plans) + 1
    jpeg_at: dict[int, bytes] = {}
    depth_at: dict[int, bytes] = {}
    dw, dh = cfg.depth_width, max(1, round(H * cfg.depth_width / W))
    rows: list[dict] = []
    todo = deque(plans)
    t0 = time.perf_counter()
    for pos, (_, _, left, right) in enumerate(clip.pairs()):
        timer.add("decode", t0)
        if pos > last_needed:
            break
        if pos < first_needed:
            t0 = time.perf_counter()
            continue
        gray = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)
        window.append((pos, gray))
        while len(window) > window_len:
            window.popleft()
        if pos in context_at:
            t1 = time.perf_counter()
            jpeg_at[pos] = _jpeg(left, cfg.jpeg_quality)
            timer.add("jpeg", t1)
            if cfg.depth:
                t1 = time.perf_counter()
                d = depthmod.stereo_depth(gray, cv2.cvtColor(right, cv2.COLOR_RGB2GRAY), fx, cal["baseline_m"], cfg,
                                          disparity_offset=offset)
                depth_at[pos] = depthmod.encode_png_mm(depthmod.reduce(d, dw))
                timer.add("depth", t1)
        while todo and todo[0][3] == pos:
            si, traj, up, cur, ctx = todo.popleft()
            t1 = time.perf_counter()
            right_jpeg = _jpeg(right, cfg.jpeg_quality)
            timer.add("jpeg", t1)
            t1 = time.perf_counter()
            boxes = detector(left)
            timer.add("people", t1)
            t1 = time.perf_counter()
            if cfg.tracks:
                frames = [g for p, g in window if p >= ctx[0]]
                first = pos - len(frames) + 1
                txy, tvis = track_back(frames, query, [c - first for c in ctx])
            else:
                txy, tvis = np.zeros((0, 2), np.float32), np.zeros(0, bool)
            timer.add("tracks", t1)
            t = float(ftimes[cur])
            lab = make_label(traj, up, t, ftimes[ctx], step, cfg.horizon, cfg, row_seed(cfg.seed, clip_id, findex[cur]),
                             cfg.turn_deg, cfg.detour_deg)
            crossing = decision.crossing_prob(t) if decision is not None else float("nan")
            tags = lab.tags + people_tags(boxes, W, H, cfg.people.crowd_min, cfg.people.proximity_area_px)
            if not math.isnan(crossing) and crossing >= 0.5:
                tags.append("crossing")
            tags = [s for s in SCENARIOS if s in tags] or ["other"]
            areas = boxes[:, 2] * boxes[:, 3] if len(boxes) else np.zeros(1)
            rows.append(make_row(
                clip_id=clip_id, video_id=video_id, frame_index=int(findex[cur]), timestamp_s=t,
                left_jpeg=jpeg_at[cur], right_jpeg=right_jpeg,
                intrinsics=[float(fx), float(fy), float(cx), float(cy)], baseline_m=float(cal["baseline_m"]),
                pose=lab.pose.ravel().tolist(),
                past_xy=lab.past_xy.ravel().tolist(), future_xy=lab.future_xy.ravel().tolist(),
                target_xy=lab.target_xy.tolist(), arrived=lab.arrived, scenarios=tags,
                segment=si, context_frame_index=[int(findex[c]) for c in ctx],
                context_timestamp_s=[float(ftimes[c]) for c in ctx],
                context_jpeg=[jpeg_at[c] for c in ctx[:-1]],
                depth_png=[depth_at[c] for c in ctx] if cfg.depth else [],
                depth_size=[dw, dh] if cfg.depth else [],
                tracks_xy=txy.ravel().tolist(), tracks_vis=tvis.ravel().tolist(),
                target_step=lab.target_step, people=int(len(boxes)),
                people_max_area_px=float(areas.max()), crossing_prob=crossing, up=up.tolist()))
        for k in [k for k in jpeg_at if todo and k < todo[0][4][0]]:  # older than the next row's context
            jpeg_at.pop(k)
            depth_at.pop(k, None)
        t0 = time.perf_counter()
    if todo:
        raise RowsError(f"{clip.video}: the video ended before frame {todo[0][3]} (of {len(ftimes)} in frames.json)")
    return rows
