"""Render a synthetic VR180 walking video with exact ground truth.

Output, for ``name`` in ``out_dir``::

    <name>.mp4            side-by-side eyes (or tb / rl / mono / dup): half-equirect (180 x 180)
                          or equidistant fisheye (``projection``, ``fov_deg``), H.264 by default
                          (``codec`` hevc / av1 / vp9, ``pix_fmt`` yuv420p10le), with st3d + sv3d
                          metadata like Google's injector writes: ``equi``, a ``mesh`` (an equirect
                          lattice, or a fisheye mesh for fisheye eyes) or none (``meta``)
    <name>.webm           the same as a WebM (``container``: VP9 or AV1, Matroska StereoMode and
                          Projection elements)
    <name>.gt/left.tum    left-eye camera-to-world poses, source clock (frame / fps)
    <name>.gt/right.tum   right-eye poses (baseline and lens misalignment applied)
    <name>.gt/rig.json    baseline, misalignment, fps, sizes, path length, the config
    <name>.gt/depth/NNNNNN.npz   range (metres along each ray, inf = sky) of both eyes, some frames

Frames are rendered in a process pool (2 workers on 2 cores) and encoded in order here.
"""

from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing as mp
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..config import from_dict
from ..geometry.camera import Equirect, Fisheye
from ..geometry.poses import make_pose, rot_xyz_deg, write_tum
from ..workspace import atomic_dir, atomic_write_json
from .path import PathPlan, centreline, camera_poses, path_length_m
from .render import Renderer
from .scene import Box, Scene, build_scene
from .settings import (CONTAINERS, LAYOUTS, METAS, PIX_FMTS, PRESETS, PROJECTIONS, RENDERER_VERSION,  # noqa: F401
                       SynthConfig, preset_defaults)

def _plan(cfg: SynthConfig) -> tuple[PathPlan, float]:
    """Walker's plan and the y of the side street it turns into."""
    start = (cfg.street_half_m / 2 + 1.5, 2.0)  # 1.5 m from the kerb
    extra = {"detours": tuple(map(tuple, cfg.detours)), "pauses": tuple(map(tuple, cfg.pauses))}
    if cfg.preset == "stand":
        return PathPlan(start, 0.0, 0.0, 1.0, standing=True), 20.0
    if cfg.preset == "straight":
        return PathPlan(start, 1e6, 0.0, 1.0, **extra), 40.0
    first = cfg.first_straight_m or max(4.0, min(12.0, 0.35 * cfg.seconds * cfg.speed_mps))
    radius = 3.0
    side_y = start[1] + first + radius + 3.0  # the turn ends on the side street's south sidewalk
    return PathPlan(start, first, cfg.turn_deg, radius, **extra), side_y


def obstacles(plan: PathPlan) -> list[Box]:
    """The obstacle of each detour: a planter box on the walker's line (the sidestep passes it)."""
    out = []
    for k, (sc, _) in enumerate(plan.detours):
        x, y, psi = (float(a[0]) for a in centreline(plan, np.array([float(sc)])))
        along_y = abs(math.cos(psi)) > 0.5
        ha, hc = 0.8, 0.3  # half length along the walk, half width across
        hx, hy = (hc, ha) if along_y else (ha, hc)
        out.append(Box(np.array([x - hx, y - hy, 0.0]), np.array([x + hx, y + hy, 1.1]), "wood", "grass",
                       offset=3.7 * k))
    return out


MIRROR = np.diag([-1.0, 1.0, 1.0, 1.0])  # x -> -x, on world and camera axes alike: S @ T @ S


