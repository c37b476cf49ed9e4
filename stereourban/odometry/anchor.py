"""Tracks held to their first view: each tracked point's patch from the frame that created it,
matched into the later frames the adjustments see (the VO's keyframes and the frames the rig's
self-calibration observes) through an affine warp (inverse-compositional Lucas-Kanade, batched
over the tracks).

Why: frame-to-frame LK finds the shift that best moves the last frame's window onto this one.
Walking forward, the window grows a few percent a frame and leans where the texture is, so the
chained track slides along its surface a few hundredths of a pixel a frame. On the benchmark's
48 s walks a tenth of the points ended more than 3 px from where the scene puts them, with every
error under the fit's cut. A slide reads as a point nearer or farther than its stereo match
says, and the rig's self-calibration takes that for a yaw. An affine warp takes in the zoom and
the slant, and the first patch does not drift.

The chained LK still gives the start (and the pyramid the large moves); the warp needs only a
few steps from there. Where the first patch no longer matches (an occlusion, a light change the
normalisation cannot take, a warp that has collapsed) the track starts again from this frame's
patch: it keeps its chained position, and its drift counts from there.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

SIDE = 15  # the patch's side (px), the VO's LK window
ITERATIONS = 2  # warp steps a frame: the start is within a few hundredths of a pixel after the first frames
MIN_ZNCC = 0.9  # below this normalised correlation with the first patch the track starts again
MAX_MOVE_PX = 1.5  # a warp that moves the chained position more than this is a wrong match
MAX_ZOOM = 3.0  # a warp's area change beyond this either way: the patch starts again

_h = SIDE // 2
_gy, _gx = np.mgrid[-_h:_h + 1, -_h:_h + 1].astype(np.float32)
_GX, _GY = _gx.ravel(), _gy.ravel()  # (n,) the patch's offsets from its centre
# a Gaussian weight: the window's rim, where a slant or a nearer surface enters first, counts least
_W = np.exp(-(_GX**2 + _GY**2) / (2 * (SIDE / 3.0) ** 2)).astype(np.float32)
_W /= _W.sum()
_OX = np.concatenate([_GX, _GX + 0.5, _GX - 0.5, _GX, _GX])  # the patch and its gradients' samples
_OY = np.concatenate([_GY, _GY, _GY, _GY + 0.5, _GY - 0.5])


def _sample(img: np.ndarray, A: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``img`` (float32) at u + A (x, y) over the patch's grid: (P, n)."""
    mx = A[:, 0, 0, None] * _GX + A[:, 0, 1, None] * _GY + u[:, 0, None]
    my = A[:, 1, 0, None] * _GX + A[:, 1, 1, None] * _GY + u[:, 1, None]
    return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


