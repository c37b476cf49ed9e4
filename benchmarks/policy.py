"""Policy benchmark on this CPU: training samples per second and inference latency per sample
for the default model (patch tokens + depth + tracks) and the CLS-only (CityWalker-style)
baseline, with peak memory. The paper's figures (A100, DINOv2 backbone: 0.2 s and 2.89 GB for
the full model; CityWalker 0.06 s, 1.68 GB) are reported beside them, not as a comparison."""

from __future__ import annotations

import time

import torch

from benchmarks import in_child, peak_rss_mb

PAPER = {"stereo4dwalker_a100_s_per_sample": 0.2, "stereo4dwalker_a100_vram_gb": 2.89,
         "citywalker_a100_s_per_sample": 0.06, "citywalker_a100_vram_gb": 1.68}


def _batch(cfg, B: int) -> dict:
    h, w = cfg.image_size
    N = cfg.context
    return {"images": torch.rand(B, N, 3, h, w), "past": torch.randn(B, N, 2), "target": torch.randn(B, 2),
            "depth": torch.rand(B, N, 1, 120, 160) * 10, "tracks": torch.rand(B, N, 192, 2),
            "vis": torch.ones(B, N, 192, dtype=torch.bool), "future": torch.randn(B, cfg.horizon, 2),
            "arrived": torch.rand(B).round()}


def bench_variant(preset: str, batch: int = 16, steps: int = 6) -> dict:
    from stereourban.policy.model import PRESETS, Policy, PolicyConfig, policy_loss

    torch.manual_seed(0)
    cfg = PolicyConfig(**PRESETS[preset])
    model = Policy(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    b = _batch(cfg, batch)

    def step():
        wp, logit = model(b["images"], b["past"], b["target"], b["depth"], b["tracks"], b["vis"])
        loss = policy_loss(wp, logit, b["future"], b["arrived"])["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()  # warm-up
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    train_sps = batch * steps / (time.perf_counter() - t0)
    model.eval()
    one = {k: v[:1] for k, v in b.items()}
    with torch.no_grad():
        model(one["images"], one["past"], one["target"], one["depth"], one["tracks"], one["vis"])
        t0 = time.perf_counter()
        for _ in range(20):
            model(one["images"], one["past"], one["target"], one["depth"], one["tracks"], one["vis"])
        latency = (time.perf_counter() - t0) / 20
    return {"preset": preset, "parameters": sum(p.numel() for p in model.parameters()),
            "image_size": cfg.image_size, "batch": batch, "train_samples_per_s": round(train_sps, 1),
            "inference_ms_per_sample": round(latency * 1000, 2),
            "peak_rss_mb": round(peak_rss_mb(), 1)}


def _in_own_process(preset: str) -> dict:
    """One variant in a fresh process, so that its peak memory is its own."""
    return in_child(f"import json; from benchmarks.policy import bench_variant; print(json.dumps(bench_variant({preset!r})))")


def bench() -> dict:
    return {"device": "cpu (2 cores)", "variants": [_in_own_process("stereo4dwalker"), _in_own_process("citywalker")],
            "paper": PAPER, "note": "CPU, small CNN backbone at 160x120 vs A100 with DINOv2: not comparable"}
