"""Stereo visual odometry on rectified pairs (OpenCV), metric from the known baseline.

Per frame: features tracked from the previous left view (pyramidal LK, forward-backward
checked) give 2-D/3-D matches with the map; PnP with RANSAC, then Levenberg-Marquardt on
the inliers, gives the pose; outliers (movers, mismatches) leave the map. Keyframes (every
``keyframe_every`` frames, or when few tracks are left, or after enough motion) add features
in empty grid cells, matched into the right view along the row and triangulated with the
baseline, and trigger a windowed stereo bundle adjustment of the recent keyframes
(``ba.py``). Frames between keyframes keep their pose relative to their keyframe, so the
adjustment carries over to them. When tracking fails the caller ends the segment.

Poses are camera-to-world (OpenCV axes) in the segment's world frame: its first left camera.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ..config import setting
from ..geometry.poses import invert_pose as _inv
from ..video.image import match_brightness, sharpness, track_lk as _lk
from .anchor import Anchors
from .ba import bundle_adjust, motion_at, refine_pose
from .rolling_shutter import equirect_row_time, exp_twist, log_twist, motion_along
from .rig import RigFit, self_calibrate

# LK pyramid levels above the image where the start is predicted: tracking from the constant-
# velocity pose (a turn's surprise is tens of pixels), stereo from the map's depth (a pixel or
# two). Without a prediction (new corners' stereo) LK's default 3. Each level costs ~15 %.
LEVELS_TRACK, LEVELS_STEREO = 2, 1
# the self-calibration takes its own window's stereo match where it is within this of the VO's (px)
AGREE_PX = 1.0


def _window_or_off(v: int) -> str:
    return "" if v == 0 or v >= 5 else "0 (off) or a window of 5 px or more"


@dataclass
class VOSettings:
    """The stereo VO's settings; ``[odometry]`` in the pipeline config holds them (OdometryConfig
    extends this class), so every one of them can be set from TOML."""

    features: int = setting(800, at_least=8)  # target number of tracked features, spread over the grid
    # Lucas-Kanade window side (px) for tracking and stereo: 15 measured as accurate as 21 on the
    # benchmark's walks and a fifth faster
    lk_window: int = setting(15, at_least=5, at_most=41)
    grid: list[int] = setting(factory=lambda: [8, 6], at_least=1)  # feature buckets (columns, rows)
    min_disparity_px: float = setting(1.0, above=0)  # stereo points nearer than f * B / this only
    pnp_reproj_px: float = setting(1.5, above=0)  # RANSAC inlier threshold
    min_inliers: int = setting(30, at_least=4)  # fewer PnP inliers: tracking lost, the segment ends
    min_inlier_ratio: float = setting(0.3, at_least=0, at_most=1)  # PnP inliers of the tracked points below this: tracking lost
    keyframe_every: int = setting(3, at_least=1)  # frames between keyframes (at most); each keyframe runs the BA
    keyframe_min_tracked: int = setting(250, at_least=0)  # or when fewer tracks are left
    keyframe_max_translation_m: float = setting(0.4, above=0)  # or when the camera moved this far
    bundle_adjustment: bool = True  # windowed stereo BA of the recent keyframes (odometry/ba.py)
    # the rig's self-calibration sees the segment this often (s): a frame between keyframes this
    # long after the last one seen adds its tracked points' stereo matches to it (not to the
    # windowed BA). Keyframes every 3 frames are 3.3 Hz on rectify's 10 Hz clips, 10 Hz at 30 Hz:
    # the yaw's standard deviation falls with the observations (0.0018 -> 0.0009 degrees on the
    # benchmark's 12 s walks at 10 Hz)
    rig_observe_s: float = setting(0.1, at_least=0)
    # the self-calibration's own stereo matches, with an LK window this size, where they are
    # within 1 px (AGREE_PX) of the VO's (the VO's elsewhere; the VO keeps lk_window either way). A
    # window that takes in a nearer surface or a slant leans its match toward them, and the fit
    # reads that as a yaw: on the benchmark's clean 12 s walks (renders averaging 2 x 2 rays a
    # pixel) the yaw's error is 0.0017 degrees on average with the VO's 15 px matches, 0.0007
    # with 9 px ones (the sample's one-ray renders alias, and there 9 px is the worse)
    rig_stereo_window: int = setting(9, at_least=5, at_most=41)
    # those matches are made on both views upsampled twice (pyrUp; a window of 2 w + 1 there): LK
    # interpolates its window bilinearly, which leans a match by 0.02-0.04 px with where it falls
    # between pixels (more than 0.001 degrees of yaw); twice upsampled, a quarter of that or less
    # on views as soft as a lens makes them (one-ray renders, which alias, lean as much the other
    # way). On the benchmark's clean 12 s walks the worst scale error went from 0.155 to 0.114 %.
    # 1: at the views' size
    rig_stereo_upsample: int = setting(2, at_least=1, at_most=2)
    # a second stereo window (default the VO's own matches): the fit's solution re-weighed with
    # its matches of the same observations (one linear step), and how far the scale moves joins
    # the stated uncertainty (odometry/rig.py): which window leans less is not known for a clip,
    # and the noise's covariance holds none of it. 0, or the fit's own window: no cross-check
    rig_check_window: int = setting(15, at_least=0, at_most=41, rule=_window_or_off)
    ba_window: int = setting(6, at_least=2)  # keyframes in the window (the oldest is held fixed)
    # the sensor's readout (top row to bottom row), ms; 0 = a global shutter. Each feature is then
    # seen at its row's time through the frame's motion (first order) in the pose and the BA
    rolling_shutter_ms: float = setting(0.0, at_least=0, at_most=100)
    # the share of that readout by which the rig's self-calibration moves each observation to its
    # row's time (the VO's own pose and BA always take all of it; 0: the fit starts from the VO's
    # rolling-shutter poses and points and re-times nothing). On exact observations the whole
    # readout is right. On the benchmark's measured ones the yaw comes out +0.0005 to +0.0024
    # degrees off with it (the scale low) on nearly every rolling-shutter walk, and the share that
    # zeroes the yaw scatters from 0 to above 1 by walk (benchmarks/README.md, "The fit's readout
    # share"): 0 never did worse than no model on the camera beds but left the direct views'
    # 30 ms readout 0.9-1.2 % of scale off, where 1 is within 0.23 %. Either way the stated
    # uncertainty holds how far half the readout moves the fit
    rig_readout_share: float = setting(1.0, at_least=0, at_most=1)
    # a left view whose sharpness (variance of the Laplacian) falls below this share of the recent
    # frames' median is too blurred to track: skipped, with the reason in the quality CSV (0: never)
    blur_reject_ratio: float = setting(0.35, at_least=0, at_most=0.95)
    # each track held to the patch of the frame that created it through an affine warp
    # (odometry/anchor.py): chained frame-to-frame LK slides along the surface as the patch grows,
    # and the rig's self-calibration reads a slide as a yaw. 6-8 ms a frame it refines, at 800 tracks
    track_anchor: bool = True


@dataclass
class FrameResult:
    ok: bool
    reason: str = ""
    skipped: bool = False  # not tracked (too blurred), the segment goes on
    tracked: int = 0
    inliers: int = 0
    reproj_px: float = float("nan")
    keyframe: bool = False


@dataclass
class _Keyframe:
    frame: int
    T_cw: np.ndarray
    ids: np.ndarray
    uv_l: np.ndarray
    uv_r: np.ndarray
    has_r: np.ndarray
    twist: np.ndarray  # the camera's motion at the keyframe (rad/s, m/s, camera frame)
    tau: np.ndarray  # each observation's row time, seconds from the frame's pose
    new: tuple = ()  # (ids, left px, right px) of the stereo points triangulated here
    extra: bool = False  # a frame between keyframes seen by the rig's self-calibration only
    # the self-calibration's own right matches by LK window (rig_stereo_window, rig_check_window):
    # window -> (right px, matched): the window's match where within AGREE_PX of the VO's, else
    # the VO's, for the observations the VO matched (has_r); the VO's own (lk_window): uv_r, has_r
    matches: dict = field(default_factory=dict)


class StereoVO:
    def __init__(self, K: np.ndarray, baseline_m: float, settings: VOSettings | None = None, row_time=None,
                 fps: float = 30.0):
        """``row_time``: pixel (N, 2) -> readout fraction (``grid_row_time`` of the clip's calib),
        default the equirect eye's; ``fps``: the frame rate for frames given without a time."""
        self.K, self.B = np.asarray(K, float), float(baseline_m)
        self.s = settings or VOSettings()
        self.readout = self.s.rolling_shutter_ms / 1000.0
        self.row_time = row_time or equirect_row_time(self.K)
        self.fps = fps
        self.twist = np.zeros(6)  # the camera's latest motion (frame-to-frame, per second)
        self.history: list[tuple[float, np.ndarray]] = []  # (time, T_cw) of the last frames tracked
        self.sharp: list[float] = []  # sharpness of recent tracked frames
        self.skipped_run = 0  # frames skipped in a row as blurred
        self.points = np.zeros((0, 3))  # landmarks, world frame
        self.track_ids = np.zeros(0, int)
        self.track_uv = np.zeros((0, 2), np.float32)
        self.anchors = Anchors.empty()  # the tracks' first patches, row for row (track_anchor)
        self.keyframes: list[_Keyframe] = []
        self.extra: list[_Keyframe] = []  # frames between keyframes for the self-calibration (T_cw unused: self.rel)
        # (OdometryConfig's switch; a bare VOSettings has none and records them)
        self.calibrating = getattr(self.s, "self_calibrate", True)
        self.observe = self.s.rig_observe_s > 0 and self.calibrating
        self.kf_of_frame: list[int] = []  # per frame: its reference keyframe's index
        self.times: list[float] = []  # per frame: its time (s)
        self.seen_t = -np.inf  # the time of the latest keyframe or observed frame between keyframes
        self.rel: list[np.ndarray] = []  # per frame: T_cw(frame) relative to its keyframe's T_cw
        self.prev_left: np.ndarray | None = None
        self.last_T_cw = np.eye(4)

    # ------------------------------------------------------------------ stereo features
    def _stereo(self, left: np.ndarray, right: np.ndarray, uv: np.ndarray, z: np.ndarray | None = None,
                win: int | None = None, fb_px: float | None = 0.5):
        """Right-view matches of left pixels along the row; (uv_r, ok). ``z``: the depths the map
        predicts (tracked points), whose disparity puts LK's start within a pixel or two; ``win``:
        LK's window (default ``lk_window``); ``fb_px``: LK's forward-backward check (``track_lk``;
        None: none, for matches that must agree with others anyway)."""
        if len(uv) == 0:
            return np.zeros((0, 2)), np.zeros(0, bool)
        win = win or self.s.lk_window
        if z is None:
            uv_r, ok = _lk(left, right, uv, win=win, fb_px=fb_px)
        else:
            guess = uv - np.stack([self.K[0, 0] * self.B / np.maximum(z, 1e-3), np.zeros(len(uv))], 1)
            uv_r, ok = _lk(left, right, uv, guess=guess, levels=LEVELS_STEREO, win=win, fb_px=fb_px)
        return uv_r, ok & self._along_row(uv, uv_r, left.shape[1])

    def _along_row(self, uv: np.ndarray, uv_r: np.ndarray, width: int) -> np.ndarray:
        """Which right matches ``uv_r`` of left pixels ``uv`` a rectified pair allows: on the
        row (within 0.7 px), over ``min_disparity_px`` and under half the view's ``width``."""
        d = uv[:, 0] - uv_r[:, 0]
        return (np.abs(uv[:, 1] - uv_r[:, 1]) < 0.7) & (d > self.s.min_disparity_px) & (d < 0.5 * width)

    def _triangulate(self, uv: np.ndarray, uv_r: np.ndarray) -> np.ndarray:
        """Points in the camera of their rows' time. Both eyes read a row at the same time, so a
        stereo pair triangulates exactly there, at most a few centimetres from the frame's (middle
        row's) camera. A keyframe's new points are moved to its pose by its motion at once (the
        backward difference, ``_place_new``), and again once the next frame gives that motion as a
        central difference (``_step_twist``). Returns (N, 3) points from left pixels ``uv`` and
        their right matches ``uv_r`` (rectified: disparity along x only, > 0)."""
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        z = fx * self.B / (uv[:, 0] - uv_r[:, 0])
        return np.stack([(uv[:, 0] - cx) * z / fx, (uv[:, 1] - cy) * z / fy, z], axis=1)

    def _predict(self, T_cw: np.ndarray) -> np.ndarray:
        """Where the tracked landmarks fall in a camera at ``T_cw`` (their last pixel where behind it)."""
        Xc = self.points[self.track_ids] @ T_cw[:3, :3].T + T_cw[:3, 3]
        z = np.maximum(Xc[:, 2], 1e-3)
        uv = np.stack([self.K[0, 0] * Xc[:, 0] / z + self.K[0, 2], self.K[1, 1] * Xc[:, 1] / z + self.K[1, 2]], 1)
        bad = (Xc[:, 2] < 0.1) | ~np.isfinite(uv).all(1)
        uv[bad] = self.track_uv[bad]
        return uv

    def _tau(self, uv: np.ndarray) -> np.ndarray:
        """Row times (s from the frame's pose) of pixels."""
        if self.readout <= 0 or len(uv) == 0:
            return np.zeros(len(uv))
        return self.readout * self.row_time(uv)

    def _detect(self, left: np.ndarray, existing: np.ndarray) -> np.ndarray:
        """New corners away from existing tracks, at most an even share per grid cell (one
        detection pass; corners come strongest first, so each cell keeps its best)."""
        h, w = left.shape
        gx, gy = self.s.grid
        per_cell = max(4, self.s.features // (gx * gy))
        mask = np.full((h, w), 255, np.uint8)
        for u, v in existing.astype(int).tolist():
            cv2.circle(mask, (u, v), 8, 0, -1)
        p = cv2.goodFeaturesToTrack(left, maxCorners=4 * self.s.features, qualityLevel=0.001, minDistance=7,
                                    mask=mask, blockSize=7)
        if p is None:
            return np.zeros((0, 2), np.float32)
        p = p.reshape(-1, 2)
        cell = (np.minimum(p[:, 0] * gx // w, gx - 1) * gy + np.minimum(p[:, 1] * gy // h, gy - 1)).astype(int)
        have = np.zeros(gx * gy, int)
        if len(existing):
            ec = (np.clip(existing[:, 0] * gx // w, 0, gx - 1) * gy + np.clip(existing[:, 1] * gy // h, 0, gy - 1)).astype(int)
            have += np.bincount(ec, minlength=gx * gy)
        keep = np.zeros(len(p), bool)
        for i, c in enumerate(cell):
            if have[c] < per_cell:
                keep[i] = True
                have[c] += 1
        # no sub-pixel corner refinement: LK follows the patch wherever it is centred, and the
        # stereo match and the landmark come from that same centre (it cost 4 ms a keyframe)
        return np.ascontiguousarray(p[keep], np.float32)

    def _add_keyframe(self, frame: int, T_cw: np.ndarray, left: np.ndarray, right: np.ndarray) -> None:
        rn = match_brightness(right, left)
        z = self.points[self.track_ids] @ T_cw[2, :3] + T_cw[2, 3]
        uv_r, ok_r = self._stereo(left, rn, self.track_uv, z)
        new_uv = self._detect(left, self.track_uv)
        nr, ok_n = self._stereo(left, rn, new_uv)
        new_uv, nr = new_uv[ok_n], nr[ok_n]
        if len(new_uv):
            Xc = self._triangulate(new_uv, nr)
            T_wc = _inv(T_cw)
            Xw = Xc @ T_wc[:3, :3].T + T_wc[:3, 3]
            ids = np.arange(len(self.points), len(self.points) + len(Xw))
            self.points = np.vstack([self.points, Xw])
            self.track_ids = np.concatenate([self.track_ids, ids])
            self.track_uv = np.vstack([self.track_uv, new_uv]).astype(np.float32)
            if self.s.track_anchor:
                self.anchors = self.anchors.join(Anchors.of(left, new_uv))
            uv_r = np.vstack([uv_r, nr])
            ok_r = np.concatenate([ok_r, np.ones(len(ids), bool)])
        uv_l = self.track_uv.astype(float).copy()
        self.keyframes.append(_Keyframe(frame, T_cw.copy(), self.track_ids.copy(), uv_l,
                                        np.where(ok_r[:, None], uv_r, 0.0), ok_r.copy(), self.twist.copy(),
                                        self._tau(uv_l), (ids, new_uv, nr) if len(new_uv) else ()))
        self._fit_matches(self.keyframes[-1], T_cw, left, rn)
        self._place_new(self.keyframes[-1])  # with the backward difference; again once the next frame is in

    def _add_extra(self, frame: int, T_cw: np.ndarray, left: np.ndarray, right: np.ndarray) -> None:
        """A frame's tracked points matched into its right view for the self-calibration."""
        z = self.points[self.track_ids] @ T_cw[2, :3] + T_cw[2, 3]
        rn = match_brightness(right, left)
        uv_r, ok_r = self._stereo(left, rn, self.track_uv, z)
        uv_l = self.track_uv.astype(float).copy()
        self.extra.append(_Keyframe(frame, T_cw.copy(), self.track_ids.copy(), uv_l, np.where(ok_r[:, None], uv_r, 0.0),
                                    ok_r.copy(), self.twist.copy(), self._tau(uv_l), extra=True))
        self._fit_matches(self.extra[-1], T_cw, left, rn)

    def _fit_windows(self) -> list[int]:
        """The LK windows the self-calibration matches with beyond the VO's own: its own
        (``rig_stereo_window``) and its cross-check's (``rig_check_window``)."""
        if not self.calibrating:
            return []
        wins = [self.s.rig_stereo_window] + ([self.s.rig_check_window] if self.s.rig_check_window else [])
        return [w for w in dict.fromkeys(wins) if w != self.s.lk_window]

    def _stereo_up(self, big: tuple[np.ndarray, np.ndarray], kf: _Keyframe, win: int) -> tuple[np.ndarray, np.ndarray]:
        """The right matches of ``kf``'s left pixels that the VO matched, made on the views
        upsampled twice (``big``: pyrUp's, where the view's pixel x is at 2 x) with a window of
        2 ``win`` + 1 from the VO's match; (uv_r (N, 2), ok (N,)), the VO's match where none."""
        uv_r, ok = kf.uv_r.astype(np.float64).copy(), np.zeros(len(kf.uv_r), bool)
        m = np.flatnonzero(kf.has_r)
        if len(m) == 0:
            return uv_r, ok
        got, ok_m = _lk(*big, 2.0 * kf.uv_l[m], guess=2.0 * kf.uv_r[m], levels=0, win=2 * win + 1, fb_px=None)
        uv_r[m] = got / 2.0
        ok[m] = ok_m & self._along_row(kf.uv_l[m], uv_r[m], big[0].shape[1] // 2)
        return uv_r, ok

    def _fit_matches(self, kf: _Keyframe, T_cw: np.ndarray, left: np.ndarray, right: np.ndarray) -> None:
        """The self-calibration's own right matches of a keyframe's (or observed frame's) points,
        with each of its windows (``_fit_windows``): on the views upsampled twice from the VO's
        match (``rig_stereo_upsample``), else from the disparity the map predicts. Where one is
        missing or more than ``AGREE_PX`` from the VO's match, the VO's serves (a gap that
        large is a mismatch of one of the two, not a window's lean, and a fit on every small
        window's match took the sample's noisier one-ray renders 0.5 % off)."""
        wins = self._fit_windows()
        if not wins:
            return
        up = self.s.rig_stereo_upsample > 1
        # twice upsampled, each match starts from the VO's (within a pixel: no pyramid needed)
        big = (cv2.pyrUp(left), cv2.pyrUp(right)) if up else None
        z = None if up else self.points[kf.ids] @ T_cw[2, :3] + T_cw[2, 3]
        for win in wins:  # (no forward-backward check: each must agree with the VO's checked match)
            uv_r, ok = self._stereo_up(big, kf, win) if up else self._stereo(left, right, kf.uv_l, z, win=win, fb_px=None)
            agree = ok & kf.has_r & (np.abs(uv_r - kf.uv_r).max(axis=1) <= AGREE_PX)
            kf.matches[win] = (np.where(agree[:, None], uv_r, kf.uv_r), kf.has_r)

    def observations(self, kfs: list[_Keyframe], window: int | None = None):
        """The keyframes' observations as the adjustments take them: the points' ids, and per
        observation its keyframe, point (index into the ids) and pixels. ``window``: the right
        matches of that LK window where a frame has them (the VO's own elsewhere). Their
        rolling-shutter motions: ``_motion`` (the windowed BA), ``rig_motion`` (the fit)."""
        ids = np.unique(np.concatenate([k.ids for k in kfs]))
        of = np.concatenate([np.full(len(k.ids), f) for f, k in enumerate(kfs)])
        op = np.concatenate([np.searchsorted(ids, k.ids) for k in kfs])
        ur, hr = self._right(kfs, window)
        return ids, of, op, np.concatenate([k.uv_l for k in kfs]), ur, hr

    @staticmethod
    def _right(kfs: list[_Keyframe], window: int | None) -> tuple[np.ndarray, np.ndarray]:
        """The frames' right matches with LK window ``window`` where they have them, stacked."""
        got = [k.matches.get(window, (k.uv_r, k.has_r)) for k in kfs]
        return np.concatenate([g[0] for g in got]), np.concatenate([g[1] for g in got])

    def _motion(self, kfs: list[_Keyframe]):
        """Each observation's rolling-shutter motion (``motion_at``), in ``observations``' order,
        from its frame's twist (what the VO knows so far); None with a global shutter."""
        if self.readout <= 0:
            return None
        return motion_at(np.concatenate([np.broadcast_to(k.twist, (len(k.ids), 6)) for k in kfs]),
                         np.concatenate([k.tau for k in kfs]))

    def _bundle_adjust(self) -> None:
        kfs = self.keyframes[-self.s.ba_window:]
        if len(kfs) < 2:
            return
        ids, of, op, ul, ur, hr = self.observations(kfs)
        poses, X, err = bundle_adjust(self.K, self.B, np.stack([k.T_cw for k in kfs]), self.points[ids], of, op,
                                      ul, ur, hr, motion=self._motion(kfs))
        for k, T in zip(kfs, poses):
            k.T_cw = T
        self.points[ids] = X
        bad = np.unique(op[err > 3.0 * self.s.pnp_reproj_px])
        if len(bad):  # observations the adjustment could not explain (movers): drop those landmarks' tracks
            keep = ~np.isin(self.track_ids, ids[bad])
            self.track_ids, self.track_uv = self.track_ids[keep], self.track_uv[keep]
            if self.s.track_anchor:
                self.anchors = self.anchors.take(keep)

    # ------------------------------------------------------------------ per frame
    def _blurred(self, left: np.ndarray) -> str:
        """Why ``left`` is too blurred to track ("" if it is not), against the recent frames."""
        if self.s.blur_reject_ratio <= 0:
            return ""
        sh = sharpness(left)
        recent = self.sharp[-30:]
        # a few frames in a row at most: after that the scene itself changed (a plain wall), not the blur
        if len(recent) >= 5 and sh < self.s.blur_reject_ratio * float(np.median(recent)) and self.skipped_run < 2:
            self.skipped_run += 1
            return f"blurred: sharpness {sh:.3f}, {sh / float(np.median(recent)):.0%} of the recent frames' median"
        self.skipped_run = 0
        self.sharp.append(sh)
        return ""

    def _refine(self, T_cw: np.ndarray, obj: np.ndarray, img: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The rolling-shutter pose: each match seen at its row's time through the frame's motion,
        which is itself the backward difference to the last pose, so it is re-derived from the pose
        at every step of the refinement. Returns the pose and the matches' reprojection errors (px)."""
        tau = self._tau(img)
        t_prev, T_prev = self.history[-1]
        dt = max(t - t_prev, 1e-6)
        T_cw, err = refine_pose(self.K, T_cw, obj, img, lambda T: motion_at(log_twist(T @ _inv(T_prev), dt), tau))
        self.twist = log_twist(T_cw @ _inv(T_prev), dt)
        return T_cw, err

    def _step_twist(self) -> None:
        """Once the frame after a keyframe (or after a frame observed for the self-calibration) is
        tracked, that frame's motion becomes the central difference of its neighbours' poses (the
        backward one lags by half a frame: in a turn at 10 Hz that is most of the rolling shutter's
        error)."""
        prev = len(self.kf_of_frame) - 1
        kf = self.keyframes[-1]
        if kf.frame != prev and self.extra and self.extra[-1].frame == prev:
            kf = self.extra[-1]
        if self.readout <= 0 or len(self.history) < 3 or kf.frame != prev:
            return
        (t0, T0), _, (t2, T2) = self.history[-3:]
        kf.twist = log_twist(T2 @ _inv(T0), max(t2 - t0, 1e-6))
        self._place_new(kf)

    def _place_new(self, kf: _Keyframe) -> None:
        """A keyframe's new stereo points, moved from their rows' times to its pose by its motion."""
        if self.readout <= 0 or not kf.new:
            return
        ids, uv, uv_r = kf.new
        Rd, td = motion_at(kf.twist, self._tau(uv))
        Xc = ((self._triangulate(uv, uv_r) - td)[:, None, :] @ Rd)[:, 0, :]  # Rd^T (Y - td)
        T_wc = _inv(kf.T_cw)
        self.points[ids] = Xc @ T_wc[:3, :3].T + T_wc[:3, 3]

    def process(self, left: np.ndarray, right: np.ndarray, t: float | None = None) -> FrameResult:
        """Track one rectified pair (gray); ``t``: its time in seconds (default frame / fps)."""
        frame = len(self.kf_of_frame)
        t = frame / self.fps if t is None else float(t)
        if frame == 0:
            self.prev_left = left
            self.sharp.append(sharpness(left))
            self._add_keyframe(0, np.eye(4), left, right)
            if len(self.track_ids) < self.s.min_inliers:
                return FrameResult(False, f"only {len(self.track_ids)} stereo features at the start")
            self.kf_of_frame.append(0)
            self.times.append(t)
            self.seen_t = t
            self.rel.append(np.eye(4))
            self.history.append((t, np.eye(4)))
            return FrameResult(True, tracked=len(self.track_ids), inliers=len(self.track_ids), reproj_px=0.0, keyframe=True)
        why = self._blurred(left)
        if why:
            return FrameResult(False, why, skipped=True)
        prev = self.prev_left
        if abs(float(left.mean()) / max(float(prev.mean()), 1.0) - 1) > 0.02:  # an exposure step: LK wants constancy
            prev = match_brightness(prev, left)
        t_prev = self.history[-1][0]
        guess = exp_twist(self.twist, t - t_prev) @ self.last_T_cw  # constant velocity
        uv, ok = _lk(prev, left, self.track_uv, guess=self._predict(guess), levels=LEVELS_TRACK, win=self.s.lk_window)
        okidx = np.flatnonzero(ok)
        ids, uv = self.track_ids[okidx], uv[okidx]
        # each track where its first patch is (the chained LK gives the start), on the frames the
        # adjustments see: a keyframe by count, or a frame the self-calibration observes (every
        # frame of rectify's 10 Hz clips; a third of them at 30 Hz). A keyframe by its tracks or
        # its motion, known only after the pose, is refined then (below)
        by_count = frame - self.keyframes[-1].frame >= self.s.keyframe_every  # a keyframe whatever the pose
        due = self.observe and t - self.seen_t >= self.s.rig_observe_s - 1e-6  # the self-calibration's turn
        anchors = None
        if self.s.track_anchor and (by_count or due):
            uv, anchors, _ = self.anchors.take(okidx).refine(left, uv)
        if len(ids) < self.s.min_inliers:
            return FrameResult(False, f"tracking lost: {len(ids)} features tracked", tracked=len(ids))
        rvec, _ = cv2.Rodrigues(guess[:3, :3])
        tvec = guess[:3, 3].reshape(3, 1).copy()
        obj, img = self.points[ids].astype(np.float64), uv.astype(np.float64)
        found, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, self.K, None, rvec, tvec, useExtrinsicGuess=True,
                                                    iterationsCount=100, reprojectionError=self.s.pnp_reproj_px,
                                                    confidence=0.999, flags=cv2.SOLVEPNP_ITERATIVE)
        n_in = 0 if inl is None else len(inl)
        if not found or n_in < self.s.min_inliers or n_in < self.s.min_inlier_ratio * len(ids):
            return FrameResult(False, f"pose lost: {n_in} PnP inliers of {len(ids)} tracks", tracked=len(ids), inliers=n_in)
        inl = inl.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], self.K, None, rvec, tvec)
        T_cw = np.eye(4)
        T_cw[:3, :3], _ = cv2.Rodrigues(rvec)
        T_cw[:3, 3] = tvec.ravel()
        if self.readout > 0:
            T_cw, err = self._refine(T_cw, obj[inl], img[inl], t)
        else:
            proj = cv2.projectPoints(obj[inl], rvec, tvec, self.K, None)[0].reshape(-1, 2)
            err = np.linalg.norm(proj - img[inl], axis=1)
            self.twist = log_twist(T_cw @ _inv(self.last_T_cw), max(t - t_prev, 1e-6))
        reproj = float(np.median(err))
        self.last_T_cw = T_cw
        self.history = (self.history + [(t, T_cw)])[-3:]
        self._step_twist()
        self.track_ids, self.track_uv = ids[inl], uv[inl].astype(np.float32)
        if self.s.track_anchor:
            self.anchors = anchors.take(inl) if anchors is not None else self.anchors.take(okidx[inl])
        self.prev_left = left
        kf = self.keyframes[-1]
        moved = float(np.linalg.norm(_inv(T_cw)[:3, 3] - _inv(kf.T_cw)[:3, 3]))  # camera centres, metres
        is_kf = by_count or len(self.track_ids) < self.s.keyframe_min_tracked or moved > self.s.keyframe_max_translation_m
        if self.s.track_anchor and is_kf and anchors is None:
            self.track_uv, self.anchors, _ = self.anchors.refine(left, self.track_uv)
        observed = not is_kf and due
        if observed:
            self._add_extra(frame, T_cw, left, right)
        if is_kf or observed:
            self.seen_t = t
        if is_kf:
            self._add_keyframe(frame, T_cw, left, right)
            if self.s.bundle_adjustment:
                self._bundle_adjust()
                self.last_T_cw = self.keyframes[-1].T_cw.copy()
                self.history[-1] = (t, self.last_T_cw)
        self.kf_of_frame.append(len(self.keyframes) - 1)
        self.times.append(t)
        self.rel.append(T_cw @ _inv(self.keyframes[-1].T_cw) if not is_kf else np.eye(4))
        return FrameResult(True, tracked=len(ids), inliers=n_in, reproj_px=reproj, keyframe=is_kf)

    def rig_frames(self) -> tuple[list[_Keyframe], np.ndarray]:
        """The frames the rig's self-calibration sees, in time order: the keyframes and the frames
        between them it observes, and their world-to-camera poses (F, 4, 4; an observed frame's
        through its keyframe)."""
        frames = sorted(self.keyframes + self.extra, key=lambda k: k.frame)
        base = [self.keyframes[self.kf_of_frame[k.frame]].T_cw for k in frames]
        return frames, np.stack([k.T_cw if not k.extra else self.rel[k.frame] @ b for k, b in zip(frames, base)])

    def rig_motion(self, frames: list[_Keyframe], readout_share: float = 1.0):
        """Each observation's rolling-shutter motion over ``readout_share`` of the readout, in
        ``observations``' order, as the self-calibration takes it: read off the whole trajectory
        at its row's time (``motion_along``), where the VO had only its frame's twist from the
        two neighbours. None with a global shutter."""
        if self.readout <= 0:
            return None
        return motion_along(np.array(self.times), self._frame_poses_cw(), np.concatenate([np.full(len(k.ids), k.frame) for k in frames]),
                            readout_share * np.concatenate([k.tau for k in frames]))

    def self_calibrate(self, **settings) -> RigFit:
        """The rig's self-calibration over every keyframe of the segment so far and the frames
        between them it observes (``rig_observe_s``; odometry/rig.py), with its own stereo matches
        (``rig_stereo_window``). When refined, the keyframes and points take the refined values, so
        do the observed frames (relative to their keyframes), and the other frames keep their place
        relative to theirs, their motion scaled as the centres were. The observations are moved by
        ``rig_readout_share`` of the readout (all of it by default); with a rolling-shutter model a
        refined fit is run again with that share moved by half, and the scale's change joins its
        stated uncertainty (``add_readout_error``)."""
        frames, poses = self.rig_frames()
        ids, of, op, ul, ur, hr = self.observations(frames, window=self.s.rig_stereo_window)
        share = self.s.rig_readout_share
        motion = self.rig_motion(frames, share) if share > 0 else None
        optional = np.array([k.extra for k in frames])
        cw = self.s.rig_check_window
        check = self._right(frames, cw) if cw and cw != self.s.rig_stereo_window else None
        fit = self_calibrate(self.K, self.B, poses, self.points[ids], of, op, ul, ur, hr, motion=motion,
                             optional=optional, check=check, **settings)
        if fit.status == "refined" and self.readout > 0:  # what the readout's model leaves unsure
            probe = share - 0.5 if share >= 0.5 else share + 0.5
            fit.add_readout_error(self_calibrate(self.K, self.B, poses, self.points[ids], of, op, ul, ur, hr,
                                                 motion=self.rig_motion(frames, probe), optional=optional,
                                                 **settings))
        if fit.status == "refined":
            for k, T in zip(frames, fit.poses_cw):
                if not k.extra:
                    k.T_cw = T
            self.points[ids] = fit.points
            s = 1.0 + fit.scale_change_pct / 100.0
            for rel in self.rel:
                rel[:3, 3] *= s
            for k, T, used in zip(frames, fit.poses_cw, fit.frames_used):
                if k.extra and used:
                    self.rel[k.frame] = T @ _inv(self.keyframes[self.kf_of_frame[k.frame]].T_cw)
        return fit

    def _frame_poses_cw(self) -> np.ndarray:
        """World-to-camera pose of every processed frame (after the adjustments so far), (N, 4, 4)."""
        return np.array([rel @ self.keyframes[k].T_cw for k, rel in zip(self.kf_of_frame, self.rel)]).reshape(-1, 4, 4)

    def poses_wc(self) -> np.ndarray:
        """Camera-to-world pose of every processed frame (after the adjustments so far)."""
        return np.array([_inv(T) for T in self._frame_poses_cw()]).reshape(-1, 4, 4)
