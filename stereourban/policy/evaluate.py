"""`stereourban evaluate`: the paper's table on a split (default test) for the trained policy,
any other checkpoints to compare (e.g. a CityWalker-style run), and the training-free baselines,
all from the same rows and the same metric code."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from ..dataset.loader import ShardDataset, collate
from ..dataset.shards import geometry_differences, label_geometry, read_dataset
from ..workspace import atomic_path
from . import checkpoint
from .baselines import BASELINES
from .metrics import per_sample, scenario_table
from .train import dataset_for, forward, pick_device, to_device


def labels(shards: Path, split: str) -> dict[str, Any]:
    ds = ShardDataset(shards, split, images=False, depth=False, tracks=False)
    rows = [ds.row(i) for i in range(len(ds))]
    N, H = ds.context, ds.horizon
    return {"clip_id": [r["clip_id"] for r in rows], "timestamp_s": [float(r["timestamp_s"]) for r in rows],
            "past": np.asarray([r["past_xy"] for r in rows], float).reshape(-1, N, 2),
            "future": np.asarray([r["future_xy"] for r in rows], float).reshape(-1, H, 2),
            "target": np.asarray([r["target_xy"] for r in rows], float).reshape(-1, 2),
            "arrived": np.asarray([r["arrived"] for r in rows], bool),
            "scenarios": [list(r["scenarios"]) for r in rows], "horizon": H}


class GeometryMismatch(ValueError):
    """A checkpoint asked to score labels of another geometry (rate, context, horizon, arrival...)."""


def check_geometry(meta: dict, shards: Path, what: str) -> None:
    """Refuse shards whose label geometry differs from the checkpoint's training shards, naming
    each difference. A checkpoint from before the geometry was recorded is let through."""
    trained = meta["extra"].get("label_geometry")
    if trained is None:
        return
    diff = geometry_differences(trained, label_geometry(read_dataset(shards)))
    if diff:
        raise GeometryMismatch(f"{what} was trained on labels of another geometry than {shards}'s: " + "; ".join(diff)
                               + ". Build the shards with the training shards' settings, or retrain")


class _Predictor:
    """One loaded policy and its prediction loop; as a Ray actor, the checkpoint loads once per worker."""

    def __init__(self, ckpt: str | Path, device: str = "auto", backbone: torch.nn.Module | None = None):
        self.dev = pick_device(device)
        self.model, self.meta = checkpoint.load(ckpt, str(self.dev), backbone=backbone)

    @torch.no_grad()
    def predict(self, shards: str | Path, split: str, indices: list[int] | None = None,
                batch_size: int = 16) -> tuple[np.ndarray, np.ndarray]:
        """(waypoints (S, H, 2), arrival probabilities (S,)) of the split's rows (or of ``indices``)."""
        shards = Path(shards)
        check_geometry(self.meta, shards, self.meta["path"])
        reduce = int(self.meta["extra"].get("reduce", 0)) or _reduce_for(self.model, shards)
        ds = dataset_for(shards, split, self.model.cfg, reduce)
        if indices is not None:
            ds = torch.utils.data.Subset(ds, indices)
        preds, probs = [], []
        for b in torch.utils.data.DataLoader(ds, batch_size=batch_size, collate_fn=collate):
            wp, logit = forward(self.model, to_device(b, self.dev))
            preds.append(wp.cpu().numpy()), probs.append(torch.sigmoid(logit).cpu().numpy())
        if not preds:
            return np.zeros((0, self.model.cfg.horizon, 2)), np.zeros(0)
        return np.concatenate(preds), np.concatenate(probs)


def predict(ckpt: str | Path, shards: Path, split: str, device: str = "auto", batch_size: int = 16,
            backbone: torch.nn.Module | None = None) -> tuple[np.ndarray, np.ndarray]:
    return _Predictor(ckpt, device, backbone).predict(shards, split, batch_size=batch_size)


