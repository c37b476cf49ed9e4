"""Probe a media file: container facts, VR180 layout and projection, and a content check.

The layout comes from (in order) the manifest's ``layout``, Google's spherical metadata
(st3d/sv3d boxes, or FFmpeg's frame side data for other containers), or the content itself.
Whatever decides it, the content must agree: the two eyes of a stereo frame are two views of
one scene, so features match with a small vertical offset and a one-sided horizontal shift;
one picture twice (mono uploaded as stereo) or two unrelated pictures are refused.
"""

from __future__ import annotations

import math
import struct
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from . import spherical


class Refused(Exception):
    """Valid media that is not usable VR180 stereo (mono, flat, unsupported projection)."""


class Broken(Exception):
    """A file that cannot be read as media (empty, truncated, corrupt)."""


@dataclass
class ProbeResult:
    container: str
    codec: str
    width: int
    height: int
    fps: float
    duration_s: float
    frames: int
    bytes: int
    has_audio: bool
    layout: str  # sbs, rl, tb
    layout_source: str  # manifest, metadata, content
    projection: str  # equirect
    projection_source: str  # metadata, assumed
    eye_width: int
    eye_height: int
    eye_hfov_deg: float
    eye_vfov_deg: float
    metadata: dict[str, Any] = field(default_factory=dict)
    content: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def eye_rects(layout: str, width: int, height: int) -> tuple[tuple[int, int, int, int], tuple[int, int, int, int]]:
    """(x, y, w, h) of the left and right eye inside a frame."""
    if layout == "sbs":
        w = width // 2
        return (0, 0, w, height), (w, 0, w, height)
    if layout == "rl":
        w = width // 2
        return (w, 0, w, height), (0, 0, w, height)
    if layout == "tb":
        h = height // 2
        return (0, 0, width, h), (0, h, width, h)
    raise ValueError(f"not a stereo layout: {layout!r}")


def split_eyes(frame: np.ndarray, layout: str) -> tuple[np.ndarray, np.ndarray]:
    (lx, ly, lw, lh), (rx, ry, rw, rh) = eye_rects(layout, frame.shape[1], frame.shape[0])
    return frame[ly:ly + lh, lx:lx + lw], frame[ry:ry + rh, rx:rx + rw]


def _side_data_metadata(frame) -> dict[str, Any]:
    """Stereo/spherical info from FFmpeg frame side data (AVStereo3D / AVSphericalMapping)."""
    out: dict[str, Any] = {}
    for key, value in frame.side_data.items():
        name = str(key).split(".")[-1]
        raw = bytes(value)
        if name == "STEREO3D" and len(raw) >= 8:
            typ, flags = struct.unpack("<ii", raw[:8])
            mode = {0: "mono", 1: "sbs", 2: "tb"}.get(typ)
            if mode == "sbs" and flags & 1:
                mode = "rl"
            out["stereo"] = mode or f"unsupported(type {typ})"
        elif name == "SPHERICAL" and len(raw) >= 32:
            proj = struct.unpack("<I", raw[:4])[0]
            out["projection"] = {0: "equirect", 1: "cubemap", 2: "equirect", 5: "fisheye"}.get(proj, f"other({proj})")
            left, top, right, bottom = (v / 2**32 for v in struct.unpack("<IIII", raw[16:32]))
            if proj == 2:
                out["bounds"] = (top, bottom, left, right)
    return out


def _gray_small(img: np.ndarray, max_w: int = 640) -> np.ndarray:
    g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    if g.shape[1] > max_w:
        s = max_w / g.shape[1]
        g = cv2.resize(g, (max_w, max(1, int(round(g.shape[0] * s)))), interpolation=cv2.INTER_AREA)
    return g


