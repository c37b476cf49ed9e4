"""What the pixels say about a stereo frame: are the halves two views of one scene, and is each
eye an image circle (a fisheye lens) or a filled rectangle (an equirect eye)?"""

from __future__ import annotations

import cv2
import numpy as np

from .eyes import eye_rects


class NoLayout(Exception):
    """Neither side-by-side nor top-bottom halves match as a stereo pair."""


def split_eyes(frame: np.ndarray, rects) -> tuple[np.ndarray, np.ndarray]:
    """The two eye images of ``frame`` at ``rects`` ((x, y, w, h) of left and right)."""
    (lx, ly, lw, lh), (rx, ry, rw, rh) = rects
    return frame[ly:ly + lh, lx:lx + lw], frame[ry:ry + rh, rx:rx + rw]


def gray_small(img: np.ndarray, max_w: int = 640) -> np.ndarray:
    g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    if g.shape[1] > max_w:
        s = max_w / g.shape[1]
        g = cv2.resize(g, (max_w, max(1, int(round(g.shape[0] * s)))), interpolation=cv2.INTER_AREA)
    return g


def _balanced_to(img: np.ndarray, ref: np.ndarray, most: float = 1.25) -> np.ndarray:
    """``img`` with each channel's mean moved to ``ref``'s, by a gain of at most ``most`` either
    way: two lenses' exposure and white balance differ by a few percent per channel, which moves
    the hue of every near-grey pixel by many bins; unrelated pictures differ by far more."""
    f = img.astype(np.float32)
    gain = ref.reshape(-1, 3).astype(np.float32).mean(0) / np.maximum(f.reshape(-1, 3).mean(0), 1.0)
    return np.clip(f * np.clip(gain, 1 / most, most), 0, 255).astype(np.uint8)


