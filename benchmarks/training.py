"""Training benchmark on the synthetic corpus (``make corpus``): what the corpus holds and cost to
build, training and data-loader speed, inference latency and peak memory of the CPU recipe
(``pipelines/train-cpu.toml``), and the paper's ablation in miniature: ``citywalker`` (CLS only),
``patch``, ``patch-depth`` and ``stereo4dwalker``, each trained with the same budget and seeds
and scored on the corpus's held-out walks beside the training-free baselines.

Ablation runs are kept under ``data/bench/ablation/<preset>-s<seed>``: a finished run is scored
again without training (its checkpoint is its result); delete the folder to retrain.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np

from benchmarks import in_child, peak_rss_mb

CORPUS = Path("data/corpus")
SOURCE = Path("data/corpus-source")
RECIPE = Path("pipelines/train-cpu.toml")
ABLATION = ("citywalker", "patch", "patch-depth", "stereo4dwalker")
PAPER_MAOE = {"citywalker": 17.55, "patch": 16.90, "patch-depth": 16.23, "stereo4dwalker": 15.77}


def corpus(workspace: Path = CORPUS, source: Path = SOURCE) -> dict:
    """Size (hours, rows per split), build time (render, each stage) and the labels' accuracy
    (VO against the renderer's ground truth) of the corpus."""
    from stereourban.dataset.shards import read_dataset
    from stereourban.ledger import Ledger
    from stereourban.odometry.evaluate import evaluate_workspace
    from stereourban.workspace import Workspace

    ws = Workspace(workspace)
    if not (ws.shards_dir() / "_dataset.json").is_file():
        return {}
    rec = read_dataset(ws.shards_dir())
    src = json.loads((source / "corpus.json").read_text()) if (source / "corpus.json").is_file() else {}
    with Ledger(ws.ledger_path) as led:
        entries = led.entries()
    stages: dict[str, float] = {}
    for e in entries:
        stages[e.stage] = stages.get(e.stage, 0.0) + e.seconds
    wall = max(e.started + e.seconds for e in entries) - min(e.started for e in entries)
    renders = [v["render_s"] for v in src.get("videos", {}).values() if v.get("render_s")]
    n_videos = len(src.get("videos", {}))
    odo = evaluate_workspace(ws, source)
    ate = [t["ate_se3_pct_of_length"] for t in odo["trajectories"]]
    scale = [abs(t["scale_error_pct"]) for t in odo["trajectories"]]
    return {"videos": n_videos, "hours_rendered": src.get("hours"),
            "rows": rec.get("counts", {}), "clips": rec.get("clips", {}), "scenarios": rec.get("scenarios", {}),
            "render_s_per_video": round(float(np.mean(renders)), 1) if renders else None,
            "render_s_total_est": round(float(np.mean(renders)) * n_videos, 1) if renders else None,
            "pipeline_wall_s": round(wall, 1), "stage_s": {k: round(v, 1) for k, v in stages.items()},
            "labels_vs_ground_truth": {"trajectories": len(ate), "ate_pct_mean": _r(np.mean(ate)), "ate_pct_max": _r(np.max(ate)),
                                       "abs_scale_error_pct_mean": _r(np.mean(scale)),
                                       "abs_scale_error_pct_max": _r(np.max(scale))} if ate else {}}


def _r(x: float, n: int = 3) -> float | None:
    return None if x is None or not math.isfinite(float(x)) else round(float(x), n)


def loader_speed(shards: Path, workers: int, batches: int = 12, batch_size: int = 32) -> dict:
    """Samples/s of the recipe's data loader alone (decode at 1/8, depth, tracks)."""
    import torch

    from stereourban.dataset.loader import GroupedSampler, collate
    from stereourban.policy.train import dataset_for, load_train_config

    tc, mc, _ = load_train_config(RECIPE)
    ds = dataset_for(shards, "train", mc, tc.reduce)
    loader = torch.utils.data.DataLoader(ds, batch_size=batch_size, sampler=GroupedSampler(ds), num_workers=workers,
                                         collate_fn=collate)
    it = iter(loader)
    next(it)  # workers started, first groups read
    t0 = time.perf_counter()
    n = 0
    for _ in range(batches):
        try:
            n += len(next(it)["past"])
        except StopIteration:
            break
    return {"workers": workers, "samples_per_s": round(n / (time.perf_counter() - t0), 1)}


def inference(shards: Path) -> dict:
    """ms per sample at batch 1 and 32 of the recipe's model on real corpus rows; this process's peak memory."""
    import torch

    from stereourban.dataset.loader import collate
    from stereourban.policy.model import Policy
    from stereourban.policy.train import dataset_for, forward, load_train_config

    tc, mc, _ = load_train_config(RECIPE)
    ds = dataset_for(shards, "test", mc, tc.reduce)
    batch = collate([ds[i] for i in range(min(32, len(ds)))])
    mc.image_size = list(batch["images"].shape[-2:])
    model = Policy(mc).eval()
    out = {"image_size": mc.image_size, "parameters": sum(p.numel() for p in model.parameters())}
    with torch.no_grad():
        for b in (1, len(batch["past"])):
            sub = {k: v[:b] if torch.is_tensor(v) else v for k, v in batch.items()}
            forward(model, sub)
            t0 = time.perf_counter()
            for _ in range(10):
                forward(model, sub)
            out[f"ms_per_sample_batch{b}"] = round((time.perf_counter() - t0) / 10 / b * 1000, 2)
    out["peak_rss_mb"] = round(peak_rss_mb(), 1)
    return out


def train_run(shards: Path, run: Path, preset: str, seed: int, max_steps: int | None = None,
              max_minutes: float | None = None, workers: int | None = None) -> dict:
    """Train the recipe (``preset`` and ``seed`` swapped in) unless ``run`` already finished; its
    figures: steps, minutes, samples/s, the loader's share of the step time, the chosen step."""
    from stereourban.policy.train import load_train_config, read_best, train

    tc, mc, _ = load_train_config(RECIPE, preset)
    tc.seed = seed
    if max_steps:
        tc.max_steps = max_steps
    if max_minutes is not None:
        tc.max_minutes = max_minutes
    if workers is not None:
        tc.num_workers = workers
    done = run / "done.json"
    if done.is_file() and json.loads(done.read_text()).get("train") == dataclasses.asdict(tc):
        return json.loads(done.read_text())["result"]
    t0 = time.perf_counter()
    res = train(shards, run, tc, mc, preset, progress=False)
    logs = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if '"samples_per_s"' in x]
    steady = logs[1:] or logs  # the first log holds the workers' start-up
    result = {"preset": preset, "seed": seed, "steps": res["step"], "minutes": round((time.perf_counter() - t0) / 60, 2),
              "stopped": res["stopped"], "chosen_step": (read_best(run) or {}).get("step"),
              "train_samples_per_s": round(float(np.median([r["samples_per_s"] for r in steady])), 1),
              "data_wait_share": round(float(np.median([r.get("data_wait_share", 0.0) for r in steady])), 4),
              "checkpoint": res["checkpoint"]}
    done.write_text(json.dumps({"train": dataclasses.asdict(tc), "result": result}, indent=2))
    return result


