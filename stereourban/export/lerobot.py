"""The shards as a LeRobot v3.0 dataset (``export --format lerobot``).

One episode per contiguous run of rows of a (clip, segment), at the label rate (``fps`` =
1 / ``shard.stride_s``, which must be a whole number of rows per second). Layout as lerobot >= 0.4
reads it:

- ``meta/info.json``: ``codebase_version`` v3.0, fps, totals, ``splits`` (episode ranges: train,
  then val, then test, as the shards split them by video), the path templates and ``features``
  (dtype, shape, names; the video features with their codec info).
- ``meta/stats.json``: per feature min / max / mean / std / count and the q01..q99 quantiles.
- ``meta/tasks.parquet``: one task, "walk to the sub-goal".
- ``meta/episodes/chunk-000/file-000.parquet``: per episode its length, row range, data and video
  file and the video span; plus ``clip_id``, ``segment``, ``video_id``, ``split``.
- ``data/chunk-000/file-NNN.parquet``: one row per frame.
- ``videos/observation.images.{left,right}/chunk-000/file-NNN.mp4``: the rectified views, H.264,
  episodes back to back, frame k of the file at exactly k / fps (LeRobot looks frames up by
  timestamp with a 1e-4 s tolerance).

Features: ``observation.state`` = the left camera's position and orientation (tx ty tz qx qy qz
qw, float32) in the segment's world frame, ``observation.pose`` the full 4x4 (float64),
``action`` = the H future waypoints (x1, y1, ..., metres, the current frame's ground plane),
``observation.past_xy``, ``observation.target_xy``, ``arrived``, ``observation.intrinsics``
(fx fy cx cy) and ``observation.baseline_m`` per frame, and ``source_timestamp_s`` /
``source_frame_index``: the source video's clock, which ``timestamp`` (k / fps from the episode's
start) does not keep.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from scipy.spatial.transform import Rotation

from ..dataset.shards import SPLITS, read_dataset, shard_files
from ..workspace import Workspace, atomic_dir
from .camera_formats import ExportError

CODEBASE_VERSION = "v3.0"
TASK = "walk to the sub-goal"
VIDEO_KEYS = ("observation.images.left", "observation.images.right")
VIDEO_FILE_MB = 200  # a new video file after this many MB (LeRobot's default)
CHUNK = "chunk-000"
READ = ["clip_id", "video_id", "segment", "split", "frame_index", "timestamp_s", "left_jpeg", "right_jpeg",
        "intrinsics", "baseline_m", "pose", "past_xy", "future_xy", "target_xy", "arrived"]


def _episodes(shards_dir: Path, stride: float) -> list[dict[str, Any]]:
    """Rows grouped into episodes: (split, clip, segment), cut where a row is missing."""
    groups: dict[tuple, list[dict]] = {}
    for f in shard_files(shards_dir):
        for r in pq.read_table(f, columns=READ).to_pylist():
            groups.setdefault((SPLITS.index(r["split"]), r["clip_id"], r["segment"]), []).append(r)
    episodes = []
    for key in sorted(groups):
        rows = sorted(groups[key], key=lambda r: r["timestamp_s"])
        run = [rows[0]]
        for r in rows[1:]:
            if r["timestamp_s"] - run[-1]["timestamp_s"] > 1.5 * stride:  # a missing row: a new episode
                episodes.append(run)
                run = []
            run.append(r)
        episodes.append(run)
    return [{"split": rows[0]["split"], "rows": rows} for rows in episodes]


def _stats(a: np.ndarray) -> dict[str, Any]:
    """LeRobot's per-feature statistics over axis 0 (images: per channel, kept as [C, 1, 1])."""
    a = a.astype(np.float64)
    q = {f"q{int(p * 100):02d}": np.quantile(a, p, axis=0) for p in (0.01, 0.10, 0.50, 0.90, 0.99)}
    out = {"min": a.min(0), "max": a.max(0), "mean": a.mean(0), "std": a.std(0), **q}
    return {**{k: np.asarray(v).tolist() for k, v in out.items()}, "count": [int(len(a))]}