@dataclass
class Anchors:
    """The first patches of a VO's tracks, row for row with its track arrays: the zero-mean
    patches (P, n), their weighted steepest-descent images (P, 6, n), the inverse Gauss-Newton
    matrices (P, 6, 6) and each track's current warp (P, 2, 2; its translation is the track's
    position)."""

    patch: np.ndarray
    descent: np.ndarray
    hinv: np.ndarray
    warp: np.ndarray

    @classmethod
    def empty(cls) -> "Anchors":
        n = len(_GX)
        return cls(np.zeros((0, n), np.float32), np.zeros((0, 6, n), np.float32), np.zeros((0, 6, 6), np.float32),
                   np.zeros((0, 2, 2), np.float32))

    @classmethod
    def of(cls, img: np.ndarray, uv: np.ndarray) -> "Anchors":
        """The patches of float32 image ``img`` at pixels ``uv`` (P, 2)."""
        uv = np.asarray(uv, np.float32).reshape(-1, 2)
        if not len(uv):
            return cls.empty()
        n = len(_GX)
        S = cv2.remap(np.asarray(img, np.float32), _OX + uv[:, :1], _OY + uv[:, 1:], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        T, Tx, Ty = S[:, :n], S[:, n:2 * n] - S[:, 2 * n:3 * n], S[:, 3 * n:4 * n] - S[:, 4 * n:]
        # d patch / d (A - I, u): the warp's four linear terms, then its shift
        sd = np.stack([Tx * _GX, Tx * _GY, Ty * _GX, Ty * _GY, Tx, Ty], 1)
        sdw = sd * _W
        H = sdw @ sd.transpose(0, 2, 1) + 1e-6 * np.eye(6, dtype=np.float32)
        return cls(T - (T @ _W)[:, None], sdw, np.linalg.inv(H).astype(np.float32),
                   np.broadcast_to(np.eye(2, dtype=np.float32), (len(uv), 2, 2)).copy())

    def __len__(self) -> int:
        return len(self.patch)

    def take(self, idx) -> "Anchors":
        """The rows ``idx`` (indices in order, or a mask): itself where that is every row (most
        frames keep every track, and a copy of the patches costs a millisecond)."""
        idx = np.asarray(idx)
        if idx.dtype == bool:
            idx = np.flatnonzero(idx)
        if len(idx) == len(self) and (len(idx) == 0 or (idx[0] == 0 and np.all(np.diff(idx) == 1))):
            return self
        return Anchors(self.patch[idx], self.descent[idx], self.hinv[idx], self.warp[idx])

    def join(self, other: "Anchors") -> "Anchors":
        return Anchors(*(np.concatenate([a, b]) for a, b in
                         zip((self.patch, self.descent, self.hinv, self.warp),
                             (other.patch, other.descent, other.hinv, other.warp))))

    def refine(self, img: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, "Anchors", int]:
        """The tracks' positions in ``img`` (gray) from their chained ones ``uv`` (P, 2): (the
        positions, the anchors carried on (a track whose first patch no longer matches starts
        again from this frame's), how many held to their first patch)."""
        if not len(uv):
            return uv, self, 0
        f = np.asarray(img, np.float32)
        u0 = np.asarray(uv, np.float32)
        A, u = self.warp, u0  # (each step makes new arrays: nothing here is written in place)
        Tm, sdw, hinv = self.patch, self.descent, self.hinv
        Tn = np.sqrt((Tm * Tm) @ _W) + 1e-6
        for step in range(ITERATIONS + 1):
            Iw = _sample(f, A, u)
            Im = Iw - (Iw @ _W)[:, None]  # gain and offset normalised: exposure steps, a colour gap
            In = np.sqrt((Im * Im) @ _W) + 1e-6
            if step == ITERATIONS:
                break
            e = Im * (Tn / In)[:, None] - Tm
            dp = np.einsum("pij,pj->pi", hinv, np.einsum("pjn,pn->pj", sdw, e))
            # the warp composed with the step's inverse: A' = A D^-1, u' = u - A' d
            a, b, c, d = 1 + dp[:, 0], dp[:, 1], dp[:, 2], 1 + dp[:, 3]
            det = a * d - b * c
            Di = np.stack([d, -b, -c, a], 1).reshape(-1, 2, 2) / det[:, None, None]
            A = A @ Di
            u = u - np.einsum("pij,pj->pi", A, dp[:, 4:])
        zncc = ((Im * Tm) @ _W) / (In * Tn)
        area = np.abs(A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0])
        held = ((zncc > MIN_ZNCC) & (np.linalg.norm(u - u0, axis=1) < MAX_MOVE_PX) & np.isfinite(u).all(1)
                & (area > 1 / MAX_ZOOM) & (area < MAX_ZOOM))
        out = np.where(held[:, None], u, u0).astype(np.float32)
        anchors = Anchors(Tm, sdw, hinv, np.where(held[:, None, None], A, self.warp).astype(np.float32))
        lost = np.flatnonzero(~held)
        if len(lost):  # (copies: the arrays may be shared with the anchors this one came from)
            fresh = Anchors.of(f, u0[lost])
            anchors = Anchors(Tm.copy(), sdw.copy(), hinv.copy(), anchors.warp)
            anchors.patch[lost], anchors.descent[lost] = fresh.patch, fresh.descent
            anchors.hinv[lost], anchors.warp[lost] = fresh.hinv, fresh.warp
        return out, anchors, int(held.sum())
