"""Photo textures at metric scale, with mip-maps, sampled by ``cv2.remap``.

Textures come from scikit-image's bundled photos (no download). Each becomes a seamless
tile (mirrored 2x2) with a mip pyramid; sampling picks two levels from the pixel's footprint
on the surface (trilinear), so distant ground does not alias into shimmering false features.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Material:
    """A tiling texture. ``texels_per_m`` fixes its metric scale on surfaces."""

    name: str
    levels: list[np.ndarray]  # uint8 (h, w, 3), level 0 first; each periodic (mirrored tile)
    texels_per_m: float
    tint: np.ndarray  # float32 (3,), multiplies the texture (0..1 scale)

    def sample(self, u_m: np.ndarray, v_m: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
        """Colour (n, 3) float32 in 0..1 at surface coordinates in metres; trilinear."""
        n = u_m.shape[0]
        out = np.empty((n, 3), np.float32)
        if n == 0:
            return out
        s = self.texels_per_m
        nlev = len(self.levels)
        lev = np.log2(np.maximum(footprint_m * s, 1.0))
        np.clip(lev, 0.0, nlev - 1.001, out=lev)
        l0 = lev.astype(np.int32)
        frac = (lev - l0).astype(np.float32)[:, None]
        us, vs = (u_m * s).astype(np.float32), (v_m * s).astype(np.float32)
        for level in range(nlev - 1):
            idx = np.flatnonzero(l0 == level)
            if idx.size == 0:
                continue
            a = _lookup(self.levels[level], us[idx] / (1 << level), vs[idx] / (1 << level))
            b = _lookup(self.levels[level + 1], us[idx] / (2 << level), vs[idx] / (2 << level))
            f = frac[idx]
            out[idx] = a * (1 - f) + b * f
        out *= self.tint * (1.0 / 255.0)
        return out


def _lookup(tex: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear lookup in a periodic texture at texel coordinates x, y (n,)."""
    h, w = tex.shape[:2]
    n = x.shape[0]
    cols = 2048  # remap works on 2-D maps; keep each side well inside OpenCV's limits
    rows = -(-n // cols)
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:n] = np.mod(x, w)
    my[:n] = np.mod(y, h)
    res = cv2.remap(tex, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_WRAP)
    return res.reshape(-1, 3)[:n].astype(np.float32)


