"""What a shard folder holds: counts per split and scenario, and a contact sheet of samples
with their context positions, waypoints and sub-goal drawn on the left image."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow.parquet as pq

from .depth import decode_png_mm
from .labels import ground_frame
from .loader import decode_jpeg
from .shards import SCENARIOS, SPLITS, read_dataset, shard_files

EYE_HEIGHT_M = 1.6  # when a row has no depth to measure the camera's height above the ground


def shards_report(shards_dir: str | Path) -> dict[str, Any]:
    rec = read_dataset(shards_dir)
    files = shard_files(shards_dir)
    rows = {s: 0 for s in SPLITS}
    tags = {s: {k: 0 for k in SCENARIOS} for s in SPLITS}
    arrived = {s: 0 for s in SPLITS}
    for f in files:
        t = pq.read_table(f, columns=["split", "scenarios", "arrived"])
        for split, sc, a in zip(t["split"].to_pylist(), t["scenarios"].to_pylist(), t["arrived"].to_pylist()):
            rows[split] += 1
            arrived[split] += int(a)
            for k in sc:
                tags[split][k] += 1
    return {"dir": str(shards_dir), "schema_version": rec["schema_version"], "shards": len(files),
            "bytes": sum(f.stat().st_size for f in files), "rows": rows, "arrived": arrived, "scenarios": tags,
            "videos": {s: sorted(v["video_id"] for v in rec["sources"] if v["split"] == s) for s in SPLITS},
            "label_stats": rec.get("label_stats", {})}


def print_shards_report(rep: dict[str, Any]) -> None:
    print(f"{rep['dir']}: {rep['shards']} shard(s), {rep['bytes'] / 1e6:.1f} MB, schema v{rep['schema_version']}")
    print(f"{'split':6} {'rows':>6} {'arrived':>8} {'videos':>6}  " + " ".join(f"{s:>9}" for s in SCENARIOS))
    for s in SPLITS:
        n = rep["rows"][s]
        mix = " ".join(f"{rep['scenarios'][s][k]:>4} {100 * rep['scenarios'][s][k] / n if n else 0:3.0f}%"
                       for k in SCENARIOS)
        print(f"{s:6} {n:>6} {rep['arrived'][s]:>8} {len(rep['videos'][s]):>6}  {mix}")


def _ground_to_image(xy: np.ndarray, pose: np.ndarray, up: np.ndarray, K: np.ndarray, height: float) -> np.ndarray:
    """Ground-plane points (x right, y forward) of the current frame -> pixels (NaN behind the camera)."""
    R = pose[:3, :3]
    right, fwd = ground_frame(pose, up)
    pts = xy[:, :1] * (R.T @ right) + xy[:, 1:] * (R.T @ fwd) - height * (R.T @ up)  # camera coordinates
    uv = np.full((len(xy), 2), np.nan)
    ok = pts[:, 2] > 0.2
    uv[ok] = (pts[ok] @ K.T)[:, :2] / pts[ok, 2:3]
    return uv


def _eye_height(depth: np.ndarray | None, pose: np.ndarray, up: np.ndarray, K: np.ndarray, size: tuple[int, int]) -> float:
    """The camera's height above the ground from the depth of the image's lower middle (mostly
    ground on a walk); EYE_HEIGHT_M when there is no depth."""
    if depth is None or not (depth > 0).any():
        return EYE_HEIGHT_M
    h, w = depth.shape
    sub = depth[int(0.8 * h):, w // 4: 3 * w // 4]
    v, u = np.nonzero(sub > 0)
    if len(v) < 10:
        return EYE_HEIGHT_M
    z = sub[v, u]
    sx, sy = size[0] / w, size[1] / h
    px = (u + w // 4 + 0.5) * sx - 0.5
    py = (v + int(0.8 * h) + 0.5) * sy - 0.5
    rays = np.stack([(px - K[0, 2]) / K[0, 0], (py - K[1, 2]) / K[1, 1], np.ones_like(px)], axis=1) * z[:, None]
    below = -(rays @ (pose[:3, :3].T @ up))
    return float(np.median(below)) if np.median(below) > 0.3 else EYE_HEIGHT_M


def contact_sheet(shards_dir: str | Path, out_png: str | Path, n: int = 8, split: str | None = None,
                  cols: int = 4) -> Path:
    """A grid of ``n`` samples spread over the dataset: the left view with the context positions
    (blue), the future waypoints (green), the sub-goal (red; filled when 'arrived'), and the
    clip, time and scenario tags. Points are drawn on the ground at the camera's height
    measured from the row's depth map."""
    files = shard_files(shards_dir, split)
    cols_needed = ["clip_id", "timestamp_s", "left_jpeg", "intrinsics", "pose", "up", "past_xy", "future_xy",
                   "target_xy", "arrived", "scenarios", "depth_png"]
    handles = [pq.ParquetFile(f) for f in files]
    total = sum(h.metadata.num_rows for h in handles)
    if total == 0:
        raise ValueError(f"{shards_dir}: no rows to draw")
    want = set(np.linspace(0, total - 1, min(n, total)).round().astype(int).tolist())
    tiles, seen = [], 0
    for pf in handles:  # read only the row groups that hold a chosen row, never whole shards
        for g in range(pf.metadata.num_row_groups):
            rows_in = pf.metadata.row_group(g).num_rows
            picked = [i - seen for i in range(seen, seen + rows_in) if i in want]
            if picked:
                t = pf.read_row_group(g, columns=cols_needed)
                tiles += [draw_row({c: t[c][i].as_py() for c in cols_needed}) for i in picked]
            seen += rows_in
    h, w = tiles[0].shape[:2]
    rows = (len(tiles) + cols - 1) // cols
    sheet = np.full((rows * h, min(cols, len(tiles)) * w, 3), 255, np.uint8)
    for k, tile in enumerate(tiles):
        r, c = divmod(k, cols)
        sheet[r * h:(r + 1) * h, c * w:(c + 1) * w] = tile
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out_png), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    return out_png


