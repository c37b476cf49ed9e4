"""A PyTorch dataset over the shards with random access: one row costs one Parquet row
group read (``shard.row_group_rows`` rows), never a whole shard.

``ShardDataset(dir, split)`` indexes the shards' row groups from their footers at start-up
(no data read). Each worker opens the files it needs lazily and keeps the last row group
it read, so ``GroupedSampler`` (shuffle row groups, then rows within each) reads every
group once per epoch; any other sampler works too, at one group read per sample.

A sample (``__getitem__``) is a dict of tensors::

    images   (N, 3, h, w) float32 0..1  left views of the context, oldest first (current last)
    depth    (N, 1, dh, dw) float32     metres, 0 = invalid                 (if stored)
    tracks   (N, P, 2) float32          track positions / (image width, height), 0..1
    vis      (N, P) bool                track visibility
    past     (N, 2), future (H, 2), target (2,) float32   metres, current ground plane
    arrived  () float32;  scenarios (6,) float32 multi-hot over SCENARIOS
    clip_id, timestamp_s                 for writing predictions
"""

from __future__ import annotations

import os
import random
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import torch
from torch.utils.data import Dataset, Sampler

from .depth import decode_png_mm
from .shards import SCENARIOS, read_dataset, shard_files

_REDUCED = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8}
LABELS = ["clip_id", "timestamp_s", "past_xy", "future_xy", "target_xy", "arrived", "scenarios"]


def decode_jpeg(data: bytes, reduce: int = 1) -> np.ndarray:
    """RGB uint8; ``reduce`` 1/2/4/8 decodes at that fraction directly (JPEG DCT scaling: fast)."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), _REDUCED[reduce])
    if img is None:
        raise ValueError("not a JPEG image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


class ShardDataset(Dataset):
    def __init__(self, shards_dir: str | Path, split: str | None = "train", reduce: int = 4, images: bool = True,
                 depth: bool = True, tracks: bool = True):
        if reduce not in _REDUCED:
            raise ValueError(f"reduce must be one of {sorted(_REDUCED)}, got {reduce}")
        self.dir = Path(shards_dir)
        self.record = read_dataset(self.dir)
        self.files = shard_files(self.dir, split)  # checks the record's schema version and shapes
        self.reduce, self.want_images, self.want_depth, self.want_tracks = reduce, images, depth, tracks
        dims = self.record["schema"]["dims"]  # the shapes come from the record, not the writer's config
        self.context, self.horizon = dims["N"], dims["H"]
        self.image_size = self.record.get("image_size") or [640, 480]
        self.has_depth = dims["D"] > 0 and depth
        self.has_tracks = dims["P"] > 0 and tracks
        self.index: list[tuple[int, int, int]] = []  # (file, row group, row in group)
        self.groups: list[list[int]] = []  # sample indices per (file, row group), for GroupedSampler
        for fi, f in enumerate(self.files):
            md = pq.read_metadata(f)
            for g in range(md.num_row_groups):
                first = len(self.index)
                self.index += [(fi, g, r) for r in range(md.row_group(g).num_rows)]
                self.groups.append(list(range(first, len(self.index))))
        cols = list(LABELS)
        if images:
            cols += ["left_jpeg", "context_jpeg"]
        if self.has_depth:
            cols += ["depth_png"]
        if self.has_tracks:
            cols += ["tracks_xy", "tracks_vis"]
        self.columns = cols
        self._pid, self._open, self._cached = None, {}, (None, None)

    def __len__(self) -> int:
        return len(self.index)

    def _group(self, fi: int, g: int):
        if self._pid != os.getpid():  # a fresh worker: file handles are not shared across processes
            self._pid, self._open, self._cached = os.getpid(), {}, (None, None)
        if self._cached[0] != (fi, g):
            if fi not in self._open:
                self._open[fi] = pq.ParquetFile(self.files[fi])
            self._cached = ((fi, g), self._open[fi].read_row_group(g, columns=self.columns).to_pylist())
        return self._cached[1]

    def row(self, i: int) -> dict:
        """The raw row (Python values) of sample ``i``."""
        fi, g, r = self.index[i]
        return self._group(fi, g)[r]

    def __getitem__(self, i: int) -> dict:
        row = self.row(i)
        N = self.context
        out = {
            "past": torch.tensor(row["past_xy"], dtype=torch.float32).view(N, 2),
            "future": torch.tensor(row["future_xy"], dtype=torch.float32).view(self.horizon, 2),
            "target": torch.tensor(row["target_xy"], dtype=torch.float32),
            "arrived": torch.tensor(float(row["arrived"])),
            "scenarios": torch.tensor([float(s in row["scenarios"]) for s in SCENARIOS]),
            "clip_id": row["clip_id"], "timestamp_s": float(row["timestamp_s"]),
        }
        if self.want_images:
            imgs = [decode_jpeg(b, self.reduce) for b in [*row["context_jpeg"], row["left_jpeg"]]]
            out["images"] = torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).float().div_(255.0)
        if self.has_depth:
            out["depth"] = torch.from_numpy(np.stack([decode_png_mm(b) for b in row["depth_png"]]))[:, None]
        if self.has_tracks:
            w, h = self.image_size
            xy = torch.tensor(row["tracks_xy"], dtype=torch.float32).view(N, -1, 2)
            out["tracks"] = xy / torch.tensor([w, h], dtype=torch.float32)
            out["vis"] = torch.tensor(row["tracks_vis"], dtype=torch.bool).view(N, -1)
        return out


class GroupedSampler(Sampler):
    """Shuffles row groups, then the rows within each: random order at one group read per
    group per epoch. ``seed`` + epoch make the order reproducible."""

    def __init__(self, dataset: ShardDataset, shuffle: bool = True, seed: int = 0):
        self.groups, self.shuffle, self.seed, self.epoch = dataset.groups, shuffle, seed, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __iter__(self):
        rng = random.Random(self.seed * 100003 + self.epoch)
        groups = [list(g) for g in self.groups]
        if self.shuffle:
            rng.shuffle(groups)
            for g in groups:
                rng.shuffle(g)
        return iter([i for g in groups for i in g])

    def __len__(self) -> int:
        return sum(len(g) for g in self.groups)


def collate(batch: list[dict]) -> dict:
    """Stack tensors; keep strings and floats as lists."""
    out = {}
    for k in batch[0]:
        v = [b[k] for b in batch]
        out[k] = torch.stack(v) if isinstance(v[0], torch.Tensor) else v
    return out
