"""Labels under a real camera's nuisances (issue 20): the stereo VO's ATE, scale error and speed
on the same walks seen clean and with each nuisance, the rolling-shutter model off
(``odometry.rolling_shutter_ms = 0``) and on, so the table shows what the model does; and each
run with the rig's self-calibration on top (issue 27: its scale, ATE and yaw error).

Two test beds:

- *views*: the rectified 640x480 stereo views themselves, ray cast directly by the renderer
  (per-row poses for the rolling shutter, sub-frame renders for the blur), with sensor noise
  and 8-bit levels: what a 5.7K camera's eyes give after rectification (the view samples each
  eye below its resolution). Conditions: clean, a 30 ms rolling shutter, an 8 ms exposure,
  exposure and white-balance steps with a colour gap between the eyes, and a camera with all
  of them (25 ms, 6 ms). Three walks of 10 s at 10 Hz, made once into data/bench/nuisance-views
  (about 20 minutes on 2 cores).
- *pipeline*: whole synthetic VR180 files (720-px eyes at 10 fps, 12 s) through probe and
  rectify: clean, each nuisance, the streaming re-encode (VP9 at 12 Mb/s for 4K), all of them.
  720-px eyes are upsampled into the 640x480 view, so the clean error here is several times
  the views' (and the 960-px sample's): it shows what a nuisance adds through the real path,
  the re-encode above all. The eyes average 2 x 2 rays a pixel, as the selfcal beds do (one ray
  aliases fine texture differently in the two eyes: on this bed that alone put a third of the
  clean stereo matches 0.5 px off, and the self-calibrated scale at -0.95 % instead of -0.04 %).
  Made once into data/bench/nuisance2 (2.5-10 min a bed on two cores, about 1.5 hours)."""

from __future__ import annotations

import multiprocessing as mp
import tempfile
import time
from pathlib import Path

import numpy as np

VIEWS = Path("data/bench/nuisance-views")
PIPELINE = Path("data/bench/nuisance2")  # data/bench/nuisance: the one-ray beds before 2026-12-24
WALKS = {"turn-21": dict(preset="walk", seed=21, first_straight_m=3.0),
         "crowd-22": dict(preset="crowd", seed=22, first_straight_m=3.0),
         "left-23": dict(preset="walk", seed=23, first_straight_m=3.0, mirror=True)}
# what each view set is rendered with: (readout s, exposure s)
RENDERS = {"clean": (0.0, 0.0), "rolling": (0.030, 0.0), "blur": (0.0, 0.008), "rolling_blur": (0.025, 0.006)}
# condition -> (render set, photometric steps and eye colour?, readout the model is told)
CONDITIONS = {"clean": ("clean", False, 0.0), "rolling_shutter": ("rolling", False, 30.0), "blur": ("blur", False, 0.0),
              "exposure": ("clean", True, 0.0), "camera": ("rolling_blur", True, 25.0)}
VIEW = dict(width=640, height=480, hfov_deg=90.0, seconds=10.0, rate_hz=10.0, noise_sigma=1.5)
EYE_COLOUR = [1.04, 1.0, 0.95]


def _render_set(job: tuple[str, str]) -> str:
    """One walk's views under one render setting, as uint8 RGB (frames, eye, H, W, 3) in .npy."""
    import cv2

    from stereourban.geometry.camera import Pinhole
    from stereourban.geometry.poses import make_pose
    from stereourban.synth.render import Renderer
    from stereourban.synth.video import SynthConfig, fine_poses, make_scene, render_poses

    cv2.setNumThreads(1)
    walk, name = job
    out = VIEWS / f"{walk}-{name}.npy"
    if out.is_file():
        return str(out)
    readout, exposure = RENDERS[name]
    cfg = SynthConfig(seconds=VIEW["seconds"], fps=30.0, **WALKS[walk])
    scene, _ = make_scene(cfg)
    ft, left = fine_poses(cfg)
    # a mirrored walk: mirrored cameras in the scene as built, their images flipped (as synth does)
    left, right = render_poses(cfg, left, left @ make_pose(np.eye(3), np.array([cfg.baseline_m, 0.0, 0.0])))
    step = ft[1] - ft[0]
    at = lambda P: (lambda t: P[int(round((t - ft[0]) / step))])
    cam = Pinhole.from_hfov(VIEW["width"], VIEW["height"], VIEW["hfov_deg"])
    r = Renderer(scene)
    times = np.arange(0, VIEW["seconds"], 1 / VIEW["rate_hz"])
    frames = np.empty((len(times), 2, cam.height, cam.width, 3), np.uint8)
    n = 3 if exposure else 1
    for i, t in enumerate(times):
        for e, P in enumerate((left, right)):
            acc = sum(r.render_rolling(cam, at(P), t + ((j + 0.5) / n - 0.5) * exposure, readout)[0] for j in range(n))
            img = np.clip(acc / n * 255, 0, 255).astype(np.uint8)
            frames[i, e] = img[:, ::-1] if cfg.mirror else img
    tmp = out.with_suffix(".tmp.npy")
    np.save(tmp, frames)
    tmp.rename(out)
    return str(out)


