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


def _radius(b: Box) -> float:
    return float(np.linalg.norm(b.hi - b.lo) * 0.5)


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
        # world rays as three contiguous planes: the slab tests below run on 2-D arrays
        D = np.moveaxis(self._grid(cam) @ R.T, -1, 0).copy()  # (3, H, W)
        boxes = self.scene.boxes_at(t)
        Rt = R.T
        spans = [cam.sphere_bounds(Rt @ ((b.lo + b.hi) * 0.5 - C), _radius(b)) for b in boxes]
        return self._cast(cam, D, C.reshape(3, 1, 1), boxes, [(b.lo, b.hi) for b in boxes], spans)

    def render_rolling(self, cam: object, pose_at, t: float, readout_s: float) -> tuple[np.ndarray, np.ndarray]:
        """A rolling-shutter image: row v seen at ``t + ((v + 1/2) / H - 1/2) * readout_s`` from
        ``pose_at(time)``, a ray origin and direction per row (not a warp of a global-shutter
        image); pedestrians move with the rows (linearly over the readout)."""
        if readout_s <= 0:
            return self.render(cam, pose_at(t), t)
        grid = self._grid(cam)
        H = grid.shape[0]
        frac = (np.arange(H) + 0.5) / H - 0.5
        poses = np.stack([pose_at(t + f * readout_s) for f in frac])
        R, C = poses[:, :3, :3].astype(np.float32), poses[:, :3, 3].astype(np.float32)
        D = np.moveaxis(grid @ R.transpose(0, 2, 1), -1, 0).copy()  # row v's rays by row v's rotation
        Cr = np.ascontiguousarray(C.T.reshape(3, H, 1))
        first, last = self.scene.boxes_at(t + frac[0] * readout_s), self.scene.boxes_at(t + frac[-1] * readout_s)
        boxes = self.scene.boxes_at(t)
        w = (frac + 0.5).astype(np.float32).reshape(1, H, 1)  # 0 at the first row, 1 at the last
        extents, spans = [], []
        for b0, b1, bm in zip(first, last, boxes):
            moves = not (np.array_equal(b0.lo, b1.lo) and np.array_equal(b0.hi, b1.hi))
            if moves and np.abs(b1.lo - b0.lo).max() > 1.0:  # a pedestrian wrapping round its beat
                b0 = b1 = bm
                moves = False
            if moves:
                extents.append(tuple(x0.astype(np.float32)[:, None, None] + (x1 - x0).astype(np.float32)[:, None, None] * w
                                     for x0, x1 in ((b0.lo, b1.lo), (b0.hi, b1.hi))))
            else:
                extents.append((bm.lo, bm.hi))
            # the pixels the box can cover from the first row's pose or the last's (motion over a
            # readout is nearly linear), with a margin
            ends = [cam.sphere_bounds(R[k].T @ ((x.lo + x.hi) * 0.5 - C[k]), _radius(x) * 1.02 + 0.02)
                    for k, x in ((0, b0), (-1, b1))]
            ends = [e for e in ends if e is not None]
            spans.append(None if not ends else (max(min(e[0] for e in ends) - 2, 0), min(max(e[1] for e in ends) + 2, H),
                                                max(min(e[2] for e in ends) - 2, 0),
                                                min(max(e[3] for e in ends) + 2, grid.shape[1])))
        return self._cast(cam, D, Cr, boxes, extents, spans)

    def _cast(self, cam, D, C, boxes: list[Box], extents, spans) -> tuple[np.ndarray, np.ndarray]:
        """Nearest hits of rays ``D`` (3, H, W) from origins ``C`` (3, 1 or H, 1) against the ground
        and each box (its lo / hi, constant or per row (3, H, 1), inside its pixel span)."""
        H, W = D.shape[1:]
        per_row = C.shape[1] > 1
        with np.errstate(divide="ignore"):
            inv = 1.0 / D
        tbest = np.full((H, W), np.inf, np.float32)
        hit = np.full((H, W), -1, np.int32)  # -1 sky, -2 ground, k box index
        axis = np.full((H, W), 2, np.int8)

        g = D[2] < -1e-6
        tbest[g] = (np.broadcast_to(-C[2], (H, W))[g] if per_row else -C[2, 0, 0]) / D[2][g]
        hit[g] = -2

        for k, ((lo, hi), bounds) in enumerate(zip(extents, spans)):
            if bounds is None:
                continue
            v0, v1, u0, u1 = bounds
            tn, tf = [], []
            for a in range(3):
                ia = inv[a, v0:v1, u0:u1]
                Ca = C[a, v0:v1] if per_row else C[a, 0, 0]
                la = lo[a, v0:v1] if lo.ndim == 3 else np.float32(lo[a])
                ha = hi[a, v0:v1] if hi.ndim == 3 else np.float32(hi[a])
                t0 = (la - Ca) * ia
                t1 = (ha - Ca) * ia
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
        origin = np.broadcast_to(C, (3, H, W)).reshape(3, -1) if per_row else C[:, 0, 0]
        self._shade(rgb, D, origin, tbest, hit, axis, boxes, cam)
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
        if C.ndim == 2:  # an origin per pixel (a rolling shutter's rows)
            C = C[:, idx]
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
