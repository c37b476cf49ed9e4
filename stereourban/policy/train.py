"""`stereourban train`: the policy on the shards' train split, validated on the val split.

RUN/ gets ``train.toml`` (the resolved settings), ``model.json`` (the model config),
``checkpoints/step-NNNNNNN.safetensors`` (weights and optimizer, no pickle; the last
``keep_checkpoints`` kept), ``checkpoints/best.safetensors`` and ``best.json`` (the checkpoint
chosen on validation: ``select``), ``metrics.jsonl`` (a line per log: train losses; a line per
validation, by default at the end of every epoch: the epoch's mean train loss, the validation
loss and the paper's metrics on val) and ``loss.png`` (losses, and the validation metrics with
the chosen checkpoint). Running again on the same RUN resumes from its last checkpoint.
``evaluate --checkpoint RUN`` scores the chosen checkpoint.
"""

from __future__ import annotations

import dataclasses
import gc
import json
import math
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w
import torch
from tqdm import tqdm

from ..config import ConfigError, from_dict
from ..dataset.shards import label_geometry
from ..dataset.loader import GroupedSampler, ShardDataset, collate
from ..workspace import atomic_write_text
from . import checkpoint
from .metrics import per_sample
from .model import PRESETS, LossWeights, Policy, PolicyConfig, policy_loss


@dataclass
class TrainConfig:
    max_steps: int = 2000
    batch_size: int = 16
    lr: float = 3e-4
    weight_decay: float = 0.01
    warmup_steps: int = 50  # linear warm-up, then cosine decay to 10 %
    grad_clip: float = 1.0
    log_every: int = 10
    val_every: int = 0  # steps between validations; 0 = at the end of every epoch
    select: str = "val_maoe_deg"  # the validation figure that chooses the checkpoint (lower wins): val_loss, val_l2_m
    ckpt_every: int = 200
    keep_checkpoints: int = 3
    num_workers: int = 2
    reduce: int = 4  # images decoded at 1 / reduce of the stored size (640x480 -> 160x120)
    seed: int = 0
    flip: float = 0.0  # mirror augmentation: share of samples flipped left-right (images, depth, tracks, x)
    max_minutes: float = 0.0  # wall-clock budget: stop (validate, checkpoint) after this long; 0 = none
    device: str = "auto"  # auto: cuda when available, else cpu
    loss: LossWeights = field(default_factory=LossWeights)


@dataclass
class TrainFile:
    """A training TOML: ``preset`` picks the model variant, [model] overrides its fields."""

    preset: str = "stereo4dwalker"  # stereo4dwalker, citywalker, patch, patch-depth, mono
    train: TrainConfig = field(default_factory=TrainConfig)
    model: dict = field(default_factory=dict)


SELECT = ("val_maoe_deg", "val_l2_m", "val_loss")


def load_train_config(path: Path | None, preset: str | None = None) -> tuple[TrainConfig, PolicyConfig, str]:
    import tomllib

    raw = {}
    if path is not None:
        try:
            raw = tomllib.loads(Path(path).read_text())
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise ConfigError(f"{path}: {e}") from None
    model_over = raw.pop("model", {})
    tf = from_dict(TrainFile, raw, str(path or "<defaults>"))
    name = preset or tf.preset
    if name not in PRESETS:
        raise ConfigError(f"unknown model preset {name!r} (choose from {', '.join(PRESETS)})")
    try:
        mc = from_dict(PolicyConfig, {**PRESETS[name], **model_over}, str(path or "<defaults>"), "model.")
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError(f"{path or '<defaults>'}: model.{e}") from None
    if tf.train.select not in SELECT:
        raise ConfigError(f"train.select {tf.train.select!r}: choose from {', '.join(SELECT)}")
    return tf.train, mc, name


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def dataset_for(shards: Path, split: str, mc: PolicyConfig, reduce: int) -> ShardDataset:
    return ShardDataset(shards, split, reduce=reduce, images=True, depth=mc.depth,
                        tracks=mc.tracks and not mc.cls_only)


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


