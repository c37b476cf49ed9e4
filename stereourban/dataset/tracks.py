"""Point tracks over a context window: a grid of points in the current left view followed
back through every rectified frame of the window by pyramidal Lucas-Kanade with a
forward-backward check, and read out at the N context frames.

Tracking through all frames (10 Hz by default), not from one 1 Hz context frame to the next,
keeps each LK step small. A point that fails the check, or leaves the image, is invisible
from there on (older frames); its position is then 0 and must not be used.
"""

from __future__ import annotations

import numpy as np

from ..video.image import track_lk


def grid(width: int, height: int, cols: int, rows: int) -> np.ndarray:
    """(rows * cols, 2) pixel positions, cell centres, row-major."""
    xs = (np.arange(cols) + 0.5) * width / cols
    ys = (np.arange(rows) + 0.5) * height / rows
    return np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2).astype(np.float32)


def track_back(frames: list[np.ndarray], query: np.ndarray, keep: list[int], fb_px: float = 1.0
               ) -> tuple[np.ndarray, np.ndarray]:
    """Track ``query`` points of ``frames[-1]`` back to ``frames[0]`` (gray uint8, oldest first).

    Returns positions (len(keep), P, 2) and visibility (len(keep), P) at the frame indices
    ``keep`` (ascending, into ``frames``; the last is normally len(frames) - 1).
    """
    n = len(frames)
    h, w = frames[-1].shape[:2]
    pos = query.astype(np.float32).copy()
    vis = np.ones(len(pos), bool)
    wanted = set(keep)
    at: dict[int, tuple[np.ndarray, np.ndarray]] = {n - 1: (pos.copy(), vis.copy())}
    first = min(keep)
    for i in range(n - 1, first, -1):
        idx = np.flatnonzero(vis)
        if len(idx):
            nxt, ok = track_lk(frames[i], frames[i - 1], pos[idx], fb_px=fb_px)
            inside = (nxt[:, 0] >= 0) & (nxt[:, 0] <= w - 1) & (nxt[:, 1] >= 0) & (nxt[:, 1] <= h - 1)
            ok &= inside
            pos[idx[ok]] = nxt[ok]
            vis[idx[~ok]] = False
        if i - 1 in wanted:
            at[i - 1] = (np.where(vis[:, None], pos, 0).astype(np.float32), vis.copy())
    xy = np.stack([at[k][0] for k in keep])
    v = np.stack([at[k][1] for k in keep])
    xy[~v] = 0
    return xy, v
