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

from dataclasses import dataclass

import cv2
import numpy as np

from ..config import setting
from ..geometry.poses import invert_pose as _inv
from ..video.image import match_brightness, track_lk as _lk
from .ba import bundle_adjust



@dataclass
class VOSettings:
    """The stereo VO's settings; ``[odometry]`` in the pipeline config holds them (OdometryConfig
    extends this class), so every one of them can be set from TOML."""

    features: int = setting(800, at_least=8)  # target number of tracked features, spread over the grid
    grid: list[int] = setting(factory=lambda: [8, 6], at_least=1)  # feature buckets (columns, rows)
    min_disparity_px: float = setting(1.0, above=0)  # stereo points nearer than f * B / this only
    pnp_reproj_px: float = setting(1.5, above=0)  # RANSAC inlier threshold
    min_inliers: int = setting(30, at_least=4)  # fewer PnP inliers: tracking lost, the segment ends
    min_inlier_ratio: float = setting(0.3, at_least=0, at_most=1)
    keyframe_every: int = setting(3, at_least=1)  # frames between keyframes (at most); each keyframe runs the BA
    keyframe_min_tracked: int = setting(250, at_least=0)  # or when fewer tracks are left
    keyframe_max_translation_m: float = setting(0.4, above=0)  # or when the camera moved this far
    bundle_adjustment: bool = True  # windowed stereo BA of the recent keyframes (odometry/ba.py)
    ba_window: int = setting(6, at_least=2)  # keyframes in the window (the oldest is held fixed)


@dataclass
class FrameResult:
    ok: bool
    reason: str = ""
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