def stereo_evidence(left: np.ndarray, right: np.ndarray) -> dict[str, float]:
    """How much two eye images look like a stereo pair of one scene.

    Returns the parallax ratio (mean |L - R| after matching R's brightness to L, divided by
    L's own mean one-pixel-shift difference: ~0 for one picture twice, whatever compression
    added; several for a real pair, whose near structure shifts by pixels), the correlation
    of the eyes' hue-saturation
    histograms (two eyes of one scene have nearly the same colours; works without texture),
    the fraction of left ORB features matched in the right eye with a stereo-like shift
    (|dy| small, dx not strongly negative), and the 90th percentile of |dx| of those matches
    (0 for one picture twice).
    """
    hist = []
    for img in (left, right):
        hsv = cv2.cvtColor(np.ascontiguousarray(img[::4, ::4]), cv2.COLOR_RGB2HSV) if img.ndim == 3 else None
        if hsv is None:
            hist.append(cv2.calcHist([np.ascontiguousarray(img[::4, ::4])], [0], None, [32], [0, 256]))
        else:
            hist.append(cv2.calcHist([hsv], [0, 1], None, [30, 16], [0, 180, 0, 256]))
    hist_corr = float(cv2.compareHist(hist[0], hist[1], cv2.HISTCMP_CORREL))
    gl, gr = _gray_small(left), _gray_small(right)
    if gl.shape != gr.shape:
        gr = cv2.resize(gr, (gl.shape[1], gl.shape[0]), interpolation=cv2.INTER_AREA)
    fl, fr = gl.astype(np.float32), gr.astype(np.float32)
    fr = (fr - fr.mean()) / max(float(fr.std()), 1e-3) * float(fl.std()) + float(fl.mean())
    diff = float(np.mean(np.abs(fl - fr)))
    texture = float(np.mean(np.abs(fl[:, 1:] - fl[:, :-1])))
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


def _decode_at(container, stream, t: float, tolerance_s: float) -> np.ndarray | None:
    """The frame shown at ``t`` seconds (RGB), or None if none decodes within ``tolerance_s``
    (a truncated file seeks back to the last frames it still has)."""
    import av

    shown = None
    try:
        container.seek(int(max(t, 0) / stream.time_base), stream=stream, backward=True, any_frame=False)
        for frame in container.decode(stream):
            if frame.time is not None and frame.time > t + 1e-6 and shown is not None:
                break
            shown = frame
    except (av.error.FFmpegError, OSError, ValueError):
        pass
    if shown is None or (shown.time is not None and shown.time < t - tolerance_s):
        return None
    return shown.to_ndarray(format="rgb24")


def _open(path: Path):
    """The opened container, its video stream and first decoded frame; Broken/Refused with the reason."""
    import av

    if path.stat().st_size == 0:
        raise Broken("empty file (0 bytes)")
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError, ValueError) as e:
        raise Broken(f"not a readable media file ({type(e).__name__}: {e})") from None
    try:
        if not container.streams.video:
            kinds = sorted({s.type for s in container.streams}) or ["none"]
            raise Refused(f"no video stream (streams: {', '.join(kinds)}): audio-only or not a video")
        vs = container.streams.video[0]
        vs.thread_type = "AUTO"
        first = None
        try:
            for frame in container.decode(vs):
                first = frame
                break
        except (av.error.FFmpegError, ValueError) as e:
            raise Broken(f"the first frame does not decode ({type(e).__name__}: {e})") from None
        if first is None:
            raise Broken("no frame decodes: truncated or corrupt")
    except BaseException:
        container.close()
        raise
    return container, vs, first


def _timing(container, vs) -> tuple[int, int, float, float]:
    """(width, height, fps, duration_s) of the video stream."""
    cc = vs.codec_context
    rate = vs.average_rate or vs.guessed_rate or vs.base_rate
    fps = float(rate) if rate else 0.0
    if vs.duration is not None and vs.time_base is not None:
        duration = float(vs.duration * vs.time_base)
    elif container.duration is not None:
        duration = container.duration / 1e6
    else:
        duration = 0.0
    if cc.width <= 0 or cc.height <= 0 or fps <= 0:
        raise Broken(f"video stream without a usable size or frame rate ({cc.width}x{cc.height} at {fps} fps)")
    return cc.width, cc.height, fps, duration