def forward(model: Policy, b: dict) -> tuple[torch.Tensor, torch.Tensor]:
    return model(b["images"], b["past"], b["target"], b.get("depth"), b.get("tracks"), b.get("vis"))


def mirror(b: dict, p: float, gen: torch.Generator) -> dict:
    """Flip a share ``p`` of the batch left-right: images, depth and tracks mirrored, every x
    (right) coordinate negated. A mirrored street is a street; turns swap sides."""
    if p <= 0:
        return b
    f = torch.rand(len(b["past"]), generator=gen) < p
    if not f.any():
        return b
    b = dict(b)
    for k in ("images", "depth"):
        if k in b and torch.is_tensor(b[k]):
            b[k] = torch.where(f.view(-1, *[1] * (b[k].dim() - 1)), b[k].flip(-1), b[k])
    sign = torch.where(f, -1.0, 1.0)
    for k in ("past", "future", "target"):
        x = b[k].clone()
        x[..., 0] *= sign.view(-1, *[1] * (x.dim() - 2))
        b[k] = x
    if torch.is_tensor(b.get("tracks")):
        t = b["tracks"].clone()
        t[..., 0] = torch.where(f.view(-1, 1, 1), 1.0 - t[..., 0], t[..., 0])
        b["tracks"] = t
    return b


def lr_at(step: int, tc: TrainConfig) -> float:
    if step < tc.warmup_steps:
        return tc.lr * (step + 1) / tc.warmup_steps
    p = (step - tc.warmup_steps) / max(1, tc.max_steps - tc.warmup_steps)
    return tc.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(p, 1.0))))


@torch.no_grad()
def validate(model: Policy, ds: ShardDataset, device: torch.device, batch_size: int, w: LossWeights) -> dict[str, float]:
    model.eval()
    loader = torch.utils.data.DataLoader(ds, batch_size=batch_size, collate_fn=collate)
    losses, preds, trues, probs, labels = [], [], [], [], []
    for b in loader:
        b = to_device(b, device)
        wp, logit = forward(model, b)
        losses.append(float(policy_loss(wp, logit, b["future"], b["arrived"], w, model.cfg.pos_scale_m)["loss"]) * len(wp))
        preds.append(wp.cpu().numpy()), trues.append(b["future"].cpu().numpy())
        probs.append(torch.sigmoid(logit).cpu().numpy()), labels.append(b["arrived"].cpu().numpy())
    model.train()
    m = per_sample(np.concatenate(preds), np.concatenate(trues), np.concatenate(probs), np.concatenate(labels))
    maoe = m["maoe_deg"][np.isfinite(m["maoe_deg"])]
    return {"val_loss": sum(losses) / len(ds), "val_l2_m": float(m["l2_m"].mean()),
            "val_maoe_deg": float(maoe.mean()) if len(maoe) else float("nan"),
            "val_arrival_acc": float(100 * m["arrival_ok"].mean())}