class StereoVO:
    def __init__(self, K: np.ndarray, baseline_m: float, settings: VOSettings | None = None):
        self.K, self.B = np.asarray(K, float), float(baseline_m)
        self.s = settings or VOSettings()
        self.points = np.zeros((0, 3))  # landmarks, world frame
        self.track_ids = np.zeros(0, int)
        self.track_uv = np.zeros((0, 2), np.float32)
        self.keyframes: list[_Keyframe] = []
        self.kf_of_frame: list[int] = []  # per frame: its reference keyframe's index
        self.rel: list[np.ndarray] = []  # per frame: T_cw(frame) relative to its keyframe's T_cw
        self.prev_left: np.ndarray | None = None
        self.velocity = np.eye(4)  # last frame-to-frame motion (T_cw(k) @ T_wc(k-1))
        self.last_T_cw = np.eye(4)

    # ------------------------------------------------------------------ stereo features
    def _stereo(self, left: np.ndarray, right: np.ndarray, uv: np.ndarray):
        """Right-view matches of left pixels along the row; (uv_r, ok)."""
        if len(uv) == 0:
            return np.zeros((0, 2)), np.zeros(0, bool)
        uv_r, ok = _lk(left, right, uv)
        d = uv[:, 0] - uv_r[:, 0]
        ok &= (np.abs(uv[:, 1] - uv_r[:, 1]) < 0.7) & (d > self.s.min_disparity_px) & (d < 0.5 * left.shape[1])
        return uv_r, ok

    def _triangulate(self, uv: np.ndarray, uv_r: np.ndarray) -> np.ndarray:
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        z = fx * self.B / (uv[:, 0] - uv_r[:, 0])
        return np.stack([(uv[:, 0] - cx) * z / fx, (uv[:, 1] - cy) * z / fy, z], axis=1)

    def _detect(self, left: np.ndarray, existing: np.ndarray) -> np.ndarray:
        """New corners away from existing tracks, at most an even share per grid cell (one
        detection pass; corners come strongest first, so each cell keeps its best)."""
        h, w = left.shape
        gx, gy = self.s.grid
        per_cell = max(4, self.s.features // (gx * gy))
        mask = np.full((h, w), 255, np.uint8)
        for u, v in existing.astype(int):
            cv2.circle(mask, (int(u), int(v)), 8, 0, -1)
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
        pts = np.ascontiguousarray(p[keep], np.float32)
        if len(pts):
            cv2.cornerSubPix(left, pts.reshape(-1, 1, 2), (4, 4), (-1, -1),
                             (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.01))
        return pts.reshape(-1, 2)

    def _add_keyframe(self, frame: int, T_cw: np.ndarray, left: np.ndarray, right: np.ndarray) -> None:
        rn = match_brightness(right, left)
        uv_r, ok_r = self._stereo(left, rn, self.track_uv)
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
            uv_r = np.vstack([uv_r, nr])
            ok_r = np.concatenate([ok_r, np.ones(len(ids), bool)])
        self.keyframes.append(_Keyframe(frame, T_cw.copy(), self.track_ids.copy(), self.track_uv.astype(float).copy(),
                                        np.where(ok_r[:, None], uv_r, 0.0), ok_r.copy()))

    def _bundle_adjust(self) -> None:
        kfs = self.keyframes[-self.s.ba_window:]
        if len(kfs) < 2:
            return
        ids = np.unique(np.concatenate([k.ids for k in kfs]))
        of, op, ul, ur, hr = [], [], [], [], []
        for f, k in enumerate(kfs):
            of.append(np.full(len(k.ids), f))
            op.append(np.searchsorted(ids, k.ids))
            ul.append(k.uv_l)
            ur.append(k.uv_r)
            hr.append(k.has_r)
        of, op = np.concatenate(of), np.concatenate(op)
        poses, X, err = bundle_adjust(self.K, self.B, np.stack([k.T_cw for k in kfs]), self.points[ids], of, op,
                                      np.concatenate(ul), np.concatenate(ur), np.concatenate(hr))
        for k, T in zip(kfs, poses):
            k.T_cw = T
        self.points[ids] = X
        bad = np.unique(op[err > 3.0 * self.s.pnp_reproj_px])
        if len(bad):  # observations the adjustment could not explain (movers): drop those landmarks' tracks
            keep = ~np.isin(self.track_ids, ids[bad])
            self.track_ids, self.track_uv = self.track_ids[keep], self.track_uv[keep]

    # ------------------------------------------------------------------ per frame
    def process(self, left: np.ndarray, right: np.ndarray) -> FrameResult:
        frame = len(self.kf_of_frame)
        if frame == 0:
            self.prev_left = left
            self._add_keyframe(0, np.eye(4), left, right)
            if len(self.track_ids) < self.s.min_inliers:
                return FrameResult(False, f"only {len(self.track_ids)} stereo features at the start")
            self.kf_of_frame.append(0)
            self.rel.append(np.eye(4))
            return FrameResult(True, tracked=len(self.track_ids), inliers=len(self.track_ids), reproj_px=0.0, keyframe=True)
        uv, ok = _lk(self.prev_left, left, self.track_uv)
        ids, uv = self.track_ids[ok], uv[ok]
        if len(ids) < self.s.min_inliers:
            return FrameResult(False, f"tracking lost: {len(ids)} features tracked", tracked=len(ids))
        guess = self.velocity @ self.last_T_cw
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
        proj, _ = cv2.projectPoints(obj[inl], rvec, tvec, self.K, None)
        reproj = float(np.median(np.linalg.norm(proj.reshape(-1, 2) - img[inl], axis=1)))
        T_cw = np.eye(4)
        T_cw[:3, :3], _ = cv2.Rodrigues(rvec)
        T_cw[:3, 3] = tvec.ravel()
        self.velocity = T_cw @ _inv(self.last_T_cw)
        self.last_T_cw = T_cw
        self.track_ids, self.track_uv = ids[inl], uv[inl].astype(np.float32)
        self.prev_left = left
        kf = self.keyframes[-1]
        since = frame - kf.frame
        moved = float(np.linalg.norm(_inv(T_cw)[:3, 3] - _inv(kf.T_cw)[:3, 3]))  # camera centres, metres
        is_kf = (since >= self.s.keyframe_every or len(self.track_ids) < self.s.keyframe_min_tracked
                 or moved > self.s.keyframe_max_translation_m)
        if is_kf:
            self._add_keyframe(frame, T_cw, left, right)
            if self.s.bundle_adjustment:
                self._bundle_adjust()
                self.last_T_cw = self.keyframes[-1].T_cw.copy()
        self.kf_of_frame.append(len(self.keyframes) - 1)
        self.rel.append(T_cw @ _inv(self.keyframes[-1].T_cw) if not is_kf else np.eye(4))
        return FrameResult(True, tracked=len(ids), inliers=n_in, reproj_px=reproj, keyframe=is_kf)

    def poses_wc(self) -> np.ndarray:
        """Camera-to-world pose of every processed frame (after the adjustments so far)."""
        out = []
        for k, rel in zip(self.kf_of_frame, self.rel):
            out.append(_inv(rel @ self.keyframes[k].T_cw))
        return np.array(out).reshape(-1, 4, 4)
