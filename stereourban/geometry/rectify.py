"""Source eye -> rectified pinhole stereo pair: maps, lens misalignment, residual check.

The source eye is any eye model of ``camera.py`` (equirect, fisheye, a projection mesh, posed).

Rectified frame: the left eye's camera frame. The stereo baseline is taken along the left
lens's x axis (a rig whose lenses sit side by side); the right lens is rotated by R (its
camera-to-left rotation, "the misalignment"), estimated from the images. The rectified left
view is the left eye's own pinhole view; the rectified right view looks the same way as the
left, so that a world point lands on the same row in both and at disparity f * B / Z.

Each map goes straight from the source eye to the pinhole view (one remap per eye), built
once per clip, stored in OpenCV's fixed-point form for a fast ``cv2.remap``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from .camera import Pinhole

OUTSIDE = -1e5  # a map coordinate no image has: remap reads the border colour (black)


@dataclass
class RectifyMaps:
    """Fixed-point remap tables for one eye (source coordinates include the eye's offset in
    the decoded frame, so remap reads the full frame without a copy)."""

    map1: np.ndarray
    map2: np.ndarray

    def apply(self, frame: np.ndarray, dst: np.ndarray | None = None) -> np.ndarray:
        return cv2.remap(frame, self.map1, self.map2, cv2.INTER_LINEAR, dst=dst, borderMode=cv2.BORDER_CONSTANT)

    def beside(self, right: "RectifyMaps") -> "RectifyMaps":
        """One table for both views side by side: a single remap fills a side-by-side plane
        (both maps read the full decoded frame, so they join as they are)."""
        return RectifyMaps(np.hstack([self.map1, right.map1]), np.hstack([self.map2, right.map2]))


def _rays_at(pinhole: Pinhole, scale: int) -> np.ndarray:
    """Rays through the centres of ``scale`` x ``scale`` pixel blocks (scale 2: chroma samples)."""
    if scale == 1:
        return pinhole.rays().astype(np.float64)
    u = np.arange(pinhole.width // scale) * scale + (scale - 1) / 2
    v = np.arange(pinhole.height // scale) * scale + (scale - 1) / 2
    x = (u[None, :] - pinhole.cx) / pinhole.fx
    y = (v[:, None] - pinhole.cy) / pinhole.fy
    rays = np.stack(np.broadcast_arrays(x, y, np.ones_like(x * y)), axis=-1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def source_coords(eye, pinhole: Pinhole, R_src_from_rect: np.ndarray, offset: tuple[int, int] = (0, 0),
                  scale: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Float (x, y) coordinates in the decoded plane that each pinhole pixel reads: the view's
    ray d (rectified frame) reads the source eye's ray R_src_from_rect @ d. ``offset`` = (x, y)
    of the eye inside the decoded frame (luma pixels); ``scale=2``: a half-resolution chroma
    plane from a half-resolution source plane. NaN where the eye has no image."""
    rays = _rays_at(pinhole, scale)
    h, w = rays.shape[:2]
    R = np.asarray(R_src_from_rect, float)
    if getattr(eye, "costly", False):
        uv = _interpolated(eye, rays, R)
    else:
        uv = eye.project(rays.reshape(-1, 3) @ R.T).reshape(h, w, 2)
    mx = (uv[..., 0] + offset[0] + 0.5) / scale - 0.5  # luma -> plane coordinates (sample centres)
    my = (uv[..., 1] + offset[1] + 0.5) / scale - 0.5
    return mx, my


def _interpolated(eye, rays: np.ndarray, R: np.ndarray, step: int = 4) -> np.ndarray:
    """``eye.project`` on every ``step``-th pixel (and the last row and column), bilinear between:
    for a mesh eye, whose lookup costs, this is 16x less work; the map is smooth (within a
    triangle exactly so, C0 across its edges), so the difference is a few thousandths of a pixel."""
    h, w = rays.shape[:2]
    ys = np.unique(np.r_[np.arange(0, h, step), h - 1])
    xs = np.unique(np.r_[np.arange(0, w, step), w - 1])
    coarse = eye.project(rays[np.ix_(ys, xs)].reshape(-1, 3) @ R.T).reshape(len(ys), len(xs), 2)
    iy = np.clip(np.searchsorted(ys, np.arange(h), side="right") - 1, 0, len(ys) - 2)
    ix = np.clip(np.searchsorted(xs, np.arange(w), side="right") - 1, 0, len(xs) - 2)
    fy = ((np.arange(h) - ys[iy]) / (ys[iy + 1] - ys[iy]))[:, None, None]
    fx = ((np.arange(w) - xs[ix]) / (xs[ix + 1] - xs[ix]))[None, :, None]
    c00, c01 = coarse[iy][:, ix], coarse[iy][:, ix + 1]
    c10, c11 = coarse[iy + 1][:, ix], coarse[iy + 1][:, ix + 1]
    return (c00 * (1 - fx) + c01 * fx) * (1 - fy) + (c10 * (1 - fx) + c11 * fx) * fy


def build_map(eye, pinhole: Pinhole, R_src_from_rect: np.ndarray, offset: tuple[int, int] = (0, 0),
              scale: int = 1) -> RectifyMaps:
    """The fixed-point remap table of ``source_coords`` (pixels without image read black)."""
    mx, my = source_coords(eye, pinhole, R_src_from_rect, offset, scale)
    bad = np.isnan(mx) | np.isnan(my)
    mx, my = np.where(bad, OUTSIDE, mx), np.where(bad, OUTSIDE, my)
    m1, m2 = cv2.convertMaps(mx.astype(np.float32), my.astype(np.float32), cv2.CV_16SC2)
    return RectifyMaps(m1, m2)


