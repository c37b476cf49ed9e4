"""Vectorised ray casting of a ``Scene`` into any camera model (equirect eye or pinhole).

Per frame: rotate the camera's fixed ray grid into the world, intersect the ground plane and
every box (slab test) inside the pixel rectangle its bounding sphere can cover, then shade
the nearest hit: metric textures with mip-mapping, windows and shop fronts on facades, road
markings, directional sun plus ambient light, and distance haze. Returns RGB and the range
(distance along each ray, metres; inf for sky), which is the ground-truth depth.
"""

from __future__ import annotations


import numpy as np

from . import textures as tx
from .scene import Box, Scene

SKY_ZENITH = np.array([0.42, 0.6, 0.9], np.float32)
SKY_HORIZON = np.array([0.86, 0.89, 0.93], np.float32)
HAZE_M = 450.0


class Renderer:
    """Renders one scene; caches each camera model's ray grid."""

    def __init__(self, scene: Scene):
        self.scene = scene
        self._rays: dict[object, np.ndarray] = {}

    def _grid(self, cam: object) -> np.ndarray:
        if cam not in self._rays:
            self._rays[cam] = cam.rays()
        return self._rays[cam]

    def render(self, cam: object, pose: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """RGB float32 (H, W, 3) in 0..1 and range float32 (H, W) for camera-to-world ``pose``."""
        R, C = pose[:3, :3].astype(np.float32), pose[:3, 3].astype(np.float32)
        grid = self._grid(cam)
        H, W = grid.shape[:2]
        # world rays as three contiguous planes: the slab tests below run on 2-D arrays
        D = np.moveaxis(grid @ R.T, -1, 0).copy()  # (3, H, W)
        with np.errstate(divide="ignore"):
            inv = 1.0 / D
        tbest = np.full((H, W), np.inf, np.float32)
        hit = np.full((H, W), -1, np.int32)  # -1 sky, -2 ground, k box index
        axis = np.full((H, W), 2, np.int8)

        g = D[2] < -1e-6
        tbest[g] = -C[2] / D[2][g]
        hit[g] = -2

        boxes = self.scene.boxes_at(t)
        Rt = R.T
        for k, b in enumerate(boxes):
            centre = (b.lo + b.hi) * 0.5
            radius = float(np.linalg.norm(b.hi - b.lo) * 0.5)
            bounds = cam.sphere_bounds(Rt @ (centre - C), radius)
            if bounds is None:
                continue
            v0, v1, u0, u1 = bounds
            tn, tf = [], []
            for a in range(3):
                ia = inv[a, v0:v1, u0:u1]
                t0 = (np.float32(b.lo[a]) - C[a]) * ia
                t1 = (np.float32(b.hi[a]) - C[a]) * ia
                tn.append(np.minimum(t0, t1))
                tf.append(np.maximum(t0, t1))
            tnear = np.maximum(np.maximum(tn[0], tn[1]), tn[2])
            tfar = np.minimum(np.minimum(tf[0], tf[1]), tf[2])
            tb = tbest[v0:v1, u0:u1]
            m = (tnear <= tfar) & (tnear > 1e-3) & (tnear < tb)
            if not m.any():
                continue
            tb[m] = tnear[m]
            hit[v0:v1, u0:u1][m] = k
            tm = tnear[m]
            axis[v0:v1, u0:u1][m] = np.where(tn[0][m] == tm, 0, np.where(tn[1][m] == tm, 1, 2))

        rgb = np.empty((H, W, 3), np.float32)
        self._shade(rgb, D, C, tbest, hit, axis, boxes, cam)
        return rgb, tbest

    # ------------------------------------------------------------------ shading
    def _shade(self, rgb, D, C, tbest, hit, axis, boxes: list[Box], cam) -> None:
        flat = rgb.reshape(-1, 3)
        hk_all = hit.ravel()
        sky_idx = np.flatnonzero(hk_all == -1)
        if sky_idx.size:
            dz = D[2].ravel()[sky_idx]
            elev = np.clip(dz, 0, 1)[:, None]
            sun = self.scene.sun.astype(np.float32)
            cs = np.clip(D[0].ravel()[sky_idx] * sun[0] + D[1].ravel()[sky_idx] * sun[1] + dz * sun[2], 0, 1)
            flat[sky_idx] = SKY_HORIZON * (1 - elev) + SKY_ZENITH * elev + 0.25 * (cs**32)[:, None]
        idx = np.flatnonzero(hk_all != -1)
        if idx.size == 0:
            return
        dx, dy, dz = D[0].ravel()[idx], D[1].ravel()[idx], D[2].ravel()[idx]
        tt = tbest.ravel()[idx]
        px, py, pz = C[0] + dx * tt, C[1] + dy * tt, C[2] + dz * tt
        hk = hk_all[idx]
        ax = axis.ravel()[idx]
        dax = np.where(ax == 0, dx, np.where(ax == 1, dy, dz))  # ray component along the face normal
        pix = 1.0 / cam.px_per_rad_x if hasattr(cam, "px_per_rad_x") else 1.0 / cam.fx  # rad per pixel
        foot = tt * pix / np.sqrt(np.maximum(np.abs(dax), 0.02))
        out = np.empty((idx.size, 3), np.float32)

        # ground: zones by location, then markings
        gsel = np.flatnonzero(hk == -2)
        if gsel.size:
            gx, gy = px[gsel], py[gsel]
            zone = np.zeros(gsel.size, np.int32)
            for zi, z in enumerate(self.scene.zones):
                inside = (gx >= z.lo[0]) & (gx < z.hi[0]) & (gy >= z.lo[1]) & (gy < z.hi[1])
                zone[inside] = zi
            for zi, z in enumerate(self.scene.zones):
                s = np.flatnonzero(zone == zi)
                if s.size:
                    out[gsel[s]] = tx.material(z.material).sample(gx[s], gy[s], foot[gsel[s]])
            self._markings(out, gsel, gx, gy)

        # boxes: texture by face, facade details
        bsel = np.flatnonzero(hk >= 0)
        if bsel.size:
            kk = hk[bsel]
            order = np.argsort(kk, kind="stable")
            kk_sorted = kk[order]
            cuts = np.flatnonzero(np.diff(kk_sorted)) + 1
            for grp in np.split(order, cuts):
                s = bsel[grp]
                b = boxes[int(hk[s[0]])]
                a = ax[s]
                top = a == 2
                # surface coordinates in metres: (horizontal along the face, height)
                u = np.where(a == 0, py[s], px[s]) + b.offset
                v = np.where(top, py[s], pz[s])
                col = np.empty((s.size, 3), np.float32)
                vs = np.flatnonzero(~top)
                if vs.size:
                    col[vs] = tx.material(b.side).sample(u[vs], v[vs], foot[s[vs]])
                    if b.facade:
                        self._facade(col, vs, u[vs], v[vs], foot[s[vs]], b)
                ts = np.flatnonzero(top)
                if ts.size:
                    col[ts] = tx.material(b.top).sample(u[ts], v[ts], foot[s[ts]])
                out[s] = col

        # light: ambient + sun on the (axis-aligned) face normal, which faces the ray origin
        sun = self.scene.sun.astype(np.float32)
        lam = np.where(ax == 2, sun[2], np.where(ax == 0, -np.sign(dx) * sun[0], -np.sign(dy) * sun[1]))
        lam = np.clip(lam, 0, 1)
        haze = np.exp(-tt / HAZE_M).astype(np.float32)
        out *= ((0.55 + 0.5 * lam) * haze)[:, None]
        out += SKY_HORIZON * (1 - haze)[:, None]
        flat[idx] = out

    def _markings(self, out: np.ndarray, gsel: np.ndarray, x: np.ndarray, y: np.ndarray) -> None:
        sy = self.scene.side_y
        road_half, side_road_half = self.scene.road_half, self.scene.side_road_half
        white = np.array([0.92, 0.92, 0.9], np.float32)
        main_road = np.abs(x) < road_half
        dash = main_road & (np.abs(x) < 0.07) & (np.mod(y, 6.0) < 3.0)
        zebra = main_road & (np.abs(y - (sy - 7.5)) < 1.5) & (np.mod(x, 1.0) < 0.5)
        side_road = (x > road_half) & (np.abs(y - sy) < side_road_half)
        side_dash = side_road & (np.abs(y - sy) < 0.07) & (np.mod(x, 6.0) < 3.0)
        kerb = (np.abs(np.abs(x) - road_half) < 0.12) & ~side_road
        m = dash | zebra | side_dash
        out[gsel[m]] = out[gsel[m]] * 0.15 + white * 0.85
        out[gsel[kerb]] *= 0.7

    def _facade(self, col: np.ndarray, vs: np.ndarray, u: np.ndarray, z: np.ndarray, foot: np.ndarray, b: Box) -> None:
        """Windows on upper floors, shop windows with posters on the ground floor."""
        bay = np.mod(u, 2.9)
        floor = np.mod(z, 3.2)
        upper = z > 3.4
        win = upper & (bay > 0.75) & (bay < 2.05) & (floor > 0.95) & (floor < 2.5) & (z < b.hi[2] - 0.8)
        frame = upper & (bay > 0.65) & (bay < 2.15) & (floor > 0.85) & (floor < 2.6) & ~win & (z < b.hi[2] - 0.7)
        glass = tx.material("glass").sample(u[win] * 0.7, z[win], foot[win])
        sky_reflect = (0.15 + 0.25 * np.clip((floor[win] - 0.95) / 1.55, 0, 1))[:, None].astype(np.float32)
        col[vs[win]] = glass * 0.8 + sky_reflect * np.array([0.7, 0.8, 0.95], np.float32)
        col[vs[frame]] *= 0.55
        shopbay = np.mod(u, 6.5)
        shop = (z > 0.35) & (z < 2.7) & (shopbay > 0.6) & (shopbay < 5.2)
        if shop.any():
            col[vs[shop]] = tx.material(b.shop).sample(u[shop] * 0.8, 2.7 - z[shop], foot[shop]) * 0.9
        door = (z < 2.3) & (shopbay > 5.5) & (shopbay < 6.3)
        col[vs[door]] = col[vs[door]] * 0.35 + np.array([0.12, 0.1, 0.08], np.float32)
        sill = (z > 2.7) & (z < 3.0)
        col[vs[sill]] *= 0.6