def predict_on_ray(ckpt: str | Path, shards: Path, split: str, device: str = "auto", actors: int = 2,
                   chunk: int = 64, address: str = "") -> tuple[np.ndarray, np.ndarray]:
    """``predict`` on a pool of Ray actors (each loads the checkpoint once); same order and values."""
    from ray.util import ActorPool

    from ..runner.ray_executor import connect, ray_module

    ray = ray_module()
    connect(address)
    n = len(ShardDataset(shards, split, images=False, depth=False, tracks=False))
    chunks = [list(range(i, min(i + chunk, n))) for i in range(0, n, chunk)]
    Actor = ray.remote(_Predictor)
    pool = ActorPool([Actor.remote(str(checkpoint.resolve(ckpt)), device) for _ in range(max(1, min(actors, len(chunks))))])
    parts = list(pool.map(lambda a, idx: a.predict.remote(str(shards), split, idx), chunks))
    return np.concatenate([p for p, _ in parts]), np.concatenate([q for _, q in parts])


def _reduce_for(model, shards: Path) -> int:
    from ..dataset.shards import read_dataset

    w = (read_dataset(shards).get("image_size") or [640, 480])[0]
    return max(1, int(round(w / model.cfg.image_size[1])))


def evaluate(ckpt: str | Path | None, shards: str | Path, split: str = "test", baselines: list[str] = (),
             compare: dict[str, str] | None = None, predictions: str | Path | None = None, device: str = "auto",
             backbone: torch.nn.Module | None = None, executor: str = "local", actors: int = 2,
             address: str = "") -> dict[str, dict]:
    """method -> scenario table; ``policy`` is ``ckpt``. Writes ``predictions`` (Parquet) for it.
    ``split="all"`` scores every row of the folder. ``executor="ray"`` predicts on a pool of
    ``actors`` Ray actors. A checkpoint refuses shards of another label geometry."""
    shards = Path(shards)
    for path in ([ckpt] if ckpt else []) + list((compare or {}).values()):  # before any prediction
        check_geometry(checkpoint.read_meta(checkpoint.resolve(path)) | {"path": str(path)}, shards, str(path))
    lab = labels(shards, split)
    if not len(lab["clip_id"]):
        raise ValueError(f"{shards}: the {split} split has no rows")
    out: dict[str, dict] = {}
    runs = ({"policy": ckpt} if ckpt else {}) | dict(compare or {})
    for name, path in runs.items():
        if executor == "ray":
            pred, prob = predict_on_ray(path, shards, split, device, actors, address=address)
        else:
            pred, prob = predict(path, shards, split, device, backbone=backbone if name == "policy" else None)
        out[name] = scenario_table(per_sample(pred, lab["future"], prob, lab["arrived"]), lab["scenarios"])
        if name == "policy" and predictions:
            write_predictions(predictions, lab, pred, prob)
    for name in baselines:
        if name not in BASELINES:
            raise ValueError(f"unknown baseline {name!r} (choose from {', '.join(BASELINES)})")
        pred, prob = BASELINES[name](lab["past"], lab["target"], lab["horizon"])
        out[name] = scenario_table(per_sample(pred, lab["future"], prob, lab["arrived"]), lab["scenarios"])
    return out


def write_predictions(path: str | Path, lab: dict, pred: np.ndarray, prob: np.ndarray) -> None:
    """One row per sample: clip_id, timestamp_s, pred_xy (list<float32>[2H], the frame of
    future_xy), arrived_prob (float32)."""
    table = pa.table({"clip_id": pa.array(lab["clip_id"], pa.string()),
                      "timestamp_s": pa.array(lab["timestamp_s"], pa.float64()),
                      "pred_xy": pa.array([p.ravel().tolist() for p in pred.astype(np.float32)], pa.list_(pa.float32())),
                      "arrived_prob": pa.array(prob.astype(np.float32), pa.float32())})
    with atomic_path(Path(path)) as tmp:
        pq.write_table(table, tmp, compression="zstd")
