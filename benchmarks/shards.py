"""Shard benchmark: writing (rows/s, MB/s of shard output, the time shares of decoding, JPEG,
depth, tracks and people detection) on the sample's clips, and reading: random-access
samples per second through the PyTorch dataset with 0 and 2 workers, against one CPU
training step of the bundled policy when it exists."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path


def bench_write(ws_root: Path = Path("data/sample")) -> dict:
    from stereourban.clips import RectifiedClip
    from stereourban.runner.pipeline import load_config
    from stereourban.dataset.shards import write_part
    from stereourban.geometry.poses import read_tum
    from stereourban.dataset.rows import Timer, build_rows
    from stereourban.filters.decision import FilterDecision
    from stereourban.workspace import Workspace

    ws = Workspace(ws_root)
    cfg_path = Path("pipelines/sample.toml")
    cfg = load_config(cfg_path).shard
    out = []
    for clip_dir in sorted((ws_root / "clips").glob("*-c*")):
        segs = [read_tum(p) for p in ws.trajectories(clip_dir.name)]
        if not segs:
            continue
        clip = RectifiedClip(clip_dir)
        timer = Timer()
        t0 = time.perf_counter()
        rows = build_rows(clip, clip_dir.name, clip_dir.name.rsplit("-c", 1)[0], segs, cfg,
                          FilterDecision.load(ws.filter_result(clip_dir.name)), timer)
        build = time.perf_counter() - t0
        with tempfile.TemporaryDirectory() as d:
            t1 = time.perf_counter()
            write_part(Path(d) / "p.parquet", rows, cfg.compression_level)
            parquet = time.perf_counter() - t1
            size = (Path(d) / "p.parquet").stat().st_size
        total = build + parquet
        shares = {k: round(v / total, 3) for k, v in timer.s.items()}
        shares["parquet_write"] = round(parquet / total, 3)
        out.append({"clip": clip_dir.name, "rows": len(rows), "seconds": round(total, 2),
                    "rows_per_s": round(len(rows) / total, 2), "mb_per_s": round(size / 1e6 / total, 2),
                    "kb_per_row": round(size / 1e3 / max(len(rows), 1), 1), "time_share": shares})
    return {"clips": out, "config": str(cfg_path)}


def bench_read(shards: Path = Path("data/sample/shards"), seconds: float = 6.0) -> dict:
    import torch

    from stereourban.dataset.loader import GroupedSampler, ShardDataset, collate

    ds = ShardDataset(shards, None, reduce=4)
    if len(ds) == 0:
        return {}
    out = {"rows": len(ds)}
    for workers in (0, 2):
        loader = torch.utils.data.DataLoader(ds, batch_size=8, sampler=GroupedSampler(ds), num_workers=workers,
                                             collate_fn=collate, persistent_workers=workers > 0)
        n, t0 = 0, None
        while True:  # epochs until the time is up (the first batch, with worker start-up, not counted)
            for b in loader:
                if t0 is None:
                    t0 = time.perf_counter()
                    continue
                n += len(b["clip_id"])
            if t0 is not None and time.perf_counter() - t0 > seconds:
                break
        out[f"samples_per_s_{workers}_workers"] = round(n / (time.perf_counter() - t0), 1)
    return out
