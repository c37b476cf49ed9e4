"""Image helpers shared by the stages that track features in rectified views."""

from __future__ import annotations

import cv2
import numpy as np

LK = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))


def match_brightness(src: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """``src`` (uint8) with ``ref``'s mean and contrast. The two lenses never expose alike, and
    Lucas-Kanade reads a brightness gain as motion: match before tracking across the pair."""
    (sm,), (ss,) = cv2.meanStdDev(src)
    (rm,), (rs,) = cv2.meanStdDev(ref)
    gain = float(rs[0]) / max(float(ss[0]), 1e-3)
    lut = np.clip((np.arange(256) - float(sm[0])) * gain + float(rm[0]), 0, 255).astype(np.uint8)
    return cv2.LUT(src, lut)


def track_lk(a: np.ndarray, b: np.ndarray, pts: np.ndarray, guess: np.ndarray | None = None,
             fb_px: float | None = 0.5, levels: int | None = None, win: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pyramidal LK of ``pts`` (N, 2) from image a to b with a forward-backward check:
    (positions in b (N, 2), ok (N,)). ``guess``: predicted positions in b; the backward pass then
    starts from the reverse prediction, so the check stays as strict as without one; ``fb_px``
    None: no backward pass (for matches checked against others: half the cost). ``levels``:
    pyramid levels above the image (default ``LK``'s 3); a good guess needs fewer, and each
    level costs about a sixth of the time; ``win``: the window's side (default 21)."""
    kw = dict(LK, maxLevel=LK["maxLevel"] if levels is None else levels)
    if win is not None:
        kw["winSize"] = (win, win)
    p = pts.reshape(-1, 1, 2).astype(np.float32)
    g = None if guess is None else guess.reshape(-1, 1, 2).astype(np.float32)
    flags = 0 if g is None else cv2.OPTFLOW_USE_INITIAL_FLOW
    nxt, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p, None if g is None else g.copy(), flags=flags, **kw)
    if fb_px is None:
        return nxt.reshape(-1, 2), st.ravel() == 1
    back, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, nxt, None if g is None else nxt - (g - p), flags=flags, **kw)
    ok = (st.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm((back - p).reshape(-1, 2), axis=1) < fb_px)
    return nxt.reshape(-1, 2), ok


def sharpness(img: np.ndarray) -> float:
    """Variance of the Laplacian over the image's variance, at half size: falls with motion blur,
    not with an exposure or gain change."""
    small = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)
    lap_sd, img_sd = cv2.meanStdDev(cv2.Laplacian(small, cv2.CV_32F))[1], cv2.meanStdDev(small)[1]
    return float(lap_sd[0, 0]) ** 2 / max(float(img_sd[0, 0]) ** 2, 1.0)
