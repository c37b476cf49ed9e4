"""An eye laid out by a projection mesh (Spherical Video V2 ``mshp``): rays <-> eye pixels.

The mesh's triangles hold view directions (OpenCV camera axes here) at their corners and the
eye pixels those directions show. A ray's pixel is found where it crosses its triangle, with
the barycentric weights of that crossing point: exactly what a player's GPU does when it renders
the mesh from the sphere's centre (perspective-correct texture interpolation). The inverse
(pixel -> ray) finds the pixel's triangle in image space and returns the direction through the
same point of the flat triangle, so the two are exact inverses.

Both lookups bucket triangles on a grid (3-D cells of the unit sphere's shell for rays, 2-D
cells of the image for pixels) and test only a cell's candidates: the mesh work is done once
per clip, a few hundred thousand rays a map.
"""

from __future__ import annotations

import math

import numpy as np

GL_TO_CV = np.diag([1.0, -1.0, -1.0])  # OpenGL (x right, y up, -z forward) <-> OpenCV axes
MAX_BUCKET_ENTRIES = 20_000_000  # (cell, triangle) pairs of a lookup grid: 160 MB of indices


def _buckets(lo: np.ndarray, hi: np.ndarray, cell: float, origin: np.ndarray, shape: tuple[int, ...]):
    """CSR (starts, triangle ids) of the grid cells each triangle's box [lo, hi] touches."""
    dims = len(shape)
    a = np.clip(np.floor((lo - origin) / cell).astype(np.int64), 0, np.array(shape) - 1)
    b = np.clip(np.floor((hi - origin) / cell).astype(np.int64), 0, np.array(shape) - 1)
    span = b - a + 1
    counts = np.prod(span, axis=1)
    if counts.sum() > MAX_BUCKET_ENTRIES:
        raise ValueError(f"mesh triangles too large for their grid ({int(counts.sum())} cell entries, at most "
                         f"{MAX_BUCKET_ENTRIES}): a mesh mixing tiny and huge triangles")
    tri = np.repeat(np.arange(len(lo)), counts)
    first = np.repeat(np.cumsum(counts) - counts, counts)
    k = np.arange(counts.sum()) - first  # the k-th cell of its triangle's box
    idx = np.zeros(len(tri), np.int64)
    stride = 1
    for d in reversed(range(dims)):
        s = span[tri, d]
        idx += (a[tri, d] + k % s) * stride
        k //= s
        stride *= shape[d]
    order = np.argsort(idx, kind="stable")
    starts = np.searchsorted(idx[order], np.arange(int(np.prod(shape)) + 1))
    return starts, tri[order]