def stereo_evidence(left: np.ndarray, right: np.ndarray) -> dict[str, float]:
    """How much two eye images look like a stereo pair of one scene.

    Returns the parallax ratio (mean |L - R| after matching R's brightness to L, divided by
    L's own mean one-pixel-shift difference: ~0 for one picture twice, whatever compression
    added; several for a real pair, whose near structure shifts by pixels), the correlation
    of the eyes' hue-saturation
    histograms, the right's colour balanced to the left's (two eyes of one scene have nearly the
    same colours up to their white balance; works without texture),
    the fraction of left ORB features matched in the right eye with a stereo-like shift
    (|dy| small, dx not strongly negative), and the 90th percentile of |dx| of those matches
    (0 for one picture twice).
    """
    hist = []
    for img in (left, _balanced_to(right, left) if right.ndim == 3 and left.ndim == 3 else right):
        hsv = cv2.cvtColor(np.ascontiguousarray(img[::4, ::4]), cv2.COLOR_RGB2HSV) if img.ndim == 3 else None
        if hsv is None:
            hist.append(cv2.calcHist([np.ascontiguousarray(img[::4, ::4])], [0], None, [32], [0, 256]))
        else:
            hist.append(cv2.calcHist([hsv], [0, 1], None, [30, 16], [0, 180, 0, 256]))
    hist_corr = float(cv2.compareHist(hist[0], hist[1], cv2.HISTCMP_CORREL))
    gl, gr = gray_small(left), gray_small(right)
    if gl.shape != gr.shape:
        gr = cv2.resize(gr, (gl.shape[1], gl.shape[0]), interpolation=cv2.INTER_AREA)
    fl, fr = gl.astype(np.float32), gr.astype(np.float32)
    # pixels with an image in either eye: a fisheye's black corners are the same in any pair and
    # would dilute the evidence
    valid = (fl > 16) | (fr > 16)
    if valid.mean() < 0.2:
        valid = np.ones_like(valid)
    fr = (fr - fr[valid].mean()) / max(float(fr[valid].std()), 1e-3) * float(fl[valid].std()) + float(fl[valid].mean())
    diff = float(np.mean(np.abs(fl - fr)[valid]))
    texture = float(np.mean(np.abs(fl[:, 1:] - fl[:, :-1])[valid[:, 1:] & valid[:, :-1]]))
    parallax = diff / max(texture, 1e-3)
    h, w = gl.shape
    # central part of each eye: equirect distortion is mild there and both eyes see it
    crop = (slice(int(0.2 * h), int(0.8 * h)), slice(int(0.15 * w), int(0.85 * w)))
    orb = cv2.ORB_create(nfeatures=1500, fastThreshold=10)
    kl, dl = orb.detectAndCompute(np.ascontiguousarray(gl[crop]), None)
    kr, dr = orb.detectAndCompute(np.ascontiguousarray(gr[crop]), None)
    if dl is None or dr is None or len(kl) < 20 or len(kr) < 20:
        return {"parallax_ratio": parallax, "hist_corr": hist_corr, "features": float(len(kl or [])),
                "stereo_match_ratio": 0.0, "dx_p90_px": 0.0}
    matches = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(dl, dr, k=2)
    good = [m[0] for m in matches if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    pl = np.array([kl[m.queryIdx].pt for m in good]).reshape(-1, 2)
    pr = np.array([kr[m.trainIdx].pt for m in good]).reshape(-1, 2)
    dx, dy = pl[:, 0] - pr[:, 0], pl[:, 1] - pr[:, 1]
    ok = (np.abs(dy) < max(2.0, 0.012 * h)) & (dx > -max(2.0, 0.01 * w)) & (dx < 0.25 * w)
    ratio = float(ok.sum()) / max(len(kl), 1)
    p90 = float(np.percentile(np.abs(dx[ok]), 90)) if ok.any() else 0.0
    return {"parallax_ratio": parallax, "hist_corr": hist_corr, "features": float(len(kl)), "stereo_match_ratio": ratio,
            "dx_p90_px": p90}


def circle_evidence(eye: np.ndarray) -> dict[str, float]:
    """Brightness just inside and outside the inscribed circle of an eye image. A fisheye eye is a
    bright disc on black (its corners hold no image); an equirect eye fills its rectangle, so
    its corners are as bright and textured as the rest, dark scenes included (no edge at the circle)."""
    g = gray_small(eye, 320).astype(np.float32)
    h, w = g.shape
    yy, xx = np.mgrid[0:h, 0:w]
    r = np.hypot(xx - (w - 1) / 2, yy - (h - 1) / 2) / (min(w, h) / 2)
    outside, ring = r > 1.05, (r > 0.8) & (r < 0.93)
    if outside.sum() < 0.02 * g.size:
        return {"corner_mean": float("nan"), "corner_p90": float("nan"), "ring_mean": float(g[ring].mean())}
    return {"corner_mean": float(g[outside].mean()), "corner_p90": float(np.percentile(g[outside], 90)),
            "ring_mean": float(g[ring].mean())}


def is_image_circle(ev: dict[str, float]) -> bool:
    return bool(ev["corner_p90"] < 40 and ev["ring_mean"] - ev["corner_mean"] > 20)


def image_circles(frames: list[np.ndarray], rects) -> tuple[bool, dict[str, float]]:
    """Whether the eyes are image circles (most eyes of most frames), with the median evidence."""
    ev = [circle_evidence(e) for f in frames for e in split_eyes(f, rects)]
    votes = [is_image_circle(e) for e in ev if not np.isnan(e["corner_mean"])]
    med = {k: round(float(np.nanmedian([e[k] for e in ev])), 2) for k in ev[0]}
    return (bool(votes) and sum(votes) > len(votes) / 2), med


def detect_layout(frames: list[np.ndarray], width: int, height: int, mono_max_parallax: float,
                  min_match_ratio: float) -> str:
    """Pick sbs or tb from the content when no metadata says; refuse when neither fits."""
    scores = {}
    for layout in ("sbs", "tb"):
        (_, _, ew, eh), _ = eye_rects(layout, width, height)
        if ew < 16 or eh < 16:
            continue
        ev = [stereo_evidence(*split_eyes(f, eye_rects(layout, width, height))) for f in frames[:2]]
        scores[layout] = float(np.median([e["stereo_match_ratio"] for e in ev]))
        if np.median([e["parallax_ratio"] for e in ev]) < mono_max_parallax:
            return layout  # identical halves: the mono check reports it with figures
    best = max(scores, key=scores.get) if scores else None
    if best is None or scores[best] < min_match_ratio:
        detail = ", ".join(f"{k} {100 * v:.0f}%" for k, v in scores.items())
        raise NoLayout(f"no stereo layout found: no st3d metadata and neither halves match as a stereo pair ({detail})")
    return best
