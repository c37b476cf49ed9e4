"""Stage 3, rectify: cut each probed video into clips and write rectified pinhole stereo pairs.

Per clip (default 60 s, within the manifest's start_s/end_s):

A rehydrated workspace (``stereourban rehydrate``) takes its clips (spans, sampled frames) and
each clip's lens rotation from the release (rehydrate passes them) instead of planning and fitting them.

1. Misalignment: decode a few of the clip's keyframes, each alone (cheap: no full decode),
   match the eyes by sub-pixel Lucas-Kanade, fit the right lens's rotation to the epipolar
   geometry (``geometry/rectify.py``). More frames are seek-decoded if the clip has few keyframes.
2. Maps: one remap table per eye and plane, straight from the source eye to the pinhole view.
3. One sequential decode of the clip; the frames nearest the sample times (default 10 Hz)
   are handed to a second thread that remaps them from their YUV planes and encodes them
   (bounded queue: memory stays flat; the decoder never waits for them).
   Frame numbers come from presentation timestamps, so a dropped frame never shifts time.
4. Residual vertical disparity of matched features on rectified pairs; above the threshold
   the clip fails with the figures.

Outputs: ``W/clips/<clip_id>/`` as documented in ``clips.py``; ``--preview`` adds
``preview.png`` (pair with horizontal epipolar lines) and ``anaglyph.png``.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..config import setting
from ..geometry.camera import Pinhole
from ..geometry.rectify import (build_map, source_coords, estimate_misalignment, match_eyes, required_fov_deg, vertical_residual,
                                view_fits)
from ..ledger import DONE, FAILED
from ..manifest import Source
from ..video.decode import UndecodableData, as_yuv420p, frames_reporting_errors, gray_eyes, plane, spread_keyframes
from ..video.eyes import eye_models
from ..workspace import ClipFiles, atomic_dir, atomic_write_json, read_json
from .base import Filtered, ItemFailed, Outcome, Stage, StageContext, StageOption, Task, show, source_args

DEFAULT_BASELINE_M = 0.063
ESTIMATE_PX = 1024  # eyes are matched at most this large for the misalignment fit


@dataclass
class RectifyConfig:
    """Clips and rectified pinhole views."""

    clip_s: float = setting(60.0, above=0)  # clip length
    min_clip_s: float = setting(10.0, above=0)  # a shorter remainder joins the previous clip; a shorter video is dropped
    rate_hz: float = setting(10.0, above=0)  # frames sampled per second for odometry (source frames nearest these times)
    width: int = setting(640, at_least=16)  # rectified view size, pixels
    height: int = setting(480, at_least=16)  # (see width)
    hfov_deg: float = setting(90.0, above=0, at_most=170)  # horizontal field of view of the pinhole views; square pixels, centred
    # rectified pairs: h264 (x264, rectified.mp4) or ffvhuff (lossless, fastest, rectified.avi)
    codec: str = setting("h264", choices=tuple(ClipFiles.VIDEOS), what="codec")
    crf: int = setting(12, at_least=0, at_most=51)  # h264 only: x264 quality (lower = better; 12 is near-lossless luma: PSNR ~50 dB)
    preset: str = "ultrafast"  # h264 only: x264 preset (encoding must not slow the stage below the decode floor)
    estimate_misalignment: bool = True  # fit the right lens's rotation per clip (else assume none)
    estimate_frames: int = setting(8, at_least=1)  # at most this many keyframes feed the fit (2 already give ~0.005 deg)
    estimate_points: int = setting(600, at_least=8)  # features matched per estimation frame
    min_estimate_frames: int = setting(6, at_least=1)  # seek-decode more frames when the clip has fewer keyframes
    residual_frames: int = setting(10, at_least=1)  # rectified pairs checked for residual vertical disparity
    max_residual_dy_px: float = setting(1.0, above=0)  # p90 of |dy| above this fails the clip
    max_missing_frac: float = setting(0.1, at_least=0, at_most=1)  # more sampled frames missing than this fails the clip
    preview: bool = False  # write preview.png (epipolar lines) and anaglyph.png per clip


@dataclass(frozen=True)
class ClipPlan:
    clip_id: str
    start_s: float
    end_s: float
    frame_index: list[int]


def plan_clips(video_id: str, duration_s: float, fps: float, clip_s: float, min_clip_s: float, rate_hz: float,
               start_s: float | None = None, end_s: float | None = None) -> tuple[list[ClipPlan], list[str]]:
    """Clips of ``clip_s`` seconds over [start_s, end_s); a remainder shorter than ``min_clip_s``
    joins the previous clip. Returns the plans and notes on what was left out."""
    a = max(0.0, start_s or 0.0)
    b = min(duration_s, end_s if end_s is not None else duration_s)
    notes = []
    if end_s is not None and end_s > duration_s + 1e-6:
        notes.append(f"end_s {end_s} is past the end of the video ({duration_s:.2f} s)")
    if b - a < min_clip_s:
        return [], notes + [f"span {a:.2f}-{b:.2f} s is shorter than rectify.min_clip_s ({min_clip_s} s)"]
    edges = list(np.arange(a, b, clip_s)) + [b]
    if len(edges) > 2 and edges[-1] - edges[-2] < min_clip_s:
        edges.pop(-2)
    n_frames = int(math.floor(duration_s * fps + 1e-6))
    plans = []
    for k, (s, e) in enumerate(zip(edges[:-1], edges[1:])):
        times = np.arange(s, e - 1e-9, 1.0 / rate_hz)
        idx = sorted({min(int(round(t * fps)), n_frames - 1) for t in times})
        plans.append(ClipPlan(f"{video_id}-c{k:03d}", float(s), float(e), idx))
    return plans, notes


def _preview(clip_dir, left: np.ndarray, right: np.ndarray) -> None:
    pair = np.concatenate([left, right], axis=1).copy()
    for y in range(20, pair.shape[0], 40):
        cv2.line(pair, (0, y), (pair.shape[1] - 1, y), (0, 255, 0), 1)
    cv2.imwrite(str(clip_dir / ClipFiles.PREVIEW), cv2.cvtColor(pair, cv2.COLOR_RGB2BGR))
    gl, gr = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (left, right))
    anaglyph = np.stack([gl, gr, gr], axis=-1)  # red = left, cyan = right
    cv2.imwrite(str(clip_dir / ClipFiles.ANAGLYPH), cv2.cvtColor(anaglyph, cv2.COLOR_RGB2BGR))


def clip_writer(out_dir, cfg, width: int, height: int):
    """The encoder of ``rectify.codec`` (one thread: the decoder keeps the cores busy)."""
    from ..video.io import H264Writer, VideoWriter

    name = Path(out_dir) / ClipFiles.VIDEOS[cfg.codec]
    if cfg.codec == "h264":
        return H264Writer(name, width, height, cfg.rate_hz, crf=cfg.crf, preset=cfg.preset, threads=1)
    # plane prediction: the smallest files of ffvhuff's modes here and the fastest decode
    return VideoWriter(name, width, height, cfg.rate_hz, "ffvhuff", {"pred": "plane", "threads": "1"}, "avi")


def _estimate(media: str, plan: ClipPlan, cfg, eyes) -> tuple[np.ndarray, dict]:
    """The right lens's rotation and its figures, matched on eyes of at most ESTIMATE_PX (sub-pixel
    LK there is still far finer than the 0.05 degrees we need; big eyes would cost seconds a frame).
    ``eyes``: [(model, rect)] of the left and right eye."""
    if not cfg.estimate_misalignment:
        return np.eye(3), {"euler_xyz_deg": [0.0, 0.0, 0.0], "estimated": False}
    (left, lrect), (right, rrect) = eyes
    scale = min(1.0, ESTIMATE_PX / max(lrect[2], lrect[3], rrect[2], rrect[3]))
    small_l, small_r = (left.scaled(scale), right.scaled(scale)) if scale < 1.0 else (left, right)

    def rays(f) -> tuple[np.ndarray, np.ndarray]:
        gl, gr = gray_eyes(f, (lrect, rrect))
        if scale < 1.0:
            gl = cv2.resize(gl, (small_l.width, small_l.height), interpolation=cv2.INTER_AREA)
            gr = cv2.resize(gr, (small_r.width, small_r.height), interpolation=cv2.INTER_AREA)
        if gl.shape != gr.shape:  # two meshes: the eyes' rectangles may differ a little
            gr = cv2.resize(gr, (gl.shape[1], gl.shape[0]), interpolation=cv2.INTER_AREA)
            pl, pr = match_eyes(gl, gr, max_points=cfg.estimate_points)
            pr = (pr + 0.5) * [small_r.width / gl.shape[1], small_r.height / gl.shape[0]] - 0.5
        else:
            pl, pr = match_eyes(gl, gr, max_points=cfg.estimate_points)
        dl, dr = small_l.rays_at(pl), small_r.rays_at(pr)
        ok = np.isfinite(dl).all(axis=1) & np.isfinite(dr).all(axis=1)  # outside an image circle / mesh
        return dl[ok], dr[ok]

    # frames match on two threads (OpenCV releases the GIL) while the next one decodes
    with ThreadPoolExecutor(2) as pool:
        found = [pool.submit(rays, f) for f in spread_keyframes(
            media, plan.start_s, plan.end_s, cfg.estimate_frames, cfg.min_estimate_frames)]
        found = [x.result() for x in found]
    if not found:
        raise ItemFailed(f"no frame decodes in {plan.start_s:.2f}-{plan.end_s:.2f} s")
    dl, dr = (np.concatenate(x) for x in zip(*found))
    try:
        mis = estimate_misalignment(dl, dr, 0.3 / small_l.px_per_rad_x)
    except ValueError as e:
        raise ItemFailed(f"cannot estimate the lens misalignment: {e}") from None
    return mis.R, {"euler_xyz_deg": [round(float(v), 4) for v in mis.euler_xyz_deg], "matches": mis.matches,
                   "inliers": mis.inliers, "frames": len(found), "epipolar_residual_deg": round(mis.residual_deg_median, 5)}


ROW_TIME_STEP = 16  # px between the samples of calib.json's row_time grid


def row_time_grid(eye, pin: Pinhole, rect) -> dict:
    """Where in the sensor's readout each left-view pixel was seen: (source row + 1/2) / eye
    height - 1/2 (-0.5 the first row, +0.5 the last), every ``ROW_TIME_STEP`` px of the view and
    its last row and column. A rolling shutter's readout R then puts a pixel at t + value * R."""
    _, my = source_coords(eye, pin, np.eye(3))
    ys = np.unique(np.r_[np.arange(0, pin.height, ROW_TIME_STEP), pin.height - 1])
    xs = np.unique(np.r_[np.arange(0, pin.width, ROW_TIME_STEP), pin.width - 1])
    frac = (my[np.ix_(ys, xs)] + 0.5) / rect[3] - 0.5
    return {"step_px": ROW_TIME_STEP, "x": xs.tolist(), "y": ys.tolist(),
            "values": np.round(np.nan_to_num(frac, nan=0.0), 5).tolist(),
            "means": "fraction of the readout, -0.5 (first sensor row) .. 0.5 (last), at pixel (x, y)"}


