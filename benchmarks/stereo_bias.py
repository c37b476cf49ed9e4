"""Where the VO's scale bias on the pipeline beds comes from (issue 27): its stereo matches.

Beds: selfcal walks rendered without lens misalignment, with the renderer's range maps at every
frame (data/bench/stereo_bias, cached), through probe and rectify like any footage. On each:

- the disparity error of the VO's own stereo matches (LK, its window and cut) against the truth of
  the views as rectified, by true disparity: mean, median, relative (err / d) and the share off by
  more than 0.5 px;
- the VO run with its stereo matches being: its own (``real``); the truth of an exact rig
  (``truth``) or of the rig rectify's lens fit left in the views (``truth_fit``: the fit's own
  residual yaw, since the beds have no misalignment); the
  truth plus 0.3 px of Gaussian noise, kept by the min-disparity cut on the noisy value
  (``noisy_cut_noisy``, what a matcher does) or on the true one (``noisy_cut_true``, no
  selection). The scale errors separate the VO's geometry (``truth``), the selection at the cut
  (``noisy_cut_noisy`` - ``noisy_cut_true``) and the matcher's own errors (``real`` - the noisy runs);
- the VO's matches of its tracked points during its own run, against the truth: the share off by
  0.3 px or more, and the mean error of the rest by the true disparity's fractional part (a
  matcher that locks to the pixel grid errs by a periodic function of it);
- the rig's self-calibration after the VO's own run: free, and with the yaw held at the truth
  (what is left of the scale error once the yaw is right).

Each walk is rendered twice: one ray per pixel, and 2 x 2 rays averaged over the pixel's area
(``pixel_samples``, what a sensor integrates). One ray per pixel aliases fine texture, and the two
eyes alias it differently: on those beds the matches err by up to 0.016 px as a function of
the disparity's fractional part, and that alone is a few tenths of a percent of scale.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np

BEDS = Path("data/bench/stereo_bias")
WALKS = ("turn-41", "crowd-42")
NOISE_PX = 0.3
SEEDS = (0, 1, 2, 3)
BINS = [(0.0, 1.5), (1.5, 3.0), (3.0, 6.0), (6.0, 12.0), (12.0, 100.0)]
SAMPLES = (1, 2)  # rays per pixel side of the renders


def bed(walk: str, samples: int = 1) -> tuple[Path, Path]:
    from benchmarks.rectify import rectified_bed
    from benchmarks.selfcal import BASE, WALKS as SELFCAL
    from stereourban.synth.video import SynthConfig

    kw, _ = SELFCAL[walk]
    name = f"{walk}-depth" + (f"-area{samples}" if samples > 1 else "")
    cfg = SynthConfig(**dict(BASE, pixel_samples=samples), **kw, misalignment_deg=[0.0, 0.0, 0.0],
                      depth_every_s=1.0 / BASE["fps"])
    return rectified_bed(cfg, BEDS, name), BEDS / f"{name}.gt"


class _Truth:
    """The renderer's disparity at left rectified pixels, from the frame's range map: of an
    exact rig, or (``R_res``) of the rig rectify left, whose right view is of R_res (X - B e_x)."""

    def __init__(self, K: np.ndarray, baseline_m: float, eye_px: int, R_res: np.ndarray | None = None):
        from stereourban.geometry.camera import Equirect

        self.K, self.Kinv, self.B = K, np.linalg.inv(K), baseline_m
        self.R = np.eye(3) if R_res is None else R_res
        self.eye = Equirect(eye_px, eye_px, 180.0, 180.0)
        self.range = None

    def disparity(self, uv: np.ndarray) -> np.ndarray:
        ray = np.c_[uv, np.ones(len(uv))] @ self.Kinv.T
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        e = self.eye.project(ray)
        h, w = self.range.shape
        ui = np.clip(np.round(e[:, 0]).astype(int), 0, w - 1)
        vi = np.clip(np.round(e[:, 1]).astype(int), 0, h - 1)
        X = ray * self.range[vi, ui][:, None]  # inf (sky) -> disparity 0
        with np.errstate(invalid="ignore"):
            p = (X - np.array([self.B, 0.0, 0.0])) @ self.R.T @ self.K.T
            u_r = np.where(np.isfinite(X[:, 2]), p[:, 0] / p[:, 2], uv[:, 0])
        return uv[:, 0] - u_r



def _load_range(gt: Path, frame_index: int) -> np.ndarray:
    return np.load(gt / "depth" / f"{frame_index:06d}.npz")["left"].astype(np.float32)


def match_errors(frames, K, baseline_m, gt: Path, R_res: np.ndarray) -> dict:
    """The VO's stereo matches of fresh corners on every 10th frame against the truth of the
    views as rectified (their rig's residual rotation ``R_res`` included), by bin."""
    from stereourban.odometry.stereo_vo import StereoVO
    from stereourban.stages.odometry import OdometryConfig

    vo, truth = StereoVO(K, baseline_m, OdometryConfig()), _Truth(K, baseline_m, 960, R_res)
    d_true, err = [], []
    for fi, _, left, right in frames[::10]:
        truth.range = _load_range(gt, fi)
        uv = vo._detect(left, np.zeros((0, 2)))
        uv_r, ok = vo._stereo(left, right, uv)
        dt = truth.disparity(uv[ok])
        d_true.append(dt)
        err.append((uv[ok, 0] - uv_r[ok, 0]) - dt)  # measured minus true
    d_true, err = np.concatenate(d_true), np.concatenate(err)
    fin = np.isfinite(d_true) & (d_true > 0)  # not the sky
    d_true, err = d_true[fin], err[fin]
    out = []
    for lo, hi in BINS:
        sel = (d_true >= lo) & (d_true < hi)
        if sel.sum() >= 10:
            e = err[sel]
            out.append({"d_px": [lo, hi], "n": int(sel.sum()), "mean_px": round(float(e.mean()), 4),
                        "median_px": round(float(np.median(e)), 4),
                        "median_rel_pct": round(float(100 * np.median(e / d_true[sel])), 3),
                        "over_half_px_pct": round(float(100 * np.mean(np.abs(e) > 0.5)), 1)})
    return {"matches": int(len(err)), "bins": out}


def vo_with(frames, K, baseline_m, row_time, gt: Path, matches: str, seed: int = 0, R_res=None,
            calibrate: bool = False) -> dict:
    """The stage's VO with its stereo matches as ``matches`` says (see the module's docstring);
    ``R_res``: the rig the true matches are of (default: exact). With its own matches, the
    tracked points' matches against the truth (``tracked``); ``calibrate``: then the rig's
    self-calibration, free and with the yaw held at the truth's (``R_res``)."""
    from benchmarks.odometry import accuracy_of
    from stereourban.odometry.stereo_vo import StereoVO
    from stereourban.stages.odometry import OdometryConfig, rig_settings

    cfg = OdometryConfig()
    vo = StereoVO(K, baseline_m, cfg, row_time=row_time)
    truth = _Truth(K, baseline_m, 960, R_res)
    rng = np.random.default_rng(seed)

    def stereo(left, right, uv, z=None):
        if len(uv) == 0:
            return np.zeros((0, 2)), np.zeros(0, bool)
        d_true = truth.disparity(uv)
        d = d_true + (rng.normal(0.0, NOISE_PX, len(uv)) if matches.startswith("noisy") else 0.0)
        kept = d_true if matches == "noisy_cut_true" else d
        ok = np.isfinite(d) & (kept > vo.s.min_disparity_px) & (d < 0.5 * left.shape[1])
        return uv - np.c_[np.where(np.isfinite(d), d, 0.0), np.zeros(len(uv))], ok

    seen = []  # (measured, true disparity) of the tracked points' matches the VO kept
    own = vo._stereo

    def recorded(left, right, uv, z=None):
        uv_r, ok = own(left, right, uv, z)
        if z is not None and ok.any():
            seen.append(np.c_[uv[ok, 0] - uv_r[ok, 0], truth.disparity(uv[ok])])
        return uv_r, ok

    vo._stereo = recorded if matches == "real" else stereo
    times = []
    for fi, t, left, right in frames:
        truth.range = _load_range(gt, fi)
        res = vo.process(left, right, t)
        if res.skipped:
            continue
        if not res.ok:
            break
        times.append(t)
    acc = accuracy_of(times, vo.poses_wc()[: len(times)], gt / "left.tum")
    out = {"frames": len(times), "scale_pct": round(100 * (1 / acc["sim3_scale"] - 1), 3),
           "ate_pct_of_length": round(acc["ate_se3_pct_of_length"], 3)}
    if seen:
        out["tracked"] = phase_errors(np.concatenate(seen))
    if calibrate:
        from scipy.spatial.transform import Rotation

        true_w = Rotation.from_matrix(np.eye(3) if R_res is None else R_res).as_rotvec()
        held = dict(prior_mean=true_w, prior_deg=1e-6, refined_ratio=2.0)  # the yaw as good as known
        for name, extra in (("selfcal", {}), ("selfcal_true_yaw", held)):
            fitted = copy.deepcopy(vo)  # each fit from the VO's own segment (a refined fit moves it)
            fit = fitted.self_calibrate(**{**rig_settings(cfg), **extra})
            a = accuracy_of(times, fitted.poses_wc()[: len(times)], gt / "left.tum")
            out[name] = {"status": fit.status, "scale_pct": round(100 * (1 / a["sim3_scale"] - 1), 3),
                         "ate_pct_of_length": round(a["ate_se3_pct_of_length"], 3),
                         "yaw_error_deg": round(float(np.degrees(fit.rotvec[1] - true_w[1])), 5),
                         "yaw_sigma_deg": round(float(fit.sigma_deg[1]), 5),
                         "scale_sigma_pct": None if not np.isfinite(fit.scale_sigma_pct) else round(fit.scale_sigma_pct, 3)}
    return out


def phase_errors(d: np.ndarray, cut_px: float = 0.3) -> dict:
    """Matches (measured, true disparity) (N, 2), over 1.5 px true: the share off by ``cut_px``
    or more, and the mean error of the others in ten bins of the true disparity's fraction."""
    d = d[np.isfinite(d[:, 1]) & (d[:, 1] > 1.5)]
    e = d[:, 0] - d[:, 1]
    inl = np.abs(e) < cut_px
    frac = d[:, 1] % 1.0
    by = [round(float(e[inl & (frac >= k / 10) & (frac < (k + 1) / 10)].mean()), 4) for k in range(10)]
    return {"matches": int(len(e)), "off_pct": round(float(100 * np.mean(~inl)), 1),
            "inlier_mean_px": round(float(e[inl].mean()), 4), "inlier_sd_px": round(float(e[inl].std()), 4),
            "mean_by_fraction_px": by, "fraction_swing_px": round(float(max(by) - min(by)), 4)}


def bench(walks=WALKS, samples=SAMPLES) -> dict:
    from scipy.spatial.transform import Rotation

    from benchmarks.selfcal import true_residual_deg
    from stereourban.clips import RectifiedClip
    from stereourban.stages.odometry import camera_of

    rows = []
    for walk, n in ((w, n) for n in samples for w in walks):
        clip_dir, gt = bed(walk, n)
        clip = RectifiedClip(clip_dir)
        cal = clip.calib
        K, row_time = camera_of(cal)
        frames = list(clip.pairs(gray=True))
        residual_deg = true_residual_deg(clip_dir, gt)  # the beds have no misalignment: the fit's own
        R_res = Rotation.from_rotvec(np.radians(residual_deg)).as_matrix()
        yaw = float(residual_deg[1])
        row = {"walk": walk, "pixel_samples": n, "fit_yaw_deg": round(yaw, 5),
               "matches": match_errors(frames, K, cal["baseline_m"], gt, R_res)}
        row["real"] = vo_with(frames, K, cal["baseline_m"], row_time, gt, "real", R_res=R_res, calibrate=True)
        row["truth"] = vo_with(frames, K, cal["baseline_m"], row_time, gt, "truth")
        row["truth_fit"] = vo_with(frames, K, cal["baseline_m"], row_time, gt, "truth", R_res=R_res)
        for m in ("noisy_cut_noisy", "noisy_cut_true"):  # a noise draw moves the scale by tenths of a percent
            runs = [vo_with(frames, K, cal["baseline_m"], row_time, gt, m, seed) for seed in SEEDS]
            sc = [r["scale_pct"] for r in runs]
            row[m] = {"scale_pct": round(float(np.mean(sc)), 3), "scale_pct_std": round(float(np.std(sc)), 3),
                      "runs": runs}
        rows.append(row)
    return {"noise_px": NOISE_PX, "seeds": list(SEEDS), "pixel_samples": list(samples), "rows": rows}