def _metadata(path: Path, container, first) -> dict[str, Any]:
    """Spherical metadata: our MP4 box parser, else FFmpeg's frame side data."""
    meta = {"st3d": None, "sv3d": None, "bounds": None, "source": "none"}
    sph = spherical.read(path) if container.format.name.startswith("mov") else spherical.SphericalInfo(None, None, None)
    if sph.stereo or sph.projection:
        meta.update(st3d=sph.stereo, sv3d=sph.projection, bounds=sph.bounds, source="mp4 boxes")
    else:
        sd = _side_data_metadata(first)
        if sd:
            meta.update(st3d=sd.get("stereo"), sv3d=sd.get("projection"), bounds=sd.get("bounds"), source="frame side data")
    return meta


def _layout(layout_override: str | None, meta: dict[str, Any]) -> tuple[str, str]:
    """(layout, where it came from); "" when the content must decide."""
    if layout_override:
        if layout_override == "mono":
            raise Refused("mono: the manifest says layout=mono; StereoUrban needs stereo")
        return layout_override, "manifest"
    if meta["st3d"] == "mono":
        raise Refused("mono: st3d metadata says monoscopic")
    if meta["st3d"] in ("sbs", "rl", "tb"):
        return meta["st3d"], "metadata"
    if meta["st3d"]:
        raise Refused(f"stereo mode {meta['st3d']} not supported")
    return "", "content"


def _projection(meta: dict[str, Any], layout_source: str) -> tuple[float, float, str]:
    """(horizontal FOV, vertical FOV, where it came from) of an eye."""
    if meta["sv3d"] == "mesh":
        raise Refused("fisheye mesh projection not supported yet (YouTube 'mesh' formats): "
                      "re-download an equirectangular format")
    if meta["sv3d"] in ("cubemap", "fisheye"):
        raise Refused(f"{meta['sv3d']} projection not supported yet")
    if meta["sv3d"] == "equirect":
        b = meta["bounds"] or (0.0, 0.0, 0.0, 0.0)
        return 360.0 * (1 - b[2] - b[3]), 180.0 * (1 - b[0] - b[1]), "metadata"
    if layout_source == "manifest":
        return 180.0, 180.0, "assumed (manifest layout, no sv3d)"
    if meta["st3d"]:
        raise Refused("stereo metadata but no projection (sv3d): a flat 3D video, not VR180; "
                      "set layout in the manifest to treat it as 180-degree equirect")
    return 180.0, 180.0, "assumed (no metadata)"


def _frames_across(container, vs, first, duration: float, fps: float, n: int) -> list[np.ndarray]:
    """RGB frames spread over the file (the first included); Broken if the file is truncated."""
    times = [duration * (i + 0.5) / n for i in range(n)] if duration > 0 else [0.0]
    frames = [first.to_ndarray(format="rgb24")]
    tol = max(2.5 / fps, 0.5)
    for t in times[1:]:
        img = _decode_at(container, vs, t, tol)
        if img is None:
            raise Broken(f"truncated or corrupt: no frame decodes at {t:.1f} s of {duration:.1f} s")
        frames.append(img)
    last_t = max(0.0, duration - 1.0 / fps * 2)
    if duration > 0 and _decode_at(container, vs, last_t, tol) is None:
        raise Broken(f"truncated: no frame decodes near the end ({last_t:.1f} s of {duration:.1f} s)")
    return frames


def _check_content(frames: list[np.ndarray], layout: str, said: str, mono_max_parallax: float,
                   min_match_ratio: float) -> dict[str, Any]:
    """The stereo evidence of the halves (medians over the frames); Refused when they are one
    picture twice, unrelated pictures, or not two views of one scene."""
    ev = [stereo_evidence(*split_eyes(f, layout)) for f in frames]
    content = {k: float(np.median([e[k] for e in ev])) for k in ev[0]}
    content["frames_checked"] = len(frames)
    if content["parallax_ratio"] < mono_max_parallax:
        raise Refused(f"mono: both halves identical (parallax ratio {content['parallax_ratio']:.2f} < "
                      f"{mono_max_parallax:g}, p90 |dx| {content['dx_p90_px']:.2f} px): "
                      "a monoscopic video in a stereo frame")
    if content["hist_corr"] < 0.5:
        raise Refused(f"{said}the {layout} halves are two unrelated pictures: their colours differ "
                      f"(histogram correlation {content['hist_corr']:.2f})")
    if content["features"] >= 30 and content["stereo_match_ratio"] < min_match_ratio:
        raise Refused(f"{said}the {layout} halves are not two views of one scene: only "
                      f"{100 * content['stereo_match_ratio']:.0f}% of features match with a stereo shift "
                      f"(need {100 * min_match_ratio:.0f}%)")
    return content