class _VideoFiles:
    """One H.264 stream per video key, episodes back to back; a new file past VIDEO_FILE_MB."""

    def __init__(self, root: Path, key: str, fps: int, width: int, height: int):
        self.root, self.key, self.fps, self.size = root, key, fps, (width, height)
        self.file_index, self.writer = -1, None
        self._open()

    @property
    def frames(self) -> int:
        return self.writer.count if self.writer is not None else 0

    def _open(self) -> None:
        from ..video.io import H264Writer

        self.close()
        self.file_index += 1
        self.path = self.root / "videos" / self.key / CHUNK / f"file-{self.file_index:03d}.mp4"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # a keyframe every 2 frames: LeRobot decodes a few frames around each lookup
        self.writer = H264Writer(self.path, *self.size, self.fps, crf=18, gop=2, threads=1, options={"bf": "0"})

    def start_episode(self) -> tuple[int, float]:
        if self.path.exists() and self.path.stat().st_size > VIDEO_FILE_MB * 1e6:
            self._open()
        return self.file_index, self.frames / self.fps

    def write(self, rgb: np.ndarray) -> None:
        self.writer.write(rgb)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def _features(rec: dict, W: int, H: int, N: int, Hh: int, fps: int) -> dict[str, Any]:
    video = {"dtype": "video", "shape": [H, W, 3], "names": ["height", "width", "channels"],
             "info": {"video.height": H, "video.width": W, "video.codec": "h264", "video.pix_fmt": "yuv420p",
                      "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False}}

    def f(dtype: str, n: int, names=None) -> dict[str, Any]:
        return {"dtype": dtype, "shape": [n], "names": names}

    return {
        VIDEO_KEYS[0]: video, VIDEO_KEYS[1]: dict(video),
        "observation.state": f("float32", 7, ["tx", "ty", "tz", "qx", "qy", "qz", "qw"]),
        "observation.pose": f("float64", 16, None),
        "observation.past_xy": f("float32", 2 * N, [f"{a}{i}" for i in range(N) for a in "xy"]),
        "observation.target_xy": f("float32", 2, ["x", "y"]),
        "observation.intrinsics": f("float32", 4, ["fx", "fy", "cx", "cy"]),
        "observation.baseline_m": f("float32", 1, None),
        "action": f("float32", 2 * Hh, [f"{a}{i}" for i in range(1, Hh + 1) for a in "xy"]),
        "arrived": f("bool", 1, None),
        "source_timestamp_s": f("float64", 1, None),
        "source_frame_index": f("int64", 1, None),
        "timestamp": f("float32", 1, None), "frame_index": f("int64", 1, None),
        "episode_index": f("int64", 1, None), "index": f("int64", 1, None), "task_index": f("int64", 1, None),
    }


def export_lerobot(ws: Workspace, out: Path, progress: bool = False) -> dict[str, Any]:
    """Write ``ws``'s shards as a LeRobot v3.0 dataset into ``out`` (replaced whole); returns info.json."""
    from tqdm import tqdm

    shards_dir = ws.shards_dir()
    try:
        rec = read_dataset(shards_dir)
    except FileNotFoundError:
        raise ExportError(f"{ws.root}: no shards in {shards_dir}: run `stereourban shard --manifest M --workspace "
                          f"{ws.root}` (or `stereourban run`) first") from None
    cfg = rec.get("config") or {}
    stride = cfg.get("stride_s") or 1.0 / cfg["rate_hz"]
    fps = round(1.0 / stride)
    if fps < 1 or abs(fps * stride - 1.0) > 1e-6:
        raise ExportError(f"{shards_dir}: rows are {stride:g} s apart; LeRobot needs a whole number of frames per "
                          "second: repack with shard.stride_s = 1/k s")
    episodes = _episodes(shards_dir, stride)
    if not episodes:
        raise ExportError(f"{shards_dir}: the shards hold no rows; nothing to export")
    W, H = rec["image_size"]
    N = len(episodes[0]["rows"][0]["past_xy"]) // 2
    Hh = len(episodes[0]["rows"][0]["future_xy"]) // 2
    features = _features(rec, W, H, N, Hh, fps)
    with atomic_dir(Path(out)) as tmp:
        videos = {k: _VideoFiles(tmp, k, fps, W, H) for k in VIDEO_KEYS}
        frames: list[dict[str, Any]] = []
        ep_rows: list[dict[str, Any]] = []
        pixels = {k: [] for k in VIDEO_KEYS}  # a subsample of frames for the image statistics
        bar = tqdm(total=sum(len(e["rows"]) for e in episodes), desc="lerobot", unit="frame", disable=not progress)
        for ei, ep in enumerate(episodes):
            start = len(frames)
            span = {k: v.start_episode() for k, v in videos.items()}
            for k, r in enumerate(ep["rows"]):
                for key, col in zip(VIDEO_KEYS, ("left_jpeg", "right_jpeg")):
                    rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(r[col], np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
                    videos[key].write(rgb)
                    if len(frames) % 8 == 0:
                        pixels[key].append(cv2.resize(rgb, (64, 48), interpolation=cv2.INTER_AREA))
                pose = np.asarray(r["pose"], np.float64).reshape(4, 4)
                state = np.concatenate([pose[:3, 3], Rotation.from_matrix(pose[:3, :3]).as_quat()])
                frames.append({
                    "observation.state": state.astype(np.float32).tolist(), "observation.pose": r["pose"],
                    "observation.past_xy": r["past_xy"], "observation.target_xy": r["target_xy"],
                    "observation.intrinsics": r["intrinsics"], "observation.baseline_m": r["baseline_m"],
                    "action": r["future_xy"], "arrived": r["arrived"], "source_timestamp_s": r["timestamp_s"],
                    "source_frame_index": r["frame_index"], "timestamp": k / fps, "frame_index": k,
                    "episode_index": ei, "index": len(frames), "task_index": 0})
                bar.update(1)
            n = len(ep["rows"])
            row = {"episode_index": ei, "tasks": [TASK], "length": n, "data/chunk_index": 0, "data/file_index": 0,
                   "dataset_from_index": start, "dataset_to_index": start + n}
            for key, (fi, t0) in span.items():
                row.update({f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": fi,
                            f"videos/{key}/from_timestamp": t0, f"videos/{key}/to_timestamp": t0 + n / fps})
            row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                        "clip_id": ep["rows"][0]["clip_id"], "segment": ep["rows"][0]["segment"],
                        "video_id": ep["rows"][0]["video_id"], "split": ep["split"]})
            ep_rows.append(row)
        bar.close()
        for v in videos.values():
            v.close()
        _write_tables(tmp, features, frames, ep_rows)
        stats = {k: _stats(np.asarray([fr[k] if isinstance(fr[k], list) else [fr[k]] for fr in frames]))
                 for k in features if features[k]["dtype"] not in ("video", "bool")}
        stats["arrived"] = _stats(np.asarray([[float(fr["arrived"])] for fr in frames]))
        for key in VIDEO_KEYS:  # per channel in [0, 1], shaped [3, 1, 1] as LeRobot keeps them
            px = np.concatenate([p.reshape(-1, 3) for p in pixels[key]]) / 255.0
            s = _stats(px)
            stats[key] = {k: (np.asarray(v)[:, None, None].tolist() if k != "count" else v) for k, v in s.items()}
        (tmp / "meta" / "stats.json").write_text(json.dumps(stats, indent=1))
        splits, at = {}, 0
        for s in SPLITS:
            n = sum(e["split"] == s for e in episodes)
            if n:
                splits[s] = f"{at}:{at + n}"
                at += n
        info = {"codebase_version": CODEBASE_VERSION, "robot_type": "vr180_walker", "total_episodes": len(episodes),
                "total_frames": len(frames), "total_tasks": 1, "chunks_size": 1000, "data_files_size_in_mb": 100,
                "video_files_size_in_mb": VIDEO_FILE_MB, "fps": fps, "splits": splits,
                "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
                "features": features}
        (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    return info


def _write_tables(root: Path, features: dict[str, Any], frames: list[dict], episodes: list[dict]) -> None:
    def arrow_type(ft: dict) -> pa.DataType:
        base = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "bool": pa.bool_()}[ft["dtype"]]
        return base if ft["shape"] == [1] else pa.list_(base, ft["shape"][0])

    schema = pa.schema([pa.field(k, arrow_type(ft)) for k, ft in features.items() if ft["dtype"] != "video"])
    data = root / "data" / CHUNK / "file-000.parquet"
    data.parent.mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(frames, schema=schema), data)
    meta = root / "meta" / "episodes" / CHUNK / "file-000.parquet"
    meta.parent.mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(episodes), meta)
    pd.DataFrame({"task_index": [0]}, index=pd.Index([TASK])).to_parquet(root / "meta" / "tasks.parquet")