def make_views(jobs: int = 2) -> None:
    VIEWS.mkdir(parents=True, exist_ok=True)
    todo = [(w, n) for n in ("rolling_blur", "blur", "rolling", "clean") for w in WALKS
            if not (VIEWS / f"{w}-{n}.npy").is_file()]
    if todo:
        with mp.get_context("spawn").Pool(jobs) as pool:
            list(pool.imap_unordered(_render_set, todo))


def view_frames(walk: str, condition: str) -> tuple[list, np.ndarray, np.ndarray]:
    """(frames [(t, left, right)] gray uint8 with noise and the condition's photometry, times,
    ground-truth middle-row poses)."""
    from stereourban.synth.video import SynthConfig, colour_gains, fine_poses

    name, photometric, _ = CONDITIONS[condition]
    rgb = np.load(VIEWS / f"{walk}-{name}.npy")
    cfg = SynthConfig(seconds=VIEW["seconds"], fps=30.0, exposure_steps=4 if photometric else 0,
                      white_balance_steps=2 if photometric else 0, **WALKS[walk])
    times = np.arange(len(rgb)) / VIEW["rate_hz"]
    gains = colour_gains(cfg, times) if photometric else None
    rng = np.random.default_rng(WALKS[walk]["seed"])
    frames = []
    for i, t in enumerate(times):
        eyes = []
        for e in range(2):
            img = rgb[i, e].astype(np.float32)
            if photometric:
                img = img * gains[i].astype(np.float32) * (np.float32(1.035) * np.asarray(EYE_COLOUR, np.float32) if e else 1)
            gray = img.mean(-1) + rng.standard_normal(img.shape[:2], dtype=np.float32) * VIEW["noise_sigma"]
            eyes.append(np.clip(gray, 0, 255).astype(np.uint8))
        frames.append((float(t), eyes[0], eyes[1]))
    ft, left = fine_poses(cfg)
    gt = left[np.round((times - ft[0]) / (ft[1] - ft[0])).astype(int)]
    return frames, times, gt


def track(vo, frames) -> tuple[list[float], int, str, float]:
    """``vo`` over preloaded frames [(t, left, right)] until tracking is lost: the tracked times,
    the frames skipped as blurred, why it was lost ("" if not) and the wall time (s)."""
    ts, skipped, lost = [], 0, ""
    t0 = time.perf_counter()
    for t, left, right in frames:
        res = vo.process(left, right, t)
        if res.skipped:
            skipped += 1
        elif not res.ok:
            lost = res.reason
            break
        else:
            ts.append(t)
    return ts, skipped, lost, time.perf_counter() - t0