def draw_row(row: dict, image: np.ndarray | None = None) -> np.ndarray:
    """The row's left view (or ``image``, a frame near it) with its context positions, waypoints,
    sub-goal and tags drawn on it."""
    img = (decode_jpeg(row["left_jpeg"]) if image is None else image).copy()
    fx, fy, cx, cy = row["intrinsics"]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    pose = np.asarray(row["pose"], float).reshape(4, 4)
    up = np.asarray(row["up"], float)
    depth = decode_png_mm(row["depth_png"][-1]) if row.get("depth_png") else None
    height = _eye_height(depth, pose, up, K, (img.shape[1], img.shape[0]))
    for key, colour, r in (("past_xy", (60, 120, 255), 4), ("future_xy", (40, 200, 60), 5)):
        uv = _ground_to_image(np.asarray(row[key], float).reshape(-1, 2), pose, up, K, height)
        pts = [tuple(int(v) for v in p) for p in uv if np.isfinite(p).all()]
        for a, b in zip(pts[:-1], pts[1:]):
            cv2.line(img, a, b, colour, 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, p, r, colour, -1, cv2.LINE_AA)
    uv = _ground_to_image(np.asarray(row["target_xy"], float)[None], pose, up, K, height)[0]
    if np.isfinite(uv).all():
        cv2.drawMarker(img, (int(uv[0]), int(uv[1])), (230, 30, 30), cv2.MARKER_STAR if row["arrived"] else
                       cv2.MARKER_TILTED_CROSS, 22, 3, cv2.LINE_AA)
    label = f"{row['clip_id']} {row['timestamp_s']:.1f}s {'+'.join(row['scenarios'])}{' arrived' if row['arrived'] else ''}"
    cv2.rectangle(img, (0, 0), (img.shape[1], 24), (0, 0, 0), -1)
    cv2.putText(img, label, (6, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return img
