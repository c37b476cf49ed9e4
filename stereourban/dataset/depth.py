"""Metric depth of the left rectified view from the stereo pair (OpenCV semi-global matching),
stored compactly as a 16-bit PNG in millimetres (0 = no depth).

SGBM in 3-way mode with a left-right consistency check (``disp12MaxDiff``), uniqueness and
speckle filtering; pixels it cannot match, nearer than the disparity range allows, with a
disparity under ``min_disparity_px`` (about 20 m for a 6 cm baseline at fx = 320: beyond,
a tenth of a pixel is metres) or farther than ``max_m`` are invalid. Depth = fx * baseline / disparity. The map is reduced to
``width`` by an average over valid pixels only (a block with under half of its pixels valid
is invalid), so that no depth is made up across an object edge's holes.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..config import setting


@dataclass
class DepthSettings:
    """Stereo depth maps (SGBM); ``[shard]`` holds these keys (ShardConfig extends this class)."""

    # disparity search range (px, a multiple of 16): the nearest depth is fx * B / this
    depth_disparities: int = setting(64, at_least=16, multiple_of=16)
    depth_block_size: int = setting(5, at_least=1)  # SGBM's block size, pixels
    depth_uniqueness: int = setting(10, at_least=0)  # SGBM's uniqueness ratio, percent
    depth_max_m: float = setting(60.0, above=0, at_most=65.535)  # farther is invalid (65.535 m: the most a uint16 mm holds)
    # smaller disparities are invalid: SGBM's ~0.2 px error is 20 % there (about 20 m at 6 cm and fx = 320)
    depth_min_disparity_px: float = setting(1.0, above=0)
    depth_width: int = setting(160, at_least=8)  # stored depth width; the height keeps the aspect


def _sgbm(s: DepthSettings) -> cv2.StereoSGBM:
    b = s.depth_block_size
    return cv2.StereoSGBM_create(minDisparity=0, numDisparities=s.depth_disparities, blockSize=b, P1=8 * b * b,
                                 P2=32 * b * b, disp12MaxDiff=1, uniquenessRatio=s.depth_uniqueness, speckleWindowSize=100,
                                 speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)


def disparity(left: np.ndarray, right: np.ndarray, s: DepthSettings | None = None) -> np.ndarray:
    """Float32 disparity (px) of the left view; <= 0 where invalid. Inputs: uint8 gray or RGB."""
    s = s or DepthSettings()
    if left.ndim == 3:
        left, right = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
    d = _sgbm(s).compute(left, right).astype(np.float32) / 16.0
    d[:, : s.depth_disparities] = -1  # no match can be searched there
    return d


def stereo_depth(left: np.ndarray, right: np.ndarray, fx: float, baseline_m: float,
                 s: DepthSettings | None = None, disparity_offset: np.ndarray | None = None) -> np.ndarray:
    """Float32 depth (m) of the left view at its full size; 0 where invalid. ``disparity_offset``
    (px, the view's shape): added to each matched disparity, the right lens's residual rotation
    as the odometry's self-calibration found it (``odometry.rig.disparity_offset``)."""
    s = s or DepthSettings()
    d = disparity(left, right, s)
    if disparity_offset is not None:
        d = np.where(d > 0, d + disparity_offset, d)
    depth = np.zeros_like(d)
    ok = d >= max(s.depth_min_disparity_px, 1e-3)
    depth[ok] = fx * baseline_m / d[ok]
    depth[depth > s.depth_max_m] = 0
    return depth


def reduce(depth: np.ndarray, width: int) -> np.ndarray:
    """Average of valid pixels per block to ``width`` (height by aspect); 0 where under half valid."""
    h, w = depth.shape
    height = max(1, round(h * width / w))
    valid = (depth > 0).astype(np.float32)
    num = cv2.resize(depth * valid, (width, height), interpolation=cv2.INTER_AREA)
    den = cv2.resize(valid, (width, height), interpolation=cv2.INTER_AREA)
    out = np.zeros_like(num)
    ok = den >= 0.5
    out[ok] = num[ok] / den[ok]
    return out


def encode_png_mm(depth_m: np.ndarray) -> bytes:
    """16-bit PNG, millimetres, 0 = invalid."""
    mm = np.clip(np.round(depth_m * 1000.0), 0, 65535).astype(np.uint16)
    ok, buf = cv2.imencode(".png", mm, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def decode_png_mm(data: bytes) -> np.ndarray:
    """Depth in metres (float32), 0 = invalid."""
    mm = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if mm is None or mm.dtype != np.uint16:
        raise ValueError("not a 16-bit depth PNG")
    return mm.astype(np.float32) / 1000.0