def run_vo(frames, K, baseline, rolling_shutter_ms: float, row_time, gt_tum: Path, true_yaw_deg: float = 0.0) -> dict:
    """The stage's VO settings on preloaded frames: accuracy against the ground truth and
    VO-only frames/s; then the rig's self-calibration on top (``selfcal``: the stage's settings;
    ``true_yaw_deg``: the truth's yaw left after rectify's fit, 0 for the views' exact rig)."""
    from benchmarks.odometry import accuracy_of
    from stereourban.odometry.stereo_vo import StereoVO
    from stereourban.stages.odometry import OdometryConfig, rig_settings

    cfg = OdometryConfig(rolling_shutter_ms=rolling_shutter_ms)
    vo = StereoVO(K, baseline, cfg, row_time=row_time)
    ts, skipped, lost, wall = track(vo, frames)
    acc = accuracy_of(ts, vo.poses_wc(), gt_tum)
    row = {"model_ms": rolling_shutter_ms, "frames": len(ts), "of": len(frames), "skipped_blurred": skipped,
           "lost": lost, "vo_fps": round(len(ts) / wall, 1),
           "ate_pct_of_length": round(acc["ate_se3_pct_of_length"], 3),
           "scale_error_pct": round(acc["scale_error_pct"], 3), "path_length_m": round(acc["path_length_m"], 2)}
    fit = vo.self_calibrate(**rig_settings(cfg))
    rec, cal = fit.record(), accuracy_of(ts, vo.poses_wc(), gt_tum)
    row["selfcal"] = {"status": rec["status"], "ate_pct_of_length": round(cal["ate_se3_pct_of_length"], 3),
                      "scale_error_pct": round(cal["scale_error_pct"], 3),
                      "yaw_error_deg": round(rec["yaw_deg"] - true_yaw_deg, 6), "scale_sigma_pct": rec["scale_sigma_pct"],
                      "fit_s": round(fit.seconds, 2)}
    return row


def bench_views() -> list[dict]:
    from stereourban.geometry.camera import Pinhole
    from stereourban.geometry.poses import write_tum

    make_views()
    cam = Pinhole.from_hfov(VIEW["width"], VIEW["height"], VIEW["hfov_deg"])
    row_time = lambda uv: (uv[:, 1] + 0.5) / cam.height - 0.5  # a pinhole sensor's rows
    rows = []
    for walk in WALKS:
        for cond, (_, _, readout) in CONDITIONS.items():
            frames, times, gt = view_frames(walk, cond)
            with tempfile.TemporaryDirectory() as d:
                gt_tum = Path(d) / "gt.tum"
                write_tum(gt_tum, times, gt)
                for m in [0.0] + ([readout] if readout else []):
                    rows.append({"bed": "views", "walk": walk, "condition": cond,
                                 **run_vo(frames, cam.K, 0.063, m, row_time, gt_tum)})
    return rows


PIPELINE_WALKS = {"turn-21": dict(preset="walk", seed=21, first_straight_m=4.0),
                  "crowd-22": dict(preset="crowd", seed=22, first_straight_m=4.0)}
PIPELINE_CONDITIONS = {"clean": {}, "rolling_shutter": dict(rolling_shutter_ms=30.0),
                       "blur": dict(exposure_ms=8.0, exposure_samples=3),
                       "exposure": dict(exposure_steps=4, white_balance_steps=2, eye_colour=EYE_COLOUR),
                       "stream": dict(stream_mbps_4k=12.0),
                       "camera": dict(rolling_shutter_ms=25.0, exposure_ms=6.0, exposure_samples=3, exposure_steps=3,
                                      white_balance_steps=2, eye_colour=EYE_COLOUR, stream_mbps_4k=12.0)}
PIPELINE_BASE = dict(seconds=12.0, fps=10.0, eye_width=720, eye_height=720, pixel_samples=2)


def bench_pipeline() -> list[dict]:
    """Render and rectify (the stage's own function) what is missing, then the VO on each clip
    with the clip's row-time grid."""
    from benchmarks.rectify import rectified_bed
    from benchmarks.selfcal import true_residual_deg
    from stereourban.clips import RectifiedClip
    from stereourban.stages.odometry import camera_of
    from stereourban.stages.rectify import RectifyConfig
    from stereourban.synth.video import SynthConfig

    rows = []
    for walk, kw in PIPELINE_WALKS.items():
        for cond, nuis in PIPELINE_CONDITIONS.items():
            name = f"{walk}-{cond}"
            cfg = SynthConfig(**PIPELINE_BASE, **kw, **nuis)
            # 720-px eyes upsampled: the corpus's 2 px bound
            clip = RectifiedClip(rectified_bed(cfg, PIPELINE, name, RectifyConfig(max_residual_dy_px=2.0)))
            cal = clip.calib
            K, row_time = camera_of(cal)
            frames = [(t, left, right) for _, t, left, right in clip.pairs(gray=True)]
            truth = float(true_residual_deg(clip.root, PIPELINE / f"{name}.gt")[1])
            for m in [0.0] + ([cfg.rolling_shutter_ms] if cfg.rolling_shutter_ms else []):
                rows.append({"bed": "pipeline", "walk": walk, "condition": cond,
                             **run_vo(frames, K, cal["baseline_m"], m, row_time, PIPELINE / f"{name}.gt" / "left.tum",
                                      truth)})
    return rows