def rectify_clip(media: str, probe: dict, plan: ClipPlan, cfg, out_dir, baseline_m: float, preview: bool,
                 released: dict | None = None) -> dict:
    """Rectify one clip into ``out_dir`` (a fresh folder). Returns the clip's figures. ``released``:
    the clip's calibration from an annotations release (its lens rotation is used, not estimated)."""
    import av

    from ..video.io import Background

    eyes = eye_models(probe, Path(media))
    (left, lrect), (right, rrect) = eyes
    pin = Pinhole.from_hfov(cfg.width, cfg.height, cfg.hfov_deg)
    if not view_fits(left, pin, np.eye(3)) or not view_fits(right, pin, np.eye(3)):
        need_h, need_v = required_fov_deg(pin)
        raise ItemFailed(f"a {cfg.hfov_deg:g} deg view ({2 * need_h:.0f}x{2 * need_v:.0f} deg with corners) does not "
                         f"fit in the eye's {left.describe()} field of view")
    t0 = time.perf_counter()

    # 1. the misalignment (a rehydrated clip takes the release's: its poses were estimated with it)
    if released is not None:
        R = np.asarray(released["R_right_in_left"], float)
        mis_fig = dict(released.get("misalignment") or {}, from_release=True)
    else:
        R, mis_fig = _estimate(media, plan, cfg, eyes)
    t_est = time.perf_counter() - t0

    # 2. maps: luma at full size, chroma at half size, each straight from the source eye; the
    #    two eyes' tables joined, so one remap per plane writes the side-by-side output frame
    lo, ro = lrect[:2], rrect[:2]
    luma = build_map(left, pin, np.eye(3), lo).beside(build_map(right, pin, R.T, ro))
    chroma = build_map(left, pin, np.eye(3), lo, 2).beside(build_map(right, pin, R.T, ro, 2))
    t_maps = time.perf_counter() - t0 - t_est

    # 3. one sequential pass: this thread decodes; a second one remaps, checks and encodes each
    #    sampled frame, so the decoder never waits for them (both release the GIL)
    W, H = pin.width, pin.height
    wanted = set(plan.frame_index)
    fps = probe["fps"]
    written_idx, residual_dy = [], []
    check_every = max(1, len(plan.frame_index) // cfg.residual_frames)
    out = np.empty((H * 3 // 2, 2 * W), np.uint8)  # yuv420p layout PyAV expects: Y, then U, then V rows
    yq = out[:H]
    uq = out[H:H + H // 4].reshape(H // 2, W)  # chroma planes (H/2 x W) stored row-pairs-flattened
    vq = out[H + H // 4:].reshape(H // 2, W)
    first_pair = None
    last_wanted = max(wanted)

    def pair(item) -> None:
        nonlocal first_pair
        frame, idx = item
        f = as_yuv420p(frame)
        y, u, v = plane(f, 0), plane(f, 1), plane(f, 2)
        luma.apply(y, yq)
        chroma.apply(u, uq)
        chroma.apply(v, vq)
        encoder.write_yuv420p(out)
        written_idx.append(idx)
        if (len(written_idx) - 1) % check_every == 0:
            residual_dy.append(vertical_residual(yq[:, :W].copy(), yq[:, W:].copy()))
        if preview and first_pair is None and len(written_idx) > len(plan.frame_index) // 3:
            first_pair = out.copy()

    # the decoder keeps both cores busy: single-threaded remaps and x264 cost a third less CPU
    # than their multi-threaded modes, which here only contend
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with clip_writer(out_dir, cfg, 2 * W, H) as encoder, Background(pair) as worker, av.open(media) as c:
            s = c.streams.video[0]
            s.thread_type = "AUTO"
            c.seek(int(plan.start_s / s.time_base), stream=s, backward=True)
            for frame in frames_reporting_errors(c, s):
                if frame.time is None:
                    continue
                idx = int(round(frame.time * fps))
                if frame.time >= plan.end_s - 0.5 / fps and idx > last_wanted:
                    break
                if idx in wanted:
                    worker.put((frame, idx))
    except UndecodableData as e:
        raise ItemFailed(str(e)) from None
    finally:
        cv2.setNumThreads(threads)  # after a decode error too: never leave the process single-threaded
    if not written_idx:
        raise ItemFailed(f"no frame decodes in {plan.start_s:.2f}-{plan.end_s:.2f} s")
    missing = len(wanted) - len(written_idx)
    dy = np.concatenate(residual_dy) if residual_dy else np.zeros(0)
    figures = {
        "start_s": round(plan.start_s, 4), "end_s": round(plan.end_s, 4), "frames": len(written_idx),
        "missing_frames": missing, "misalignment": mis_fig,
        "residual_dy_px": {"median": round(float(np.median(dy)), 4) if dy.size else None,
                           "p90": round(float(np.percentile(dy, 90)), 4) if dy.size else None, "matches": int(dy.size)},
        "seconds": round(time.perf_counter() - t0, 3), "estimate_seconds": round(t_est, 3),
        "maps_seconds": round(t_maps, 3),
    }
    atomic_write_json(out_dir / ClipFiles.FRAMES, {
        "frame_index": written_idx, "timestamp_s": [i / fps for i in written_idx], "source_fps": fps})
    atomic_write_json(out_dir / ClipFiles.CALIB, {
        "K": [pin.fx, pin.fy, pin.cx, pin.cy], "width": W, "height": H, "hfov_deg": cfg.hfov_deg,
        "baseline_m": baseline_m, "R_right_in_left": R.tolist(), "misalignment": mis_fig,
        "residual_dy_px": figures["residual_dy_px"], "rate_hz": cfg.rate_hz,
        "clip": {"start_s": plan.start_s, "end_s": plan.end_s},
        "source": {k: probe.get(k) for k in ("layout", "eye_width", "eye_height", "eye_hfov_deg", "eye_vfov_deg", "fps",
                                             "width", "height", "projection", "fisheye_fov_deg", "pose_ypr_deg",
                                             "eye_rects")},
        "projection": {"kind": probe.get("projection", "equirect"), "mesh": probe.get("mesh")},
        "axes": "OpenCV camera axes; rectified frame = left lens frame; baseline along +x",
        "row_time": row_time_grid(left, pin, lrect),
    })
    if missing > cfg.max_missing_frac * len(wanted):
        gone = sorted(wanted - set(written_idx))
        raise ItemFailed(f"{missing} of {len(wanted)} sampled frames missing (first at {gone[0] / fps:.2f} s, "
                         f"last decoded {written_idx[-1] / fps:.2f} s): the source has gaps or stops early", figures)
    if first_pair is not None:
        rgb = cv2.cvtColor(first_pair, cv2.COLOR_YUV2RGB_I420)
        _preview(out_dir, rgb[:, :W], rgb[:, W:])
    p90 = figures["residual_dy_px"]["p90"]
    if p90 is None or p90 > cfg.max_residual_dy_px:
        raise ItemFailed(f"residual vertical disparity p90 {p90} px exceeds rectify.max_residual_dy_px "
                         f"({cfg.max_residual_dy_px} px) after rectification", figures)
    return figures


def run(task: Task, ctx: StageContext) -> Outcome:
    ws, cfg = ctx.workspace, ctx.config.rectify
    src = Source.from_row(task.args["source"])
    probe = read_json(ws.probe_path(src.video_id))
    # rehydrate passes the release's clip records: cut those clips, with their lens rotation
    released = {Path(p).stem: read_json(Path(p)) for p in task.args.get("released", [])}
    if released:
        plans = [ClipPlan(c, r["start_s"], r["end_s"], r["frame_index"]) for c, r in released.items()]
        notes = [f"{len(plans)} clip(s) as the release has them"]
    else:
        plans, notes = plan_clips(src.video_id, probe["duration_s"], probe["fps"], cfg.clip_s, cfg.min_clip_s,
                                  cfg.rate_hz, src.start_s, src.end_s)
    if not plans:
        raise Filtered("; ".join(notes))
    baseline = src.baseline_m or DEFAULT_BASELINE_M
    children, done = [], []
    for plan in plans:
        final = ws.clip_dir(plan.clip_id)
        try:
            with atomic_dir(final) as tmp:
                figs = rectify_clip(str(ws.media_path(src.video_id)), probe, plan, cfg, tmp, baseline,
                                    ctx.config.rectify.preview, released.get(plan.clip_id, {}).get("calib"))
            children.append((plan.clip_id, DONE, "", figs))
            done.append(plan.clip_id)
        except ItemFailed as e:
            children.append((plan.clip_id, FAILED, e.reason, e.figures))
    failed = [c for c in children if c[1] == FAILED]
    figures = {"clips": len(plans), "clips_done": done, "notes": notes, "baseline_m": baseline}
    reason = f"{len(failed)} of {len(plans)} clips failed (first: {failed[0][2]})" if failed else ""
    return Outcome(FAILED if failed else DONE, reason, figures, children, outputs=[ws.clip_dir(c) for c in done])


def summary(f: dict) -> list[str]:
    """A video's clip count; a clip's frames, span, residual |dy| and lens rotation."""
    parts = show(("clips", "frames"), f)
    if "start_s" in f and "end_s" in f:
        parts.append(f"span={f['start_s']:g}-{f['end_s']:g}s")
    dy = f.get("residual_dy_px") or {}
    if dy.get("p90") is not None:
        parts.append(f"dy_p90={dy['p90']:.2f}px")
    mis = (f.get("misalignment") or {}).get("euler_xyz_deg")
    if mis:
        parts.append("lens=" + ",".join(f"{v:+.2f}" for v in mis) + "deg")
    return parts


def _set_preview(cfg, on: bool) -> None:
    if on:
        cfg.rectify.preview = True


PREVIEW = StageOption("--preview", "Write preview.png and anaglyph.png per clip.", bool, apply=_set_preview)

STAGE = Stage("rectify", "video", run, upstream="probe", args=source_args, settings=RectifyConfig, summary=summary,
              outputs="clips/<clip_id>/ rectified.mp4 (.avi), frames.json, calib.json",
              help="Cut clips and turn each eye into a rectified pinhole view, correcting the lens misalignment.",
              options=(PREVIEW,))
