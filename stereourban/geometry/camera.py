"""Camera models shared by the renderer and the rectifier.

Camera axes are OpenCV's everywhere: x right, y down, z forward. A model turns pixels into
unit rays in the camera frame (``rays``), points back into pixels (``project``), and bounds the
pixels a sphere can cover (``sphere_bounds``, used by the renderer to cull objects).

Pixel coordinates follow OpenCV everywhere: integer (u, v) is the centre of column u, row v
(the image spans -0.5 .. W-0.5), so maps feed ``cv2.remap`` directly.

Equirectangular eye (one eye of a VR180 frame): the eye's area spans longitude
[-hfov/2, hfov/2] left to right and latitude [vfov/2, -vfov/2] top to bottom, linearly;
ray = (cos(lat) sin(lon), -sin(lat), cos(lat) cos(lon)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Equirect:
    """A (half-)equirectangular eye: ``width`` x ``height`` pixels over ``hfov`` x ``vfov`` degrees."""

    width: int
    height: int
    hfov_deg: float = 180.0
    vfov_deg: float = 180.0

    @property
    def px_per_rad_x(self) -> float:
        return self.width / math.radians(self.hfov_deg)

    @property
    def px_per_rad_y(self) -> float:
        return self.height / math.radians(self.vfov_deg)

    def lonlat(self) -> tuple[np.ndarray, np.ndarray]:
        """Longitude (W,) and latitude (H,) of pixel centres, radians."""
        hf, vf = math.radians(self.hfov_deg), math.radians(self.vfov_deg)
        lon = ((np.arange(self.width) + 0.5) / self.width - 0.5) * hf
        lat = (0.5 - (np.arange(self.height) + 0.5) / self.height) * vf
        return lon, lat

    def rays(self) -> np.ndarray:
        """(H, W, 3) float32 unit rays in the camera frame."""
        lon, lat = self.lonlat()
        cl = np.cos(lat)[:, None]
        out = np.empty((self.height, self.width, 3), np.float32)
        out[..., 0] = cl * np.sin(lon)[None, :]
        out[..., 1] = -np.sin(lat)[:, None]
        out[..., 2] = cl * np.cos(lon)[None, :]
        return out

    def project(self, p: np.ndarray) -> np.ndarray:
        """(..., 3) camera-frame points -> (..., 2) pixel coordinates (u, v)."""
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        lon = np.arctan2(x, z)
        lat = np.arctan2(-y, np.hypot(x, z))
        u = (lon / math.radians(self.hfov_deg) + 0.5) * self.width - 0.5
        v = (0.5 - lat / math.radians(self.vfov_deg)) * self.height - 0.5
        return np.stack([u, v], axis=-1)

    def sphere_bounds(self, c: np.ndarray, r: float) -> tuple[int, int, int, int] | None:
        """Pixel rectangle (v0, v1, u0, u1), exclusive ends, covering a sphere; None if unseen."""
        d = float(np.linalg.norm(c))
        if d <= r * 1.0001:
            return 0, self.height, 0, self.width
        alpha = math.asin(r / d)
        x, y, z = (float(a) for a in c)
        lat_c = math.atan2(-y, math.hypot(x, z))
        lon_c = math.atan2(x, z)
        hv, hh = math.radians(self.vfov_deg) / 2, math.radians(self.hfov_deg) / 2
        lat0, lat1 = lat_c - alpha, lat_c + alpha
        if lat0 > hv or lat1 < -hv:
            return None
        if abs(lat_c) + alpha >= math.pi / 2:  # the cone contains a pole: every longitude
            lon0, lon1 = -math.pi, math.pi
        else:
            half = math.asin(min(1.0, math.sin(alpha) / math.cos(lat_c)))
            lon0, lon1 = lon_c - half, lon_c + half
        if lon1 < -hh or lon0 > hh:
            return None
        u0 = int(math.floor((max(lon0, -hh) / (2 * hh) + 0.5) * self.width)) - 1
        u1 = int(math.ceil((min(lon1, hh) / (2 * hh) + 0.5) * self.width)) + 1
        v0 = int(math.floor((0.5 - min(lat1, hv) / (2 * hv)) * self.height)) - 1
        v1 = int(math.ceil((0.5 - max(lat0, -hv) / (2 * hv)) * self.height)) + 1
        v0, u0 = max(v0, 0), max(u0, 0)
        v1, u1 = min(v1, self.height), min(u1, self.width)
        if v1 <= v0 or u1 <= u0:
            return None
        return v0, v1, u0, u1


@dataclass(frozen=True)
class Pinhole:
    """An ideal pinhole camera with square pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_hfov(cls, width: int, height: int, hfov_deg: float) -> "Pinhole":
        """Principal point at the image centre ((W-1)/2, (H-1)/2 in OpenCV pixels), square pixels;
        ``hfov_deg`` spans the full image width (edge to edge)."""
        f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
        return cls(width, height, f, f, (width - 1) / 2, (height - 1) / 2)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], np.float64)

    def rays(self) -> np.ndarray:
        """(H, W, 3) float32 unit rays through pixel centres."""
        u = (np.arange(self.width) - self.cx) / self.fx
        v = (np.arange(self.height) - self.cy) / self.fy
        out = np.empty((self.height, self.width, 3), np.float32)
        out[..., 0] = u[None, :]
        out[..., 1] = v[:, None]
        out[..., 2] = 1.0
        out /= np.linalg.norm(out, axis=-1, keepdims=True)
        return out

    def project(self, p: np.ndarray) -> np.ndarray:
        """(..., 3) camera-frame points -> (..., 2) pixel coordinates (u, v)."""
        z = p[..., 2]
        return np.stack([self.fx * p[..., 0] / z + self.cx, self.fy * p[..., 1] / z + self.cy], axis=-1)

    def sphere_bounds(self, c: np.ndarray, r: float) -> tuple[int, int, int, int] | None:
        z = float(c[2])
        if z - r <= 1e-3:
            if z + r <= 0:
                return None
            return 0, self.height, 0, self.width
        corners = np.array([[c[0] + sx * r, c[1] + sy * r, z - r] for sx in (-1, 1) for sy in (-1, 1)]
                           + [[c[0] + sx * r, c[1] + sy * r, z + r] for sx in (-1, 1) for sy in (-1, 1)])
        uv = self.project(corners)
        u0, v0 = np.floor(uv.min(0)).astype(int) - 1
        u1, v1 = np.ceil(uv.max(0)).astype(int) + 1
        u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, self.width), min(v1, self.height)
        if u1 <= u0 or v1 <= v0:
            return None
        return int(v0), int(v1), int(u0), int(u1)