def summarise(rows: list[dict]) -> dict:
    out = {}
    for bed in ("views", "pipeline"):
        for cond in dict.fromkeys(r["condition"] for r in rows if r["bed"] == bed):
            for label, pick in (("model off", lambda r: r["model_ms"] == 0), ("model on", lambda r: r["model_ms"] > 0)):
                sel = [r for r in rows if r["bed"] == bed and r["condition"] == cond and pick(r)]
                if not sel:
                    continue
                has_rs = any(r["model_ms"] > 0 for r in rows if r["bed"] == bed and r["condition"] == cond)
                out[f"{bed}: {cond}" + (f", model {'on' if label == 'model on' else 'off'}" if has_rs else "")] = {
                    "walks": len(sel),
                    "mean_ate_pct": round(float(np.mean([r["ate_pct_of_length"] for r in sel])), 3),
                    "max_ate_pct": round(float(max(r["ate_pct_of_length"] for r in sel)), 3),
                    "mean_scale_error_pct": round(float(np.mean([r["scale_error_pct"] for r in sel])), 3),
                    "max_scale_error_pct": round(float(max(r["scale_error_pct"] for r in sel)), 3),
                    "mean_vo_fps": round(float(np.mean([r["vo_fps"] for r in sel])), 1),
                    "skipped_blurred": int(sum(r["skipped_blurred"] for r in sel)),
                    "lost": sum(1 for r in sel if r["lost"]),
                    "selfcal": _selfcal_summary([r["selfcal"] for r in sel if "selfcal" in r])}
    return out


def _selfcal_summary(fits: list[dict]) -> dict | None:
    """The self-calibrated scale, ATE and yaw error of a condition's walks (issue 27's figures)."""
    if not fits:
        return None
    from benchmarks.selfcal import coverage

    refined, stated, covered = coverage([(f["status"], f["scale_error_pct"], f["scale_sigma_pct"]) for f in fits])
    return {"refined": refined,
            "mean_scale_error_pct": round(float(np.mean([f["scale_error_pct"] for f in fits])), 3),
            "max_scale_error_pct": round(float(max(f["scale_error_pct"] for f in fits)), 3),
            "max_ate_pct": round(float(max(f["ate_pct_of_length"] for f in fits)), 3),
            "mean_yaw_error_deg": round(float(np.mean([f["yaw_error_deg"] for f in fits])), 5),
            "two_sigma_covers": f"{covered} of {stated}"}


def bench(pipeline: bool = True) -> dict:
    rows = bench_views() + (bench_pipeline() if pipeline else [])
    return {"views": dict(VIEW, walks=WALKS, renders=RENDERS), "pipeline": dict(PIPELINE_BASE, walks=PIPELINE_WALKS),
            "rows": rows, "summary": summarise(rows)}


def lines(report: dict) -> list[str]:
    out = []
    for k, v in report.get("summary", {}).items():
        line = (f"nuisance {k}: ATE {v['mean_ate_pct']} % (worst {v['max_ate_pct']}), scale error {v['mean_scale_error_pct']} % "
                f"(worst {v['max_scale_error_pct']}), {v['mean_vo_fps']} VO frames/s over {v['walks']} walks")
        c = v.get("selfcal")
        if c:
            line += (f"; self-calibrated: scale error {c['mean_scale_error_pct']} % (worst {c['max_scale_error_pct']}), "
                     f"ATE worst {c['max_ate_pct']} %, yaw error {c['mean_yaw_error_deg']} deg, refined {c['refined']}, "
                     f"2-sigma covers {c['two_sigma_covers']}")
        out.append(line)
    return out