def _flat(idx_axes: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    out = np.zeros(len(idx_axes), np.int64)
    for d in range(len(shape)):
        out = out * shape[d] + idx_axes[:, d]
    return out


class MeshEye:
    """``dirs`` (V, 3) unit view directions (OpenCV axes), ``px`` (V, 2) eye pixel coordinates,
    ``tris`` (T, 3) vertex indices; ``width`` x ``height`` the eye's rectangle in the frame."""

    costly = True  # maps sample the lookup sparsely and interpolate (geometry/rectify.py)

    def __init__(self, dirs: np.ndarray, px: np.ndarray, tris: np.ndarray, width: int, height: int):
        self.dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        self.px = np.asarray(px, float)
        self.tris = np.asarray(tris, np.int64)
        self.width, self.height = int(width), int(height)
        P = self.dirs[self.tris]  # (T, 3, 3)
        self._v0, self._e1, self._e2 = P[:, 0], P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]
        # rays: 3-D cells of the sphere's shell; a ray crosses its triangle within the triangle's
        # sagitta of its own direction, so boxes grow by that
        edge = np.arccos(np.clip(np.einsum("ij,ij->i", P[:, 0], P[:, 1]), -1, 1))
        self._cell3 = float(max(np.median(edge) * 1.5, 0.015))  # at most ~2.4 M cells
        sag = 1 - math.cos(min(math.pi / 2, float(edge.max()) / 2 + 1e-3)) + 1e-6
        n3 = int(math.ceil(2.0 / self._cell3)) + 1
        self._shape3 = (n3, n3, n3)
        lo, hi = P.min(axis=1) - sag, P.max(axis=1) + sag
        self._cells3 = _buckets(lo, hi, self._cell3, np.full(3, -1.0), self._shape3)
        # pixels: 2-D cells of the image
        Q = self.px[self.tris]
        pedge = np.linalg.norm(Q[:, 1] - Q[:, 0], axis=1)
        self._cell2 = float(max(np.median(pedge) * 1.5, 1.0))
        self._origin2 = Q.reshape(-1, 2).min(axis=0) - 1
        ext = Q.reshape(-1, 2).max(axis=0) + 1 - self._origin2
        self._shape2 = (int(ext[1] // self._cell2) + 1, int(ext[0] // self._cell2) + 1)  # rows (y), cols (x)
        self._cells2 = _buckets(Q.min(axis=1)[:, ::-1], Q.max(axis=1)[:, ::-1], self._cell2, self._origin2[::-1],
                                self._shape2)
        ok = edge > 1e-9
        self.px_per_rad_x = float(np.median(pedge[ok] / edge[ok])) if ok.any() else 1.0

    @classmethod
    def from_mesh(cls, xyz_gl: np.ndarray, uv: np.ndarray, tris: np.ndarray, frame_w: int, frame_h: int,
                  rect: tuple[int, int, int, int] | None = None) -> tuple["MeshEye", tuple[int, int, int, int]]:
        """The eye of mesh vertices ``xyz_gl`` (OpenGL axes) with frame texture coordinates ``uv``
        (already adjusted for the stereo mode; origin bottom-left), and its rectangle in the frame
        (given, or the bounding box of the pixels the mesh uses)."""
        fx = uv[:, 0] * frame_w - 0.5
        fy = (1.0 - uv[:, 1]) * frame_h - 0.5
        if rect is None:
            used = np.unique(tris)
            x0 = max(0, int(math.floor(fx[used].min() + 0.5)))
            y0 = max(0, int(math.floor(fy[used].min() + 0.5)))
            x1 = min(frame_w, int(math.ceil(fx[used].max() + 0.5)))
            y1 = min(frame_h, int(math.ceil(fy[used].max() + 0.5)))
            rect = (x0, y0, x1 - x0, y1 - y0)
        px = np.stack([fx - rect[0], fy - rect[1]], axis=1)
        return cls(xyz_gl @ GL_TO_CV, px, tris, rect[2], rect[3]), rect

    # ---------------------------------------------------------------- rays -> pixels
    def _hit(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per ray: the triangle it crosses (-1: none) and the barycentric (b1, b2) of the crossing."""
        n = len(d)
        starts, ids = self._cells3
        cell = np.clip(np.floor((d + 1.0) / self._cell3).astype(np.int64), 0, self._shape3[0] - 1)
        c = _flat(cell, self._shape3)
        first, count = starts[c], starts[c + 1] - starts[c]
        tri = np.full(n, -1, np.int64)
        b1 = np.zeros(n)
        b2 = np.zeros(n)
        for j in range(int(count.max()) if n else 0):
            sel = np.nonzero((count > j) & (tri < 0))[0]
            if not len(sel):
                continue
            t = ids[first[sel] + j]
            dd = d[sel]
            e1, e2, v0 = self._e1[t], self._e2[t], self._v0[t]
            p = np.cross(dd, e2)
            det = np.einsum("ij,ij->i", e1, p)
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / det
                s = -v0
                u = np.einsum("ij,ij->i", s, p) * inv
                q = np.cross(s, e1)
                v = np.einsum("ij,ij->i", dd, q) * inv
                depth = np.einsum("ij,ij->i", e2, q) * inv
                eps = 1e-9
                ok = (np.abs(det) > 1e-15) & (u >= -eps) & (v >= -eps) & (u + v <= 1 + eps) & (depth > 0)
            tri[sel[ok]], b1[sel[ok]], b2[sel[ok]] = t[ok], u[ok], v[ok]
        return tri, b1, b2

    def project(self, p: np.ndarray) -> np.ndarray:
        """(..., 3) rays -> (..., 2) eye pixel coordinates; NaN where the mesh has no triangle."""
        shape = p.shape[:-1]
        d = p.reshape(-1, 3).astype(float)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        tri, b1, b2 = self._hit(d)
        out = np.full((len(d), 2), np.nan)
        ok = tri >= 0
        Q = self.px[self.tris[tri[ok]]]
        out[ok] = Q[:, 0] * (1 - b1[ok] - b2[ok])[:, None] + Q[:, 1] * b1[ok][:, None] + Q[:, 2] * b2[ok][:, None]
        return out.reshape(*shape, 2)

    def covers(self, p: np.ndarray) -> np.ndarray:
        return ~np.isnan(self.project(p)[..., 0])

    # ---------------------------------------------------------------- pixels -> rays
    def rays_at(self, uv: np.ndarray) -> np.ndarray:
        """Unit rays (N, 3) of eye pixel coordinates (N, 2); NaN outside the mesh."""
        starts, ids = self._cells2
        n = len(uv)
        cell = np.floor((uv[:, ::-1] - self._origin2[::-1]) / self._cell2).astype(np.int64)
        inside = np.all((cell >= 0) & (cell < np.array(self._shape2)), axis=1)
        c = np.where(inside, _flat(np.clip(cell, 0, np.array(self._shape2) - 1), self._shape2), 0)
        first, count = starts[c], np.where(inside, starts[c + 1] - starts[c], 0)
        out = np.full((n, 3), np.nan)
        found = np.zeros(n, bool)
        for j in range(int(count.max()) if n else 0):
            sel = np.nonzero((count > j) & ~found)[0]
            if not len(sel):
                continue
            t = ids[first[sel] + j]
            Q = self.px[self.tris[t]]
            a, b, c2 = Q[:, 0], Q[:, 1], Q[:, 2]
            v0, v1, v2 = b - a, c2 - a, uv[sel] - a
            den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
            with np.errstate(divide="ignore", invalid="ignore"):
                w1 = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
                w2 = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
            eps = 1e-9
            ok = (np.abs(den) > 1e-12) & (w1 >= -eps) & (w2 >= -eps) & (w1 + w2 <= 1 + eps)
            P = self._v0[t] + self._e1[t] * w1[:, None] + self._e2[t] * w2[:, None]
            out[sel[ok]] = P[ok] / np.linalg.norm(P[ok], axis=1, keepdims=True)
            found[sel[ok]] = True
        return out

    def scaled(self, s: float) -> "MeshEye":
        """The same mesh on the eye resized by ``s``."""
        return MeshEye(self.dirs, (self.px + 0.5) * s - 0.5, self.tris, int(round(self.width * s)),
                       int(round(self.height * s)))

    def describe(self) -> str:
        lon = np.degrees(np.arctan2(self.dirs[:, 0], self.dirs[:, 2]))
        lat = np.degrees(np.arctan2(-self.dirs[:, 1], np.hypot(self.dirs[:, 0], self.dirs[:, 2])))
        return (f"mesh (yaw {lon.min():.0f}..{lon.max():.0f}, pitch {lat.min():.0f}..{lat.max():.0f} deg, "
                f"{len(self.tris)} triangles)")
