"""The rig's self-calibration (issue 27): the labels' metric scale through the whole pipeline.

Whole synthetic VR180 files (960-px equirect eyes, 12 s at 10 fps), each walk with its own lens
misalignment, through probe and rectify (the stage's own function: its misalignment fit leaves a
residual yaw of a few thousandths of a degree), then the odometry stage's VO with the rig's
self-calibration off and on: the scale error and ATE against the renderer's truth, the refined
yaw against the truth's residual, and whether the stated 2-sigma covers the measured scale
error. Conditions: clean; a camera (25-30 ms rolling shutter, 6-8 ms exposure, exposure and
white-balance steps, a colour gap between the eyes); a streaming re-encode (VP9 at 12 Mb/s for
4K, 2 s keyframes) of 960-px eyes, and of 1920-px eyes (4K-stream size, three walks); the six
walks 48 s long, clean (rectify cuts 60 s clips: a 12 s walk has a quarter of their
observations). Beds are rendered once into data/bench/selfcal2 (cached)."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

# the beds' renders average 2 x 2 rays per pixel (a sensor pixel's area): one ray per pixel aliases
# fine texture differently in the two eyes, and that alone moved the scale by 0.2-0.4 % (see the
# stereo_bias section of benchmarks/README.md); data/bench/selfcal holds the one-ray beds
BEDS = Path("data/bench/selfcal2")
# walk -> (synth settings, the right lens's misalignment XYZ degrees): turns both ways, crowds,
# an s-curve around two obstacles, a straight street, so that nothing is tuned on one walk
WALKS = {
    "turn-41": (dict(preset="walk", seed=41, first_straight_m=4.0), [0.25, -0.35, 0.2]),
    "crowd-42": (dict(preset="crowd", seed=42, first_straight_m=5.0), [0.1, 0.4, -0.15]),
    "left-43": (dict(preset="walk", seed=43, first_straight_m=4.0, mirror=True), [-0.2, 0.2, 0.3]),
    "scurve-44": (dict(preset="walk", seed=44, turn_deg=0.0, detours=[[4.0, 0.8], [10.0, -0.8]]), [0.3, -0.6, 0.1]),
    "crowd-45": (dict(preset="crowd", seed=45, first_straight_m=4.0, mirror=True), [0.0, 0.7, 0.25]),
    "straight-46": (dict(preset="straight", seed=46), [-0.3, -0.25, -0.2]),
}
EYE_COLOUR = [1.04, 1.0, 0.95]
CONDITIONS = {
    "clean": {},
    "camera": dict(rolling_shutter_ms=25.0, exposure_ms=6.0, exposure_samples=3, exposure_steps=3,
                   white_balance_steps=2, eye_colour=EYE_COLOUR),
    "stream": dict(stream_mbps_4k=12.0),
    # the 4K-stream size: 1920-px eyes (one ray a pixel: rectify's view reads the eye at
    # about half its resolution, which averages like the 2 x 2 rays at 960 px, at the same cost)
    "stream1920": dict(stream_mbps_4k=12.0, eye_width=1920, eye_height=1920, pixel_samples=1),
    # a 48 s walk, nearer rectify's 60 s clips than the 12 s beds: four times the observations
    # (the stated sigma should halve); 13-23 min a bed
    "clean48": dict(seconds=48.0),
}
BASE = dict(seconds=12.0, fps=10.0, eye_width=960, eye_height=960, pixel_samples=2)
# the walks of a condition (default every one): a 1920-px stream bed costs twice a 960-px one
CONDITION_WALKS = {"stream1920": ("turn-41", "crowd-42", "scurve-44")}


def walks_of(condition: str) -> tuple[str, ...]:
    return CONDITION_WALKS.get(condition, tuple(WALKS))


def bed(walk: str, condition: str) -> tuple[Path, Path]:
    """Render and rectify one bed if missing; (its clip folder, its ground-truth folder)."""
    from benchmarks.rectify import rectified_bed
    from stereourban.synth.video import SynthConfig

    kw, mis = WALKS[walk]
    name = f"{walk}-{condition}"
    clip_dir = rectified_bed(SynthConfig(**{**BASE, **CONDITIONS[condition]}, **kw, misalignment_deg=mis), BEDS, name)
    return clip_dir, BEDS / f"{name}.gt"


def make_beds(conditions=tuple(CONDITIONS)) -> None:
    for cond in conditions:
        for walk in walks_of(cond):
            t0 = time.perf_counter()
            bed(walk, cond)
            print(f"bed {walk}-{cond}: {time.perf_counter() - t0:.0f} s", flush=True)


def bench(conditions=tuple(CONDITIONS)) -> dict:
    """Every bed (rendered and rectified when missing) with the self-calibration off and on; with
    a rolling shutter, the model on as well (the fit re-timed by the whole readout, the default,
    and re-timing nothing: ``rig_readout_share`` 0)."""
    from stereourban.clips import RectifiedClip

    rows = []
    for cond in conditions:
        for walk in walks_of(cond):
            clip_dir, gt = bed(walk, cond)
            frames = [(t, left, right) for _, t, left, right in RectifiedClip(clip_dir).pairs(gray=True)]
            # the model off, and told the condition's own readout where it has one (the camera's 25
            # ms): the fit re-timed by the whole readout (the default), and re-timing nothing
            for ms in dict.fromkeys([0.0, CONDITIONS[cond].get("rolling_shutter_ms", 0.0)]):
                for cal in (False, True):
                    rows.append({"walk": walk, "condition": cond, **run_clip(clip_dir, gt, cal, ms, frames)})
                if ms:
                    rows.append({"walk": walk, "condition": cond, **run_clip(clip_dir, gt, True, ms, frames, 0.0)})
    return {"beds": dict(BASE, walks={w: {"synth": kw, "misalignment_deg": m} for w, (kw, m) in WALKS.items()},
                         conditions=CONDITIONS), "rows": rows, "summary": summarise(rows)}


def coverage(fits: list[tuple[str, float, float | None]]) -> tuple[int, int, int]:
    """Of fits (status, |scale error| %, stated scale sigma % or None): how many were refined, how
    many state an uncertainty (a kept fit may not), and of those how many have the error within
    their 2-sigma (issue 27 asks for 90 %)."""
    stated = [(a, s) for _, a, s in fits if s is not None]
    return sum(st == "refined" for st, _, _ in fits), len(stated), sum(a <= 2 * s for a, s in stated)


def summarise(rows: list[dict]) -> dict:
    """Per condition, model and calibration: mean / worst |scale| and ATE, the yaw's error against
    the truth, and the share of clips whose stated 2-sigma covers the measured scale error."""
    from stereourban.stages.odometry import OdometryConfig

    default_share = OdometryConfig().rig_readout_share  # only another share is named in the key
    out = {}
    for cond in dict.fromkeys(r["condition"] for r in rows):
        for ms, share in dict.fromkeys((r["model_ms"], r["readout_share"]) for r in rows if r["condition"] == cond):
            for cal in (False, True):
                sel = [r for r in rows if r["condition"] == cond and r["model_ms"] == ms and r["calibrate"] == cal
                       and r["readout_share"] == share]
                if not sel:
                    continue
                retimed = f", the fit re-timed by {share:g}" if ms and share != default_share else ""
                key = f"{cond}{f', model {ms:g} ms' if ms else ''}{retimed}, self-calibration {'on' if cal else 'off'}"
                scale = [abs(r["scale_pct"]) for r in sel]
                rec = {"walks": len(sel), "mean_abs_scale_pct": round(float(np.mean(scale)), 3),
                       "max_abs_scale_pct": round(float(max(scale)), 3),
                       "mean_ate_pct": round(float(np.mean([r["ate_pct_of_length"] for r in sel])), 3),
                       "max_ate_pct": round(float(max(r["ate_pct_of_length"] for r in sel)), 3),
                       "mean_vo_fps": round(float(np.mean([r["vo_fps"] for r in sel])), 1)}
                if cal:
                    yaw = [abs(r["yaw_error_deg"]) for r in sel]
                    refined, stated, covered = coverage([(r["rig"]["status"], a, r["rig"]["scale_sigma_pct"])
                                                         for a, r in zip(scale, sel)])
                    sigmas = [r["rig"]["scale_sigma_pct"] for r in sel if r["rig"]["scale_sigma_pct"] is not None]
                    # the scale's move with the cross-check window's matches (in the stated sigma)
                    matcher = [abs(r["rig"].get("matcher_scale_pct", 0.0)) for r in sel if r["rig"]["status"] == "refined"]
                    rec.update(refined=refined, stated=stated,
                               mean_abs_matcher_scale_pct=round(float(np.mean(matcher)), 3) if matcher else None,
                               mean_abs_yaw_error_deg=round(float(np.mean(yaw)), 5),
                               max_abs_yaw_error_deg=round(float(max(yaw)), 5),
                               mean_scale_sigma_pct=round(float(np.mean(sigmas)), 3) if stated else None,
                               two_sigma_covers=round(covered / stated, 3) if stated else None,
                               mean_rig_s=round(float(np.mean([r["rig_s"] for r in sel])), 2))
                out[key] = rec
    return out


def lines(report: dict) -> list[str]:
    out = []
    for k, v in report.get("summary", {}).items():
        line = (f"selfcal {k}: |scale| {v['mean_abs_scale_pct']} % (worst {v['max_abs_scale_pct']}), "
                f"ATE {v['mean_ate_pct']} % (worst {v['max_ate_pct']}) over {v['walks']} walks")
        if "refined" in v:
            covers = "-" if v["two_sigma_covers"] is None else f"{100 * v['two_sigma_covers']:.0f} %"
            line += (f"; refined {v['refined']}/{v['walks']}, yaw error {v['mean_abs_yaw_error_deg']} deg "
                     f"(worst {v['max_abs_yaw_error_deg']}), 2-sigma covers {covers} of the {v['stated']} that state it "
                     f"(mean sigma {v['mean_scale_sigma_pct']} %, the matchers' share {v.get('mean_abs_matcher_scale_pct')} %), "
                     f"fit {v['mean_rig_s']} s")
        out.append(line)
    return out


if __name__ == "__main__":
    import sys

    make_beds(tuple(sys.argv[1:]) or tuple(CONDITIONS))


def true_residual_deg(clip_dir: Path, gt_dir: Path) -> np.ndarray:
    """The right lens's rotation left after rectify's fit, from the renderer's truth (degrees,
    rotation vector x, y, z): the rectified right view is of R_fit R_true^T (X - B e_x)."""
    from scipy.spatial.transform import Rotation

    from stereourban.clips import RectifiedClip
    from stereourban.geometry.poses import rot_xyz_deg

    R_fit = np.asarray(RectifiedClip(clip_dir).calib["R_right_in_left"], float)
    R_true = rot_xyz_deg(json.loads((gt_dir / "rig.json").read_text())["misalignment_deg_xyz"])
    return np.degrees(Rotation.from_matrix(R_fit @ R_true.T).as_rotvec())


def run_clip(clip_dir: Path, gt_dir: Path, calibrate: bool, rolling_shutter_ms: float = 0.0, frames=None,
             readout_share: float | None = None) -> dict:
    """The odometry stage's VO and (``calibrate``) its rig self-calibration on one bed clip;
    ``readout_share``: the fit's ``rig_readout_share`` (None: the stage's default)."""
    from benchmarks.nuisances import track
    from benchmarks.odometry import accuracy_of
    from stereourban.clips import RectifiedClip
    from stereourban.odometry.stereo_vo import StereoVO
    from stereourban.stages.odometry import OdometryConfig, camera_of, rig_settings

    clip = RectifiedClip(clip_dir)
    cal = clip.calib
    K, row_time = camera_of(cal)
    frames = frames if frames is not None else [(t, left, right) for _, t, left, right in clip.pairs(gray=True)]
    cfg = OdometryConfig(rolling_shutter_ms=rolling_shutter_ms)
    if readout_share is not None:
        cfg = dataclasses.replace(cfg, rig_readout_share=readout_share)
    vo = StereoVO(K, cal["baseline_m"], cfg, row_time=row_time)
    ts, _, lost, vo_s = track(vo, frames)
    row = {"frames": len(ts), "of": len(frames), "lost": lost, "vo_fps": round(len(ts) / vo_s, 1),
           "model_ms": rolling_shutter_ms, "readout_share": cfg.rig_readout_share, "calibrate": calibrate}
    if calibrate:
        fit = vo.self_calibrate(**rig_settings(cfg))
        rec = fit.record()
        truth = true_residual_deg(clip_dir, gt_dir)
        row.update(rig=rec, true_residual_deg=[round(float(v), 6) for v in truth],
                   yaw_error_deg=round(rec["yaw_deg"] - float(truth[1]), 6), rig_s=round(fit.seconds, 2))
    acc = accuracy_of(ts, vo.poses_wc()[: len(ts)], gt_dir / "left.tum")
    # scale_pct: signed, the estimate's length over the truth's minus 1 (evo's Sim(3) scale maps it onto the truth)
    row.update(ate_pct_of_length=round(acc["ate_se3_pct_of_length"], 3), scale_error_pct=round(acc["scale_error_pct"], 3),
               scale_pct=round(100 * (1 / acc["sim3_scale"] - 1), 3), path_length_m=round(acc["path_length_m"], 2))
    return row