def plot_losses(metrics_path: Path, out_png: Path) -> None:
    """Left: train and validation losses by step. Right: the paper's metrics on validation
    (MAOE, L2), the chosen checkpoint ringed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(x) for x in metrics_path.read_text().splitlines() if x.strip()]
    tr = [(r["step"], r["loss"]) for r in rows if "loss" in r]
    va = [r for r in rows if "val_loss" in r]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 3.6), dpi=110)
    if tr:
        ax.plot(*zip(*tr), label="train (batch)", lw=0.8, alpha=0.6)
    if va:
        ax.plot([r["step"] for r in va if "train_loss" in r], [r["train_loss"] for r in va if "train_loss" in r],
                "s-", ms=3, lw=1.2, label="train (mean since last val)")
        ax.plot([r["step"] for r in va], [r["val_loss"] for r in va], "o-", ms=3, lw=1.5, label="val")
    ax.set_xlabel("step"), ax.set_ylabel("loss (L_wp + L_arrived + 10 L_dir)"), ax.set_yscale("log")
    ax.grid(alpha=0.3), ax.legend(fontsize=8)
    if va:
        steps = [r["step"] for r in va]
        bx.plot(steps, [r["val_maoe_deg"] for r in va], "o-", ms=3, color="C3", label="val MAOE (deg)")
        bx.set_xlabel("step"), bx.set_ylabel("MAOE (deg)", color="C3")
        cx = bx.twinx()
        cx.plot(steps, [r["val_l2_m"] for r in va], "s--", ms=3, color="C0", label="val L2 (m)")
        cx.set_ylabel("L2 (m)", color="C0")
        chosen = [r for r in va if r.get("chosen")]
        if chosen:
            c = chosen[-1]
            bx.plot([c["step"]], [c["val_maoe_deg"]], "o", ms=11, mfc="none", mec="k", label=f"chosen (step {c['step']})")
        bx.legend(fontsize=8, loc="upper right"), bx.grid(alpha=0.3)
        bx.set_title("validation, per epoch", fontsize=9)
    else:
        bx.text(0.5, 0.5, "no validation split", ha="center", va="center", transform=bx.transAxes)
        bx.set_axis_off()
    fig.tight_layout()
    fig.savefig(out_png)
    plt.close(fig)


def train(shards: str | Path, run_dir: str | Path, tc: TrainConfig, mc: PolicyConfig, preset: str = "",
          progress: bool = True, backbone: torch.nn.Module | None = None) -> dict[str, Any]:
    """Train (or resume) in ``run_dir``; returns the final figures."""
    shards, run = Path(shards), Path(run_dir)
    device = pick_device(tc.device)
    random.seed(tc.seed), np.random.seed(tc.seed), torch.manual_seed(tc.seed)
    ds = dataset_for(shards, "train", mc, tc.reduce)
    if len(ds) == 0:
        raise ConfigError(f"{shards}: the train split has no rows")
    first = ds[0]
    mc.image_size = list(first["images"].shape[-2:])
    mc.context, mc.horizon = ds.context, ds.horizon
    val = dataset_for(shards, "val", mc, tc.reduce)
    run.mkdir(parents=True, exist_ok=True)
    ck_dir = run / "checkpoints"
    saved_model = run / "model.json"
    if saved_model.is_file() and json.loads(saved_model.read_text()) != dataclasses.asdict(mc):
        raise ConfigError(f"{run} holds a run of another model config (see {saved_model}); use a new --out")
    atomic_write_text(saved_model, json.dumps(dataclasses.asdict(mc), indent=2))
    atomic_write_text(run / "train.toml", tomli_w.dumps({"preset": preset, "shards": str(shards),
                                                         "train": dataclasses.asdict(tc)}))
    model = Policy(mc, backbone=backbone).to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=tc.lr, weight_decay=tc.weight_decay)
    step = 0
    latest = sorted(ck_dir.glob("step-*.safetensors"))
    if latest:  # resume: the last checkpoint's weights, optimizer state and step
        checkpoint.load_weights(latest[-1], model, str(device))
        checkpoint.load_optimizer(latest[-1], opt)
        step = checkpoint.read_meta(latest[-1])["step"]
    metrics_path = run / "metrics.jsonl"
    sampler = GroupedSampler(ds, seed=tc.seed)
    loader = torch.utils.data.DataLoader(ds, batch_size=tc.batch_size, sampler=sampler, num_workers=tc.num_workers,
                                         collate_fn=collate, drop_last=len(ds) >= tc.batch_size,
                                         persistent_workers=tc.num_workers > 0)
    if tc.num_workers:  # forked workers: garbage with live threads (a PyAV decoder) is freed here, not there
        gc.collect()
    per_epoch = max(1, len(loader))
    best = read_best(run)
    extra = {"preset": preset, "reduce": tc.reduce, "track_grid": ds.record["config"].get("track_grid"),
             "label_geometry": label_geometry(ds.record)}
    gen = torch.Generator().manual_seed(tc.seed * 7919 + step)
    bar = tqdm(total=tc.max_steps, initial=step, desc="train", unit="step", file=sys.stderr, disable=not progress,
               dynamic_ncols=True)
    model.train()
    log = open(metrics_path, "a")
    t_start = t_last = time.perf_counter()
    seen, epoch_losses, waited = 0, [], 0.0
    last: dict[str, float] = {}
    out_of_time = False

    def write(rec: dict) -> None:
        log.write(json.dumps(rec) + "\n")
        log.flush()

    try:
        while step < tc.max_steps and not out_of_time:
            epoch = step // per_epoch
            sampler.set_epoch(epoch)
            skip = step % per_epoch  # resuming mid-epoch: continue where the order left off
            t_ready = time.perf_counter()
            for i, b in enumerate(loader):
                if i < skip:
                    continue
                waited += time.perf_counter() - t_ready  # the step waited on the loader this long
                b = mirror(to_device(b, device), tc.flip, gen)
                for g in opt.param_groups:
                    g["lr"] = lr_at(step, tc)
                wp, logit = forward(model, b)
                losses = policy_loss(wp, logit, b["future"], b["arrived"], tc.loss, mc.pos_scale_m)
                opt.zero_grad(set_to_none=True)
                losses["loss"].backward()
                torch.nn.utils.clip_grad_norm_(params, tc.grad_clip)
                opt.step()
                step += 1
                seen += len(wp)
                bar.update(1)
                last = {k: float(v.detach()) for k, v in losses.items()}
                epoch_losses.append(last["loss"])
                bar.set_postfix(loss=f"{last['loss']:.3f}", refresh=False)
                out_of_time = tc.max_minutes > 0 and time.perf_counter() - t_start > 60 * tc.max_minutes
                end = step >= tc.max_steps or out_of_time
                if step % tc.log_every == 0 or end:
                    now = time.perf_counter()
                    write({"step": step, **last, "lr": lr_at(step - 1, tc), "samples_per_s": round(seen / (now - t_last), 2),
                           "data_wait_share": round(waited / (now - t_last), 4)})
                    t_last, seen, waited = now, 0, 0.0
                epoch_end = (i + 1 == per_epoch)
                if len(val) and (end or (step % tc.val_every == 0 if tc.val_every else epoch_end)):
                    v = validate(model, val, device, tc.batch_size, tc.loss)
                    score = v.get(tc.select, float("nan"))
                    improved = math.isfinite(score) and (best is None or score < best["value"])
                    write({"step": step, "epoch": round(step / per_epoch, 3), "train_loss": float(np.mean(epoch_losses)),
                           **v, "chosen": improved})
                    epoch_losses = []
                    last.update(v)
                    if improved:
                        best = {"step": step, "select": tc.select, "value": score, **v}
                        checkpoint.save(ck_dir / BEST, model, step, None, extra)
                        atomic_write_text(run / "best.json", json.dumps(best, indent=2))
                if step % tc.ckpt_every == 0 or end:
                    checkpoint.save(ck_dir / f"step-{step:07d}.safetensors", model, step, opt, extra)
                    for old in sorted(ck_dir.glob("step-*.safetensors"))[:-tc.keep_checkpoints]:
                        old.unlink()
                    plot_losses(metrics_path, run / "loss.png")
                if end:
                    break
                t_ready = time.perf_counter()
    finally:
        log.close()
        bar.close()
    chosen = ck_dir / BEST if (ck_dir / BEST).is_file() else checkpoint.resolve(run)
    return {"step": step, "checkpoint": str(chosen), "last_checkpoint": str(sorted(ck_dir.glob("step-*.safetensors"))[-1]),
            "chosen_step": best["step"] if best else step, "stopped": "time budget" if out_of_time else "max_steps",
            "minutes": round((time.perf_counter() - t_start) / 60, 2), **last}


BEST = "best.safetensors"


def read_best(run: Path) -> dict | None:
    """The chosen checkpoint's record (``RUN/best.json``), if validation chose one."""
    p = run / "best.json"
    return json.loads(p.read_text()) if p.is_file() and (run / "checkpoints" / BEST).is_file() else None
