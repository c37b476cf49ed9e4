"""Camera models shared by the renderer and the rectifier.

Camera axes are OpenCV's everywhere: x right, y down, z forward. A model turns pixels into
unit rays in the camera frame (``rays``), points back into pixels (``project``), and bounds the
pixels a sphere can cover (``sphere_bounds``, used by the renderer to cull objects).

Pixel coordinates follow OpenCV everywhere: integer (u, v) is the centre of column u, row v
(the image spans -0.5 .. W-0.5), so maps feed ``cv2.remap`` directly.

Equirectangular eye (one eye of a VR180 frame): the eye's area spans longitude
[-hfov/2, hfov/2] left to right and latitude [vfov/2, -vfov/2] top to bottom, linearly;
ray = (cos(lat) sin(lon), -sin(lat), cos(lat) cos(lon)).

Fisheye eye (a dual-fisheye camera original): equidistant, the image circle inscribed in the
eye (diameter = the eye's smaller side) and centred; a ray theta degrees off the optical axis
lands theta / (fov / 2) of the circle's radius from the centre.

An eye model (Equirect, Fisheye, ``mesh_eye.MeshEye``, or any of them turned by ``Posed``)
answers ``project`` (rays -> eye pixels, NaN where it has no image), ``rays_at`` (the inverse),
``covers`` (which rays it has an image for), ``scaled`` (the same eye resized) and ``describe``.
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

    def rays_at(self, uv: np.ndarray) -> np.ndarray:
        """Unit rays (N, 3) of continuous pixel coordinates (N, 2)."""
        lon = ((uv[:, 0] + 0.5) / self.width - 0.5) * math.radians(self.hfov_deg)
        lat = (0.5 - (uv[:, 1] + 0.5) / self.height) * math.radians(self.vfov_deg)
        cl = np.cos(lat)
        return np.stack([cl * np.sin(lon), -np.sin(lat), cl * np.cos(lon)], axis=1)

    def covers(self, p: np.ndarray) -> np.ndarray:
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        lon, lat = np.degrees(np.arctan2(x, z)), np.degrees(np.arctan2(-y, np.hypot(x, z)))
        return (np.abs(lon) <= self.hfov_deg / 2) & (np.abs(lat) <= self.vfov_deg / 2)

    def scaled(self, s: float) -> "Equirect":
        return Equirect(int(round(self.width * s)), int(round(self.height * s)), self.hfov_deg, self.vfov_deg)

    def describe(self) -> str:
        return f"{self.hfov_deg:g}x{self.vfov_deg:g} deg"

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
class Fisheye:
    """An equidistant fisheye eye: ``width`` x ``height`` pixels, the image circle of ``fov_deg``
    inscribed and centred (pixels outside it hold no image)."""

    width: int
    height: int
    fov_deg: float = 190.0

    @property
    def radius(self) -> float:
        return min(self.width, self.height) / 2

    @property
    def f(self) -> float:
        """Pixels per radian off the optical axis."""
        return self.radius / math.radians(self.fov_deg / 2)

    @property
    def px_per_rad_x(self) -> float:
        return self.f

    @property
    def centre(self) -> tuple[float, float]:
        return (self.width - 1) / 2, (self.height - 1) / 2

    def rays(self) -> np.ndarray:
        """(H, W, 3) float32 unit rays of every pixel (outside the circle: the model continued)."""
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        return self.rays_at(np.stack([u.ravel(), v.ravel()], 1)).reshape(self.height, self.width, 3).astype(np.float32)

    def inside(self) -> np.ndarray:
        """(H, W) bool: pixels inside the image circle."""
        cx, cy = self.centre
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        return np.hypot(u - cx, v - cy) <= self.radius

    def rays_at(self, uv: np.ndarray) -> np.ndarray:
        cx, cy = self.centre
        dx, dy = uv[:, 0] - cx, uv[:, 1] - cy
        r = np.hypot(dx, dy)
        theta = r / self.f
        with np.errstate(invalid="ignore", divide="ignore"):
            cphi, sphi = np.where(r > 0, dx / r, 1.0), np.where(r > 0, dy / r, 0.0)
        st = np.sin(theta)
        return np.stack([st * cphi, st * sphi, np.cos(theta)], axis=1)

    def project(self, p: np.ndarray) -> np.ndarray:
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        rxy = np.hypot(x, y)
        theta = np.arctan2(rxy, z)
        r = self.f * theta
        with np.errstate(invalid="ignore", divide="ignore"):
            cphi, sphi = np.where(rxy > 0, x / rxy, 1.0), np.where(rxy > 0, y / rxy, 0.0)
        cx, cy = self.centre
        uv = np.stack([cx + r * cphi, cy + r * sphi], axis=-1)
        uv[theta > math.radians(self.fov_deg / 2)] = np.nan
        return uv

    def covers(self, p: np.ndarray) -> np.ndarray:
        return ~np.isnan(self.project(p)[..., 0])

    def scaled(self, s: float) -> "Fisheye":
        return Fisheye(int(round(self.width * s)), int(round(self.height * s)), self.fov_deg)

    def describe(self) -> str:
        return f"{self.fov_deg:g} deg fisheye"

    def sphere_bounds(self, c: np.ndarray, r: float) -> tuple[int, int, int, int] | None:
        """Pixel rectangle (v0, v1, u0, u1) covering a sphere: its cone's rim, sampled, projected
        (the model continued past the circle), with a margin."""
        d = float(np.linalg.norm(c))
        if d <= r * 1.0001:
            return 0, self.height, 0, self.width
        axis = np.asarray(c, float) / d
        alpha = math.asin(r / d)
        theta_c = math.acos(max(-1.0, min(1.0, axis[2])))
        if theta_c - alpha > math.radians(self.fov_deg / 2) + 0.05:
            return None
        if theta_c <= alpha:  # the cone holds the optical axis
            reach = self.f * (theta_c + alpha)
            cx, cy = self.centre
            u0, u1, v0, v1 = cx - reach, cx + reach, cy - reach, cy + reach
        else:
            a = np.cross(axis, [0.0, 0.0, 1.0] if abs(axis[2]) < 0.9 else [1.0, 0.0, 0.0])
            a /= np.linalg.norm(a)
            b = np.cross(axis, a)
            ang = np.linspace(0, 2 * np.pi, 32, endpoint=False)
            rim = (math.cos(alpha) * axis[None, :] + math.sin(alpha) * (np.cos(ang)[:, None] * a + np.sin(ang)[:, None] * b))
            x, y, z = rim[:, 0], rim[:, 1], rim[:, 2]
            rxy = np.hypot(x, y)
            th = np.arctan2(rxy, z)
            cx, cy = self.centre
            uu = cx + self.f * th * np.where(rxy > 0, x / np.maximum(rxy, 1e-12), 1.0)
            vv = cy + self.f * th * np.where(rxy > 0, y / np.maximum(rxy, 1e-12), 0.0)
            pad = 0.06 * max(uu.max() - uu.min(), vv.max() - vv.min()) + 2
            u0, u1, v0, v1 = uu.min() - pad, uu.max() + pad, vv.min() - pad, vv.max() + pad
        u0, v0 = max(int(math.floor(u0)), 0), max(int(math.floor(v0)), 0)
        u1, v1 = min(int(math.ceil(u1)) + 1, self.width), min(int(math.ceil(v1)) + 1, self.height)
        if v1 <= v0 or u1 <= u0:
            return None
        return v0, v1, u0, u1


class Posed:
    """An eye model turned by the projection's pose: ``R`` takes the model's directions into the
    camera (view) frame (Spherical Video V2 ``prhd`` / Matroska ``ProjectionPose*``)."""

    def __init__(self, model, R: np.ndarray):
        self.model, self.R = model, np.asarray(R, float)
        self.width, self.height = model.width, model.height

    def __getattr__(self, name):  # px_per_rad_x, describe, ...
        if name == "model":  # not set yet (unpickling): never recurse
            raise AttributeError(name)
        return getattr(self.model, name)

    def project(self, p: np.ndarray) -> np.ndarray:
        return self.model.project(p @ self.R)

    def rays_at(self, uv: np.ndarray) -> np.ndarray:
        return self.model.rays_at(uv) @ self.R.T

    def covers(self, p: np.ndarray) -> np.ndarray:
        return self.model.covers(p @ self.R)

    def scaled(self, s: float) -> "Posed":
        return Posed(self.model.scaled(s), self.R)


def pose_rotation(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """The projection pose of Spherical Video V2 in OpenCV camera axes: yaw counter-clockwise
    about up, then pitch counter-clockwise about the new right axis, then roll clockwise about
    the new forward axis (OpenGL axes -Z forward, +Y up: R = Ry(yaw) Rx(pitch) Rz(-roll))."""
    y, p, r = (math.radians(v) for v in (yaw_deg, pitch_deg, roll_deg))
    Ry = np.array([[math.cos(y), 0, math.sin(y)], [0, 1, 0], [-math.sin(y), 0, math.cos(y)]])
    Rx = np.array([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])
    Rz = np.array([[math.cos(-r), -math.sin(-r), 0], [math.sin(-r), math.cos(-r), 0], [0, 0, 1]])
    C = np.diag([1.0, -1.0, -1.0])  # OpenGL <-> OpenCV axes
    return C @ (Ry @ Rx @ Rz) @ C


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