def probe(path: str | Path, layout_override: str | None = None, check_frames: int = 4, min_eye_px: int = 256,
          mono_max_parallax: float = 1.2, min_match_ratio: float = 0.15) -> ProbeResult:
    """Probe ``path``. Raises Broken (unreadable) or Refused (not usable VR180 stereo) with the reason."""
    path = Path(path)
    container, vs, first = _open(path)
    with container:
        width, height, fps, duration = _timing(container, vs)
        meta = _metadata(path, container, first)
        layout, layout_source = _layout(layout_override, meta)
        hfov, vfov, projection_source = _projection(meta, layout_source)
        frames = _frames_across(container, vs, first, duration, fps, max(1, check_frames))
        if not layout:
            layout = _detect_layout(frames, width, height, mono_max_parallax, min_match_ratio)
        said = (f"metadata says {meta['st3d']} {meta['sv3d'] or 'no projection'} {hfov:g}x{vfov:g} deg, but "
                if meta["st3d"] else "")
        content = _check_content(frames, layout, said, mono_max_parallax, min_match_ratio)
        (_, _, ew, eh), _ = eye_rects(layout, width, height)
        if min(ew, eh) < min_eye_px:
            raise Refused(f"eye too small: {ew}x{eh} px (minimum {min_eye_px})")
        frames_est = int(vs.frames) if vs.frames else int(round(duration * fps))
        return ProbeResult(
            container=container.format.name, codec=vs.codec_context.name, width=width, height=height, fps=fps,
            duration_s=duration, frames=frames_est, bytes=path.stat().st_size, has_audio=bool(container.streams.audio),
            layout=layout, layout_source=layout_source, projection="equirect", projection_source=projection_source,
            eye_width=ew, eye_height=eh, eye_hfov_deg=hfov, eye_vfov_deg=vfov, metadata=meta, content=content)


def _detect_layout(frames: list[np.ndarray], width: int, height: int, mono_max_parallax: float,
                   min_match_ratio: float) -> str:
    """Pick sbs or tb from the content when no metadata says; refuse when neither fits."""
    scores = {}
    for layout in ("sbs", "tb"):
        (_, _, ew, eh), _ = eye_rects(layout, width, height)
        if ew < 16 or eh < 16:
            continue
        ev = [stereo_evidence(*split_eyes(f, layout)) for f in frames[:2]]
        scores[layout] = float(np.median([e["stereo_match_ratio"] for e in ev]))
        if np.median([e["parallax_ratio"] for e in ev]) < mono_max_parallax:
            return layout  # identical halves: the mono check reports it with figures
    best = max(scores, key=scores.get) if scores else None
    if best is None or scores[best] < min_match_ratio:
        detail = ", ".join(f"{k} {100 * v:.0f}%" for k, v in scores.items())
        raise Refused(f"no stereo layout found: no st3d metadata and neither halves match as a stereo pair ({detail})")
    return best


def summarise(p: ProbeResult) -> dict[str, Any]:
    """Key figures for the ledger."""
    return {"layout": p.layout, "layout_source": p.layout_source, "eye": f"{p.eye_width}x{p.eye_height}",
            "fov_deg": f"{p.eye_hfov_deg:g}x{p.eye_vfov_deg:g}", "fps": round(p.fps, 3),
            "duration_s": round(p.duration_s, 3), "codec": p.codec, "size": f"{p.width}x{p.height}",
            "stereo_match_ratio": round(p.content.get("stereo_match_ratio", math.nan), 3)}