def render_poses(cfg: SynthConfig, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera poses in the scene as built. A mirrored walk is rendered in the unmirrored scene by
    mirrored cameras and its images flipped left-right (a mirror image is the mirrored world's view)."""
    if not cfg.mirror:
        return left, right
    return MIRROR @ left @ MIRROR, MIRROR @ right @ MIRROR


def make_scene(cfg: SynthConfig) -> tuple[Scene, PathPlan]:
    plan, side_y = _plan(cfg)
    travel = path_length_m(plan, cfg.seconds, cfg.speed_mps * 1.06)
    peds = cfg.pedestrians if cfg.pedestrians >= 0 else preset_defaults(cfg.preset)["pedestrians"]
    length = max(side_y + 45.0, plan.start[1] + travel + 45.0)
    scene = build_scene(cfg.seed, side_y, length, side_length=max(60.0, travel + 40.0), pedestrians=peds,
                        walker_x=plan.start[0], street_half=cfg.street_half_m)
    scene.boxes += obstacles(plan)
    return scene, plan


def rig_transform(cfg: SynthConfig) -> np.ndarray:
    """Right eye pose in the left eye's frame: baseline along x, misalignment rotation."""
    return make_pose(rot_xyz_deg(cfg.misalignment_deg), np.array([cfg.baseline_m, 0.0, 0.0]))


def fine_poses(cfg: SynthConfig, step_s: float = 0.0005) -> tuple[np.ndarray, np.ndarray]:
    """Left-eye GT poses on a grid of at most ``step_s`` that holds every frame time, half a frame
    beyond the first and last (the walk exactly as the frames see it: ``camera_poses``' span):
    (times, poses) for sub-frame renders."""
    plan, _ = _plan(cfg)
    k = max(2, math.ceil(1.0 / cfg.fps / step_s))
    last = (cfg.n_frames - 1) / cfg.fps
    times = np.arange(-(k // 2), (cfg.n_frames - 1) * k + k // 2 + 1) / (cfg.fps * k)
    left = camera_poses(plan, times, cfg.speed_mps, cfg.camera_height_m, cfg.seed, span=(0.0, last))
    if cfg.mirror:
        left = MIRROR @ left @ MIRROR
    return times, left


def trajectory(cfg: SynthConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Timestamps (frame / fps), left and right eye camera-to-world poses (the ground truth; a
    mirrored walk's in the mirrored world)."""
    plan, _ = _plan(cfg)
    times = np.arange(cfg.n_frames) / cfg.fps
    left = camera_poses(plan, times, cfg.speed_mps, cfg.camera_height_m, cfg.seed)
    if cfg.mirror:
        left = MIRROR @ left @ MIRROR
    right = left @ rig_transform(cfg)
    return times, left, right


# ---------------------------------------------------------------- frame rendering (workers)
_W: dict = {}


def _init_worker(cfg_dict: dict) -> None:
    import cv2

    cv2.setNumThreads(1)  # parallelism comes from the process pool
    cfg = from_dict(SynthConfig, cfg_dict, "synth")
    scene, _ = make_scene(cfg)
    times, left, right = trajectory(cfg)
    left, right = render_poses(cfg, left, right)
    eye = eye_model(cfg)
    _W.update(cfg=cfg, renderer=Renderer(scene), times=times, left=left, right=right,
              eye=eye_model(cfg, cfg.pixel_samples),  # the rays; `inside` and the output are at the eye's size
              inside=eye.inside() if isinstance(eye, Fisheye) else None, gains=colour_gains(cfg, times))
    if cfg.sub_frame:
        ft, fl = fine_poses(cfg)
        fl, fr = render_poses(cfg, fl, fl @ rig_transform(cfg))
        _W.update(fine_t=ft, fine=(fl, fr))


def _pose_at(k: int):
    """Eye k's render pose at any time of the walk (the nearest of the fine grid, 0.25 ms away at most)."""
    ft, poses = _W["fine_t"], _W["fine"][k]
    step = ft[1] - ft[0]
    return lambda t: poses[int(np.clip(round((t - ft[0]) / step), 0, len(ft) - 1))]


def colour_gains(cfg: SynthConfig, times: np.ndarray) -> np.ndarray | None:
    """Per frame RGB gains of the auto exposure and white balance (N, 3); None when they hold still.
    Steps at random times (the seed's), each eased over 0.3 s: a camera hunting for exposure."""
    if not cfg.exposure_steps and not cfg.white_balance_steps:
        return None
    rng = np.random.default_rng([cfg.seed, 4099])
    out = np.ones((len(times), 3))

    def steps(n: int, draw) -> np.ndarray:
        g = np.ones((len(times), 3))
        level = np.ones(3)
        for ts in np.sort(rng.uniform(0.3, max(0.4, cfg.seconds - 0.3), n)):
            new = level * draw()
            ease = np.clip((times - ts) / 0.3, 0, 1)
            ease = (0.5 - 0.5 * np.cos(math.pi * ease))[:, None]
            g = g * (1 + ease * (new / level - 1))
            level = new
        return g

    def exposure() -> np.ndarray:  # up or down, more often back towards 1
        f = rng.uniform(1.1, 1.3)
        return np.full(3, f if rng.random() < 0.5 else 1 / f)

    out *= steps(cfg.exposure_steps, exposure)
    out *= steps(cfg.white_balance_steps, lambda: rng.uniform(0.94, 1.06, 3))
    return out


def eye_model(cfg: SynthConfig, samples: int = 1):
    """The camera model every eye is rendered with; ``samples``: per pixel side (the grid of rays
    that ``pixel_area`` averages)."""
    if cfg.projection == "fisheye":
        return Fisheye(cfg.eye_width * samples, cfg.eye_height * samples, cfg.fov_deg)
    return Equirect(cfg.eye_width * samples, cfg.eye_height * samples, 180.0, 180.0)


def pixel_area(rgb: np.ndarray, range_m: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """An image rendered with n x n rays per pixel at the pixel's size: the rays' mean colour, and
    the range of their mean inverse range (what a matcher of the averaged pixel sees: the mean
    disparity; inf where every ray saw the sky)."""
    if n == 1:
        return rgb, range_m
    import cv2

    size = (rgb.shape[1] // n, rgb.shape[0] // n)
    # INTER_AREA at an integer factor is the exact block mean, ten times faster than numpy's
    col = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
    with np.errstate(divide="ignore"):
        inv = cv2.resize((1.0 / range_m).astype(np.float32), size, interpolation=cv2.INTER_AREA)
        return col, np.where(inv > 0, 1.0 / inv, np.inf).astype(np.float32)


def _render_frame(i: int) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray] | None]:
    cfg: SynthConfig = _W["cfg"]
    r: Renderer = _W["renderer"]
    t = float(_W["times"][i])
    rng = np.random.default_rng([cfg.seed, i])
    want_depth = cfg.depth_every_s > 0 and i % max(1, int(round(cfg.depth_every_s * cfg.fps))) == 0
    eyes, ranges = [], []
    for k, pose in enumerate((_W["left"][i], _W["right"][i])):
        if cfg.layout in ("mono", "dup") and k == 1:
            break
        if cfg.sub_frame:
            rgb, rng_m = _exposed(r, k, t)
        else:
            rgb, rng_m = r.render(_W["eye"], pose, t)
        rgb, rng_m = pixel_area(rgb, rng_m, cfg.pixel_samples)
        if cfg.mirror:
            rgb, rng_m = rgb[:, ::-1], rng_m[:, ::-1]
        if _W["inside"] is not None:  # a fisheye lens images a circle; the rest of the sensor is dark
            rgb[~_W["inside"]] = 0.0
            rng_m = np.where(_W["inside"], rng_m, np.inf)
        gain = np.float32(1.0 if k == 0 else 1.035)  # the two lenses never expose quite alike
        if k == 1 and cfg.eye_colour != [1.0, 1.0, 1.0]:
            rgb = rgb * np.asarray(cfg.eye_colour, np.float32)
        if _W["gains"] is not None:
            rgb = rgb * _W["gains"][i].astype(np.float32)
        img = rgb * (255.0 * gain)
        img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(cfg.noise_sigma)
        eyes.append(np.clip(img, 0, 255).astype(np.uint8))
        ranges.append(rng_m.astype(np.float32))
    if cfg.layout == "sbs":
        frame = np.concatenate(eyes, axis=1)
    elif cfg.layout == "rl":
        frame = np.concatenate(eyes[::-1], axis=1)
    elif cfg.layout == "tb":
        frame = np.concatenate(eyes, axis=0)
    elif cfg.layout == "dup":
        frame = np.concatenate([eyes[0], eyes[0]], axis=1)
    else:
        frame = eyes[0]
    depth = (ranges[0], ranges[1] if len(ranges) > 1 else ranges[0]) if want_depth else None
    return np.ascontiguousarray(frame), depth


def _exposed(r: Renderer, k: int, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Eye k at frame time t through the camera: the mean of ``blur_samples`` rolling-shutter
    renders spread over the exposure (the range is the middle one's)."""
    cfg: SynthConfig = _W["cfg"]
    n, E, R = cfg.blur_samples, cfg.exposure_ms / 1000.0, cfg.rolling_shutter_ms / 1000.0
    pose_at = _pose_at(k)
    acc, mid = None, None
    for j in range(n):
        ts = t + ((j + 0.5) / n - 0.5) * E
        rgb, rng_m = r.render_rolling(_W["eye"], pose_at, ts, R)
        acc = rgb if acc is None else acc + rgb
        if j == n // 2:
            mid = rng_m
    return acc / np.float32(n), mid


def _metadata(cfg: SynthConfig) -> tuple[bytes, tuple | None]:
    """(mshp payload, equi bounds) of the file's projection metadata (both empty: none)."""
    from ..video import mesh

    if cfg.meta == "none":
        return b"", None
    if cfg.meta == "equi":
        return b"", (0.0, 0.0, 0.25, 0.25)  # each eye: 180 x 180 degrees
    if cfg.projection == "fisheye":
        return mesh.encode_mshp([mesh.fisheye_mesh(cfg.fov_deg, width=cfg.eye_width, height=cfg.eye_height)]), None
    return mesh.encode_mshp([mesh.equirect_lattice(180.0, 180.0)]), None


def _projection_element(mshp: bytes, bounds: tuple | None) -> bytes:
    """The WebM track's Projection element for the file's mesh or equi bounds (empty: none)."""
    from ..video import spherical
    from .webm import projection_element

    if mshp:
        return projection_element(3, mshp)
    return projection_element(1, spherical.equi_payload(bounds)) if bounds else b""


def render_video(cfg: SynthConfig, out_dir: str | Path, name: str, jobs: int = 2, progress: bool = True) -> Path:
    """Render ``cfg`` to ``out_dir/name.mp4`` (or ``.webm``) with ground truth beside it; returns its path."""
    from ..video import spherical
    from ..workspace import atomic_path
    from .encode import SourceWriter

    cfg.validate()
    out_dir = Path(out_dir)
    mp4 = out_dir / f"{name}.{cfg.container}"
    gt_dir = out_dir / f"{name}.gt"
    cfg_dict = dataclasses.asdict(cfg)
    times, left, right = trajectory(cfg)
    width, height = cfg.frame_size
    gop = max(1, int(round(cfg.gop_s * cfg.fps)))
    with atomic_dir(gt_dir) as gt, atomic_path(mp4) as tmp:
        (gt / "depth").mkdir()
        # a streamed copy: the camera's master (``codec`` at ``crf``, kept beside the ground truth)
        # is what gets re-encoded, so the file carries two generations of loss as YouTube's does
        master = gt / f"master.{cfg.container if not cfg.stream_mbps_4k else 'mp4'}"
        writer = SourceWriter(master if cfg.stream_mbps_4k else tmp, width, height, cfg.fps,
                              cfg.container if not cfg.stream_mbps_4k else "mp4", cfg.codec, cfg.pix_fmt, cfg.crf,
                              gop, cfg.bitrate_kbps)
        bar = tqdm(total=cfg.n_frames, desc=f"render {name}", unit="frame", disable=not progress, file=sys.stderr)

        def consume(i: int, frame: np.ndarray, depth) -> None:
            writer.write(frame)
            if depth is not None:
                np.savez_compressed(gt / "depth" / f"{i:06d}.npz", left=depth[0].astype(np.float16),
                                    right=depth[1].astype(np.float16))
            bar.update(1)

        if jobs <= 1:
            _init_worker(cfg_dict)
            for i in range(cfg.n_frames):
                consume(i, *_render_frame(i))
        else:
            with mp.get_context("spawn").Pool(jobs, initializer=_init_worker, initargs=(cfg_dict,)) as pool:
                for i, (frame, depth) in enumerate(pool.imap(_render_frame, range(cfg.n_frames), chunksize=2)):
                    consume(i, frame, depth)
        stereo = {"sbs": "sbs", "rl": "rl", "tb": "tb", "dup": "sbs", "mono": "mono"}[cfg.layout]
        mshp, bounds = _metadata(cfg)
        if cfg.stream_mbps_4k:
            from .encode import reencode

            writer.close(None)
            proj = _projection_element(mshp, bounds)
            meta = cfg.meta != "none"
            reencode(master, tmp, cfg.container, cfg.stream_codec, stereo if meta else None, proj if meta else b"",
                     mshp, bounds, gop=gop, bitrate_kbps=cfg.stream_kbps, pix_fmt=cfg.pix_fmt, stream=True)
            master.unlink()
        elif cfg.container == "webm":
            writer.close(stereo if cfg.meta != "none" else None, _projection_element(mshp, bounds))
        else:
            writer.close(stereo)
            if cfg.meta != "none":
                spherical.inject(tmp, stereo, bounds, mshp)
        bar.close()
        write_tum(gt / "left.tum", times, left)
        write_tum(gt / "right.tum", times, right)
        steps = np.linalg.norm(np.diff(left[:, :3, 3], axis=0), axis=1)
        atomic_write_json(gt / "rig.json", {
            "world": "x east, y north, z up (gravity), metres",
            "camera_axes": "OpenCV: x right, y down, z forward; poses camera-to-world",
            "baseline_m": cfg.baseline_m,
            "misalignment_deg_xyz": list(cfg.misalignment_deg),
            "right_from_left": rig_transform(cfg).tolist(),
            "fps": cfg.fps, "frames": cfg.n_frames, "duration_s": cfg.n_frames / cfg.fps,
            "eye_width": cfg.eye_width, "eye_height": cfg.eye_height, "projection": cfg.projection,
            "eye_hfov_deg": cfg.fov_deg if cfg.projection == "fisheye" else 180.0,
            "eye_vfov_deg": cfg.fov_deg if cfg.projection == "fisheye" else 180.0,
            "frame_width": width, "frame_height": height, "layout": cfg.layout,
            "path_length_m": float(steps.sum()),
            "depth": "range along each ray in metres (float16, inf = sky), left and right eye",
            "config": cfg_dict,
            "renderer": RENDERER_VERSION,
            "nuisances": nuisances(cfg),
        })
        gains = colour_gains(cfg, times)
        if gains is not None:
            np.savetxt(gt / "exposure.csv", np.column_stack([times, gains]), fmt="%.6f", delimiter=",",
                       header="timestamp_s,gain_r,gain_g,gain_b (both eyes; the right eye also has eye_colour x 1.035)",
                       comments="")
    return mp4


def nuisances(cfg: SynthConfig) -> dict:
    """What the camera did to the pictures, as the ground truth records it."""
    return {"rolling_shutter_ms": cfg.rolling_shutter_ms,
            "row_time": "row v of each eye at t + ((v + 0.5) / eye_height - 0.5) * rolling_shutter_ms; the poses are the middle row's",
            "exposure_ms": cfg.exposure_ms, "exposure_samples": cfg.blur_samples,
            "exposure_steps": cfg.exposure_steps, "white_balance_steps": cfg.white_balance_steps,
            "right_eye_gain_rgb": [round(1.035 * g, 6) for g in cfg.eye_colour],
            "stream": {"codec": cfg.stream_codec, "mbps_4k": cfg.stream_mbps_4k, "kbps": cfg.stream_kbps}
            if cfg.stream_mbps_4k else None}


def load_rig(gt_dir: str | Path) -> dict:
    return json.loads((Path(gt_dir) / "rig.json").read_text())


def config_from_rig(gt_dir: str | Path) -> SynthConfig:
    """Rebuild the exact config (and so the scene) of a rendered video."""
    return from_dict(SynthConfig, load_rig(gt_dir)["config"], str(gt_dir))

