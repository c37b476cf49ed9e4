"""Checkpoints as safetensors (no pickle anywhere): the model weights, and beside them in the
same file the optimizer's tensors; the model config, step and optimizer settings are JSON in
the file's metadata. ``RUN/checkpoints/step-NNNNNNN.safetensors``; ``RUN/model.json`` holds
the model config too, for people and tools."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, safe_open, save_file

from ..workspace import atomic_path
from .model import Policy, PolicyConfig


def save(path: Path, model: Policy, step: int, optimizer: torch.optim.Optimizer | None = None,
         extra: dict[str, Any] | None = None) -> Path:
    tensors = {f"model/{k}": v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    meta = {"config": json.dumps(model.cfg.__dict__), "step": str(step), "format": "stereourban-policy-1",
            "extra": json.dumps(extra or {})}
    if optimizer is not None:
        sd = optimizer.state_dict()
        for idx, st in sd["state"].items():
            for name, v in st.items():
                tensors[f"optim/{idx}/{name}"] = (v if torch.is_tensor(v) else torch.tensor(v)).detach().contiguous().cpu()
        meta["param_groups"] = json.dumps(sd["param_groups"])
    with atomic_path(Path(path)) as tmp:
        save_file(tensors, str(tmp), metadata=meta)
    return Path(path)


def read_meta(path: Path) -> dict[str, Any]:
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata() or {}
    if meta.get("format") != "stereourban-policy-1":
        raise ValueError(f"{path}: not a stereourban policy checkpoint")
    return {"config": json.loads(meta["config"]), "step": int(meta["step"]), "extra": json.loads(meta.get("extra", "{}")),
            "param_groups": json.loads(meta["param_groups"]) if "param_groups" in meta else None}


def resolve(path: str | Path) -> Path:
    """A checkpoint file, or a run folder: the checkpoint validation chose (``best.safetensors``),
    else its latest."""
    p = Path(path)
    if p.is_dir():
        if (p / "checkpoints" / "best.safetensors").is_file():
            return p / "checkpoints" / "best.safetensors"
        cks = sorted((p / "checkpoints").glob("step-*.safetensors"))
        if not cks:
            raise FileNotFoundError(f"{p}: no checkpoints/step-*.safetensors")
        return cks[-1]
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint {p} not found")
    return p


def load(path: str | Path, device: str = "cpu", backbone: torch.nn.Module | None = None) -> tuple[Policy, dict[str, Any]]:
    """(model in eval mode, metadata). ``backbone`` replaces the configured one (tests: a tiny DINOv2)."""
    p = resolve(path)
    meta = read_meta(p)
    model = Policy(PolicyConfig(**meta["config"]), backbone=backbone)
    load_weights(p, model, device)
    model.to(device).eval()
    meta["path"] = str(p)
    return model, meta


def load_weights(path: Path, model: Policy, device: str = "cpu") -> None:
    """The checkpoint's weights into ``model`` (of the same config)."""
    tensors = load_file(str(path), device=device)
    state = {k[len("model/"):]: v for k, v in tensors.items() if k.startswith("model/")}
    missing, unexpected = model.load_state_dict(state, strict=False)
    frozen = [k for k in missing if k.startswith("backbone.dino.")]  # a frozen DINOv2 is saved too, but allow its absence
    if [k for k in missing if k not in frozen] or unexpected:
        raise ValueError(f"{path}: weights do not fit the model (missing {missing[:5]}, unexpected {unexpected[:5]})")


def load_optimizer(path: Path, optimizer: torch.optim.Optimizer) -> None:
    meta = read_meta(path)
    tensors = load_file(str(path))
    state: dict[int, dict[str, torch.Tensor]] = {}
    for k, v in tensors.items():
        if k.startswith("optim/"):
            _, idx, name = k.split("/", 2)
            state.setdefault(int(idx), {})[name] = v
    optimizer.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