def speed(shards: Path, out: Path) -> dict:
    """A short recipe run with 0 and with 2 loader workers: train samples/s and how much of the
    step time waited on the loader; the loader alone; inference and memory in a fresh process."""
    rows = {}
    for w in (0, 2):
        run = out / f"speed-w{w}"
        r = train_run(shards, run, "stereo4dwalker", 0, max_steps=60, max_minutes=0.0, workers=w)
        rows[f"workers_{w}"] = {k: r[k] for k in ("train_samples_per_s", "data_wait_share")}
    return {"training": rows, "loader": [loader_speed(shards, 0), loader_speed(shards, 2)],
            "inference": in_child("import json, sys; from pathlib import Path; from benchmarks.training import inference; "
                                  "print(json.dumps(inference(Path(sys.argv[1]))))", str(shards))}


def ablation(shards: Path, out: Path, steps: int, seeds: tuple[int, ...] = (0, 1, 2)) -> dict:
    """Each variant x seed trained ``steps`` steps with the recipe, scored on the test split; mean
    and spread (sample std) over seeds of MAOE and L2 per scenario, mean and all."""
    from stereourban.dataset.shards import SCENARIOS
    from stereourban.policy.evaluate import evaluate

    cols = [*SCENARIOS, "mean", "all"]
    runs, tables = [], {}
    base = None
    for preset in ABLATION:
        for seed in seeds:
            r = train_run(shards, out / f"{preset}-s{seed}", preset, seed, max_steps=steps, max_minutes=0.0)
            res = evaluate(r["checkpoint"], shards, "test", ["constant-velocity", "straight-to-goal"] if base is None else [],
                           device="cpu")
            if base is None:
                base = {k: v for k, v in res.items() if k != "policy"}
            tables.setdefault(preset, []).append(res["policy"])
            runs.append({**r, "test": {c: res["policy"][c] for c in ("mean", "all", "turn")}})

    def summary(ts: list[dict]) -> dict:
        out_ = {}
        for c in cols:
            cell = {"count": ts[0][c]["count"]}
            for m in ("maoe_deg", "l2_m", "arrival_acc"):
                vals = [t[c][m] for t in ts if t[c][m] is not None]
                cell[m] = _r(np.mean(vals)) if vals else None
                cell[m + "_std"] = _r(np.std(vals, ddof=1)) if len(vals) > 1 else None
            out_[c] = cell
        return out_

    return {"steps": steps, "seeds": list(seeds), "split": "test",
            "variants": {p: summary(t) for p, t in tables.items()},
            "baselines": base, "runs": runs, "paper_maoe_mean": PAPER_MAOE}