def _seamless_pyramid(img: np.ndarray, min_size: int = 4) -> list[np.ndarray]:
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    img = img[..., :3]
    if img.dtype != np.uint8:
        img = np.clip(img * (255.0 if img.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    # crop to a power-of-two-friendly square-ish size, then mirror into a periodic 2x2 tile
    h, w = img.shape[:2]
    h2, w2 = 1 << int(np.log2(h)), 1 << int(np.log2(w))
    img = cv2.resize(img, (w2, h2), interpolation=cv2.INTER_AREA)
    top = np.concatenate([img, img[:, ::-1]], axis=1)
    tile = np.ascontiguousarray(np.concatenate([top, top[::-1]], axis=0))
    levels = [tile]
    while min(levels[-1].shape[:2]) > min_size:
        levels.append(cv2.pyrDown(levels[-1], borderType=cv2.BORDER_WRAP))
    return levels


@functools.lru_cache(maxsize=None)
def _photo(name: str) -> np.ndarray:
    import skimage.data

    img = getattr(skimage.data, name)()
    if name == "stereo_motorcycle":
        img = img[0]
    return img


def _normalise(img: np.ndarray, mean: float = 128.0, contrast: float = 1.0) -> np.ndarray:
    """Re-centre a photo's brightness so tints control the final colour."""
    f = img.astype(np.float32)
    f = (f - f.mean()) * contrast + mean
    return np.clip(f, 0, 255).astype(np.uint8)


# name -> (skimage photo, metres covered by the photo's width, contrast, tint RGB)
MATERIAL_SPECS: dict[str, tuple[str, float, float, tuple[float, float, float]]] = {
    "asphalt": ("gravel", 1.2, 0.8, (0.55, 0.55, 0.58)),
    "paving": ("brick", 3.0, 0.7, (0.95, 0.92, 0.88)),
    "brick_red": ("brick", 1.4, 1.0, (1.25, 0.72, 0.55)),
    "brick_yellow": ("brick", 1.6, 0.9, (1.2, 1.05, 0.75)),
    "plaster": ("moon", 4.0, 1.4, (1.15, 1.08, 0.98)),
    "stone": ("gravel", 3.0, 0.9, (1.1, 1.08, 1.02)),
    "concrete": ("grass", 5.0, 0.5, (1.0, 1.0, 1.0)),
    "grass": ("grass", 1.0, 1.0, (0.55, 0.95, 0.45)),
    # clothes: woven, mostly plain colours (low contrast), as people wear them
    "cloth_a": ("grass", 0.5, 0.25, (0.35, 0.42, 0.75)),
    "cloth_b": ("grass", 0.5, 0.25, (0.85, 0.3, 0.25)),
    "cloth_c": ("gravel", 0.4, 0.2, (0.92, 0.9, 0.85)),
    "cloth_d": ("grass", 0.5, 0.25, (0.3, 0.55, 0.35)),
    "cloth_e": ("gravel", 0.4, 0.2, (0.95, 0.75, 0.3)),
    "denim": ("gravel", 0.3, 0.3, (0.25, 0.3, 0.5)),
    "dark": ("gravel", 0.3, 0.2, (0.18, 0.18, 0.2)),
    "khaki": ("gravel", 0.3, 0.2, (0.65, 0.58, 0.42)),
    "skin": ("moon", 0.5, 0.3, (1.15, 0.9, 0.75)),
    "hair": ("gravel", 0.2, 0.3, (0.2, 0.14, 0.1)),
    "paint_red": ("coins", 3.0, 0.35, (1.3, 0.35, 0.3)),
    "paint_blue": ("coins", 3.0, 0.35, (0.35, 0.5, 1.2)),
    "paint_grey": ("coins", 3.0, 0.35, (0.9, 0.9, 0.92)),
    "glass": ("clock", 2.0, 0.4, (0.35, 0.42, 0.5)),
    "poster_a": ("coffee", 3.0, 1.0, (1.0, 1.0, 1.0)),
    "poster_b": ("astronaut", 2.5, 1.0, (1.0, 1.0, 1.0)),
    "poster_c": ("rocket", 3.0, 1.0, (1.0, 1.0, 1.0)),
    "poster_d": ("hubble_deep_field", 3.0, 1.0, (1.0, 1.0, 1.0)),
    "metal": ("camera", 1.0, 0.4, (0.5, 0.5, 0.52)),
    "wood": ("horse", 1.5, 0.6, (0.85, 0.65, 0.45)),
}


@functools.lru_cache(maxsize=None)
def material(name: str) -> Material:
    photo, metres, contrast, tint = MATERIAL_SPECS[name]
    img = _photo(photo)
    if img.ndim == 3 and name.startswith(("brick", "paving", "asphalt", "plaster", "stone", "concrete")):
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_RGB2GRAY)
    levels = _seamless_pyramid(_normalise(img, 128.0, contrast) if not name.startswith("poster") else img)
    texels_per_m = levels[0].shape[1] / 2 / metres  # one photo (half the mirrored tile) spans `metres`
    return Material(name, levels, texels_per_m, np.asarray(tint, np.float32))


FACADES = ("brick_red", "brick_yellow", "plaster", "stone", "concrete")
POSTERS = ("poster_a", "poster_b", "poster_c", "poster_d")
CLOTHES = ("cloth_a", "cloth_b", "cloth_c", "cloth_d", "cloth_e")
TROUSERS = ("denim", "dark", "khaki")
PAINTS = ("paint_red", "paint_blue", "paint_grey")
