"""Image helpers shared by the stages that track features in rectified views."""

from __future__ import annotations

import cv2
import numpy as np

LK = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))


def match_brightness(src: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """``src`` (uint8) with ``ref``'s mean and contrast. The two lenses never expose alike, and
    Lucas-Kanade reads a brightness gain as motion: match before tracking across the pair."""
    s = src.astype(np.float32)
    return np.clip((s - s.mean()) / max(float(s.std()), 1e-3) * float(ref.std()) + float(ref.mean()), 0, 255).astype(np.uint8)


def track_lk(a: np.ndarray, b: np.ndarray, pts: np.ndarray, guess: np.ndarray | None = None,
             fb_px: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Pyramidal LK of ``pts`` (N, 2) from image a to b with a forward-backward check:
    (positions in b (N, 2), ok (N,))."""
    p = pts.reshape(-1, 1, 2).astype(np.float32)
    if guess is not None:
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p, guess.reshape(-1, 1, 2).astype(np.float32).copy(),
                                              flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **LK)
    else:
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p, None, **LK)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, nxt, None, **LK)
    ok = (st.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm((back - p).reshape(-1, 2), axis=1) < fb_px)
    return nxt.reshape(-1, 2), ok