def bench(steps: int = 130) -> dict:
    shards = CORPUS / "shards"
    report: dict = {"corpus": corpus()}
    if not report["corpus"]:
        return {"note": "no corpus: run `make corpus` first"}
    out = Path("data/bench/training")
    report["speed"] = speed(shards, out)
    report["ablation"] = ablation(shards, Path("data/bench/ablation"), steps)
    report["peak_rss_mb_this_process"] = round(peak_rss_mb(), 1)
    return report


def table_lines(ab: dict) -> list[str]:
    """The README's ablation table (markdown): MAOE and L2 per scenario, mean +- std over seeds."""
    from stereourban.dataset.shards import SCENARIOS

    have = [c for c in SCENARIOS if ab["variants"]["stereo4dwalker"][c]["count"]]
    cols = [*have, "mean", "all"]
    lines = ["| variant | patch | depth | tracks | " + " | ".join(f"MAOE {c}" for c in cols) + " | L2 all (m) | paper MAOE |",
             "|---|:-:|:-:|:-:|" + "---:|" * (len(cols) + 2)]
    flags = {"citywalker": ("", "", ""), "patch": ("x", "", ""), "patch-depth": ("x", "x", ""),
             "stereo4dwalker": ("x", "x", "x")}

    def cell(d: dict, m: str) -> str:
        if d[m] is None:
            return "-"
        return f"{d[m]:.2f} ± {d[m + '_std']:.2f}" if d.get(m + "_std") is not None else f"{d[m]:.2f}"

    for p, v in ab["variants"].items():
        lines.append(f"| {p} | " + " | ".join(flags[p]) + " | " + " | ".join(cell(v[c], "maoe_deg") for c in cols)
                     + f" | {cell(v['all'], 'l2_m')} | {PAPER_MAOE[p]} |")
    for name, t in (ab.get("baselines") or {}).items():
        lines.append(f"| {name} | | | | " + " | ".join("-" if t[c]["maoe_deg"] is None else f"{t[c]['maoe_deg']:.2f}"
                                                       for c in cols) + f" | {t['all']['l2_m']:.2f} | |")
    lines.append("| rows | | | | " + " | ".join(str(ab["variants"]["stereo4dwalker"][c]["count"]) for c in cols) + " | | |")
    return lines
