"""The report's pictures (``site.py`` builds the pages around them): the overlay video (the
clip at its own rate with the nearest row's labels and depth on a fixed metric scale), the
top-down trajectory, the filter's timeline, the rectification check and the thumbnail."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..dataset.depth import decode_png_mm
from ..dataset.report import draw_row
from ..workspace import Workspace

THUMB_W = 160


def png(fig) -> bytes:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight", metadata={"Software": None})
    import matplotlib.pyplot as plt

    plt.close(fig)
    return buf.getvalue()


DEPTH_RANGE_M = (0.5, 20.0)  # the depth panel's colour scale: log-spaced, near warm, the same in every report


def depth_colour(depth_m: np.ndarray) -> np.ndarray:
    """RGB of a depth map (metres, 0 invalid) on the fixed scale ``DEPTH_RANGE_M``; invalid is black."""
    lo, hi = DEPTH_RANGE_M
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.clip(np.log(np.maximum(depth_m, 1e-6) / lo) / np.log(hi / lo), 0, 1)
    col = cv2.applyColorMap(((1.0 - t) * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
    col[~(depth_m > 0)] = 0
    return col


def _depth_legend(width: int) -> np.ndarray:
    """A colour bar of the depth scale with its metres marked, ``width`` pixels wide."""
    lo, hi = DEPTH_RANGE_M
    bar = np.zeros((34, width, 3), np.uint8)
    d = lo * (hi / lo) ** (np.arange(width) / max(width - 1, 1))
    bar[:14] = depth_colour(np.tile(d, (14, 1)))
    for m in (0.5, 1, 2, 5, 10, 20):
        x = int(round(np.log(m / lo) / np.log(hi / lo) * (width - 1)))
        text = f"{m:g} m" if m == 20 else f"{m:g}"
        cv2.line(bar, (x, 10), (x, 16), (255, 255, 255), 1)
        cv2.putText(bar, text, (min(max(x - 6, 0), width - 8 * len(text)), 29), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (255, 255, 255), 1, cv2.LINE_AA)
    return bar


def overlay_frame(row: dict[str, Any], image: np.ndarray | None) -> np.ndarray:
    """A frame (or the row's own view) with the row's labels, beside the row's depth and its legend."""
    img = draw_row(row, image)
    if row.get("depth_png"):
        col = depth_colour(decode_png_mm(row["depth_png"][-1]))
        col = cv2.resize(col, (round(col.shape[1] * img.shape[0] / col.shape[0]), img.shape[0]),
                         interpolation=cv2.INTER_NEAREST)
        legend = _depth_legend(col.shape[1])
        col[-legend.shape[0]:] = legend
        img = np.concatenate([img, col], axis=1)
    return img


def overlay_video(rows: list[dict[str, Any]], clip_dir: Path, path: Path) -> tuple[bytes, float]:
    """The clip at its own (odometry) rate, each frame with the labels of the nearest row, as a
    browser-playable H.264 MP4 (yuv420p, faststart); returns its duration in s. Without the
    rectified clip: the rows' own views at the label rate."""
    from ..clips import RectifiedClip
    from ..video.io import H264Writer

    clip = RectifiedClip(clip_dir)
    times = np.array([r["timestamp_s"] for r in rows])
    if clip.exists():
        rate = float(clip.calib.get("rate_hz") or 10.0)
        frames = ((rows[int(np.argmin(np.abs(times - t)))], left) for _, t, left, _ in clip.pairs())
    else:
        dts = np.diff(times)
        rate = max(1, int(round(1.0 / float(np.median(dts))))) if len(dts) else 1
        frames = ((r, None) for r in rows)
    tmp = path.with_name(".tmp-" + path.name)
    n, w = 0, None
    try:
        for row, image in frames:
            img = overlay_frame(row, image)
            img = np.ascontiguousarray(img[:img.shape[0] // 2 * 2, :img.shape[1] // 2 * 2])
            if w is None:
                w = H264Writer(tmp, img.shape[1], img.shape[0], rate, crf=23, faststart=True,
                               options={"profile": "main"})
            w.write(img)
            n += 1
    finally:
        if w is not None:
            w.close()
    data = tmp.read_bytes()
    tmp.unlink()
    return data, n / rate


def trajectory_png(ws: Workspace, clip_id: str, figures: dict[str, Any]) -> bytes | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..geometry.poses import read_tum

    tums = ws.trajectories(clip_id)
    if not tums:
        return None
    ratio: dict[float, float] = {}
    q = ws.quality_path(clip_id)
    if q.is_file():
        from ..odometry.quality import read_quality

        ratio = {round(r["timestamp_s"], 4): r["inlier_ratio"] for r in read_quality(q) if "inlier_ratio" in r}
    fig, ax = plt.subplots(figsize=(5.5, 5))
    sc = None
    ends = figures.get("ends") or []
    for k, p in enumerate(tums):
        t, poses = read_tum(p)
        x, z = poses[:, 0, 3], poses[:, 2, 3]
        c = [ratio.get(round(float(v), 4), np.nan) for v in t]
        ax.plot(x, z, color="#bbb", lw=1, zorder=1)
        sc = ax.scatter(x, z, c=c, cmap="viridis", vmin=0, vmax=1, s=9, zorder=2)
        ax.annotate(f"{p.name}\nstart {t[0]:.1f} s", (x[0], z[0]), fontsize=7, color="#1a7f37")
        why = ends[k] if k < len(ends) else ""
        ax.annotate(f"end {t[-1]:.1f} s" + (f": {why}" if why else ""), (x[-1], z[-1]), fontsize=7, color="#cf222e")
    if sc is not None:
        fig.colorbar(sc, ax=ax, label="VO inlier ratio")
    ax.set_xlabel("x (m, right)")
    ax.set_ylabel("z (m, forward)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(f"{clip_id}: top-down trajectory, {figures.get('length_m', 0):.1f} m")
    return png(fig)


def filter_png(decision: dict[str, Any]) -> bytes | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    wins = decision.get("windows") or []
    if not wins:
        return None
    cfg = decision.get("config") or {}
    fig, ax = plt.subplots(figsize=(7, 2.8))
    mid = [(w["start_s"] + w["end_s"]) / 2 for w in wins]
    speed = [(w.get("scores", {}).get("motion") or {}).get("speed_mps") for w in wins]
    for w in wins:
        ax.axvspan(w["start_s"], w["end_s"], color="#d8f5d0" if w.get("keep") else "#f8d7d7", alpha=0.6, lw=0)
    ax.step(mid, [np.nan if v is None else v for v in speed], where="mid", color="#0969da", label="motion speed (m/s)")
    thr = (cfg.get("motion") or {}).get("min_speed_mps")
    if thr is not None:
        ax.axhline(thr, color="#0969da", ls="--", lw=1, label=f"min speed {thr:g} m/s")
    pyes = [(w.get("scores", {}).get("qwen2vl") or {}).get("p_yes") for w in wins]
    if any(v is not None for v in pyes):
        ax.plot(mid, [np.nan if v is None else v for v in pyes], "o-", color="#8250df", label="Qwen2-VL P(yes)")
        t = (cfg.get("qwen2vl") or {}).get("threshold")
        if t is not None:
            ax.axhline(t, color="#8250df", ls="--", lw=1, label=f"P(yes) threshold {t:g}")
    for s in decision.get("spans") or []:
        ax.annotate("", xy=(s[1], 0), xytext=(s[0], 0), arrowprops={"arrowstyle": "<->", "color": "#1a7f37"})
    ax.set_xlabel("source time (s)")
    ax.set_title("filter: kept (green) and dropped (red) windows; kept spans on the axis")
    ax.legend(fontsize=7, loc="upper right")
    return png(fig)


def rectify_png(clip_dir: Path, calib: dict[str, Any]) -> bytes | None:
    """Residual vertical disparity of matched features on a few rectified pairs, as a histogram."""
    import av
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..clips import RectifiedClip
    from ..geometry.rectify import vertical_residual

    clip = RectifiedClip(clip_dir)
    if not clip.exists():
        return None
    n = len(clip.frames["frame_index"])
    want = set(np.linspace(0, n - 1, min(6, n)).round().astype(int).tolist())
    dy = []
    with av.open(str(clip.video)) as c:
        for i, f in enumerate(c.decode(c.streams.video[0])):
            if i in want:
                g = f.to_ndarray(format="gray")
                w = g.shape[1] // 2
                dy.append(vertical_residual(g[:, :w].copy(), g[:, w:].copy()))
            if i >= max(want):
                break
    dy = np.abs(np.concatenate(dy)) if dy else np.zeros(0)
    fig, ax = plt.subplots(figsize=(5, 2.8))
    ax.hist(dy, bins=np.linspace(0, max(2.0, float(dy.max()) if dy.size else 2.0), 40), color="#0969da")
    if dy.size:
        ax.axvline(np.percentile(dy, 90), color="#cf222e", ls="--", lw=1, label=f"p90 {np.percentile(dy, 90):.2f} px")
    mis = (calib.get("misalignment") or {}).get("euler_xyz_deg") or [0, 0, 0]
    ax.set_title(f"residual |dy| of {dy.size} matches; lens rotation {', '.join(f'{v:+.3f}' for v in mis)} deg")
    ax.set_xlabel("|dy| (px)")
    ax.legend(fontsize=7)
    return png(fig)


def thumb(rows: list[dict[str, Any]], clip_dir: Path) -> bytes | None:
    from ..clips import RectifiedClip

    img = None
    if rows:
        img = cv2.imdecode(np.frombuffer(rows[len(rows) // 2]["left_jpeg"], np.uint8), cv2.IMREAD_COLOR)
    else:
        clip = RectifiedClip(clip_dir)
        if clip.exists():
            for _, _, left, _ in clip.pairs():
                img = cv2.cvtColor(left, cv2.COLOR_RGB2BGR)
                break
    if img is None:
        return None
    img = cv2.resize(img, (THUMB_W, round(img.shape[0] * THUMB_W / img.shape[1])), interpolation=cv2.INTER_AREA)
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])[1].tobytes()