def view_fits(eye, pinhole: Pinhole, R_src_from_rect: np.ndarray, margin_deg: float = 1.0) -> bool:
    """Whether the eye has an image for every ray of the view's border, ``margin_deg`` beyond it."""
    wide = Pinhole.from_hfov(pinhole.width, pinhole.height,
                             math.degrees(2 * math.atan(pinhole.width / 2 / pinhole.fx)) + 2 * margin_deg)
    rays = wide.rays()
    border = np.concatenate([rays[0], rays[-1], rays[:, 0], rays[:, -1]]).astype(float)
    return bool(np.all(eye.covers(border @ np.asarray(R_src_from_rect, float).T)))


def required_fov_deg(pinhole: Pinhole) -> tuple[float, float]:
    """Half-angles (degrees) of the view's widest rays, horizontally and vertically."""
    rays = pinhole.rays()
    lon = np.degrees(np.arctan2(rays[..., 0], rays[..., 2]))
    lat = np.degrees(np.arctan2(-rays[..., 1], np.hypot(rays[..., 0], rays[..., 2])))
    return float(np.abs(lon).max()), float(np.abs(lat).max())


# --------------------------------------------------------------- correspondences between the eyes
def match_eyes(left: np.ndarray, right: np.ndarray, max_points: int = 1500, border_frac: float = 0.12,
               fb_max_px: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel correspondences left -> right (N, 2) each, by pyramidal Lucas-Kanade with a
    forward-backward check. Images are grayscale uint8 of one size."""
    h, w = left.shape
    mask = np.zeros_like(left)
    bx, by = int(border_frac * w), int(border_frac * h)
    mask[by:h - by, bx:w - bx] = 255
    pts = cv2.goodFeaturesToTrack(left, maxCorners=max_points, qualityLevel=0.005, minDistance=7, mask=mask,
                                  blockSize=7)
    if pts is None or len(pts) < 8:
        return np.zeros((0, 2)), np.zeros((0, 2))
    pts = pts.astype(np.float32)
    lk = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 0.01))
    fwd, st1, _ = cv2.calcOpticalFlowPyrLK(left, right, pts, None, **lk)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(right, left, fwd, None, **lk)
    fb = np.linalg.norm((back - pts).reshape(-1, 2), axis=1)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < fb_max_px)
    return pts.reshape(-1, 2)[ok].astype(np.float64), fwd.reshape(-1, 2)[ok].astype(np.float64)


# --------------------------------------------------------------- misalignment from epipolar geometry
def _epipolar_residual(rotvec: np.ndarray, dl: np.ndarray, dr: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Signed angle (radians) of the right ray, rotated into the left frame, out of its
    epipolar plane (the plane through the baseline x axis and the left ray)."""
    R = Rotation.from_rotvec(rotvec).as_matrix()
    return np.arcsin(np.clip(np.einsum("ij,ij->i", dr @ R.T, n), -1, 1))


@dataclass
class Misalignment:
    R: np.ndarray  # right eye camera-to-left rotation
    euler_xyz_deg: np.ndarray
    matches: int
    inliers: int
    residual_deg_median: float


def estimate_misalignment(dl: np.ndarray, dr: np.ndarray, noise_rad: float) -> Misalignment:
    """Rotation R of the right lens in the left frame from matched unit rays (N, 3) of many
    frames: minimise each match's distance from its epipolar plane (baseline along x).

    Near and far points alike constrain it (depth only moves a point along its epipolar
    plane); robust loss plus two rounds of outlier rejection drop mismatches and movers.
    """
    ex = np.array([1.0, 0.0, 0.0])
    n = np.cross(ex, dl)
    norm = np.linalg.norm(n, axis=1)
    keep = norm > 0.2  # rays near the epipole carry no vertical information
    dl, dr, n = dl[keep], dr[keep], n[keep] / norm[keep, None]
    if len(dl) < 30:
        raise ValueError(f"too few matches between the eyes to fit their rotation ({len(dl)})")
    x = np.zeros(3)
    sel = np.ones(len(dl), bool)
    for scale in (10.0, 3.0, 1.5):
        res = least_squares(_epipolar_residual, x, args=(dl[sel], dr[sel], n[sel]), loss="soft_l1",
                            f_scale=scale * noise_rad, x_scale=1e-3)
        x = res.x
        r = np.abs(_epipolar_residual(x, dl, dr, n))
        sel = r < max(3.0 * scale * noise_rad, 1e-6)
    # chirality: a point's right ray sits no further along +x than its left ray (non-negative disparity)
    R = Rotation.from_rotvec(x).as_matrix()
    rr = dr @ R.T
    lon_l, lon_r = np.arctan2(dl[:, 0], dl[:, 2]), np.arctan2(rr[:, 0], rr[:, 2])
    sel &= (lon_l - lon_r) > -3 * noise_rad
    res = least_squares(_epipolar_residual, x, args=(dl[sel], dr[sel], n[sel]), loss="soft_l1",
                        f_scale=noise_rad, x_scale=1e-3)
    R = Rotation.from_rotvec(res.x).as_matrix()
    med = float(np.degrees(np.median(np.abs(_epipolar_residual(res.x, dl[sel], dr[sel], n[sel])))))
    return Misalignment(R, Rotation.from_matrix(R).as_euler("XYZ", degrees=True), len(dl), int(sel.sum()), med)


def vertical_residual(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """|dy| (pixels) of features matched across a rectified grayscale pair."""
    pl, pr = match_eyes(left, right, max_points=800, border_frac=0.05, fb_max_px=0.5)
    if len(pl) == 0:
        return np.zeros(0)
    dx = pl[:, 0] - pr[:, 0]
    ok = dx > -1.0  # negative disparity: a mismatch (or a mover), not a rectification error
    return np.abs(pl[ok, 1] - pr[ok, 1])
