"""``train``, ``evaluate`` and ``serve``: the bundled policy on the shards."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from ..config import ConfigError
from .common import AddressOpt, DeviceOpt, QuietOpt, app, check_executor, fail


def _train_table(res: dict) -> list[str]:
    """The end of a training run: its validation metrics and where the checkpoint is."""
    rows = [("steps", res.get("step")), ("stopped at", res.get("stopped")), ("minutes", res.get("minutes")),
            ("chosen step", res.get("chosen_step"))]
    rows += [(k.replace("val_", "validation "), round(v, 4) if isinstance(v, float) else v)
             for k, v in res.items() if k.startswith("val_")]
    width = max(len(k) for k, _ in rows)
    return [f"{k:<{width}}  {v}" for k, v in rows] + [f"checkpoint: {res.get('checkpoint')}"]


@app.command("train")
def train_cmd(shards: Path = typer.Option(..., "--shards", help="Shard folder (W/shards)"),
              out: Path = typer.Option(..., "--out", help="Run folder; an existing run resumes from its last checkpoint"),
              config: Optional[Path] = typer.Option(None, "--config", "-c", help="Training TOML ([train], [model], preset)"),
              preset: Optional[str] = typer.Option(None, "--preset", help="stereo4dwalker (default), citywalker, patch, "
                                                   "patch-depth, mono"),
              max_steps: Optional[int] = typer.Option(None, "--max-steps"),
              batch_size: Optional[int] = typer.Option(None, "--batch-size"),
              device: Optional[str] = DeviceOpt,
              jobs: Optional[int] = typer.Option(None, "--jobs", "-j", help="Data loader worker processes "
                                                 "(default: the config's num_workers)"),
              as_json: bool = typer.Option(False, "--json", help="Print the run's record as one JSON object."),
              quiet: bool = QuietOpt) -> None:
    """Train the bundled policy on the shards' train split (validation on val), with checkpoints."""
    from ..policy.train import load_train_config, train

    try:
        tc, mc, name = load_train_config(config, preset)
        for key, v in (("max_steps", max_steps), ("batch_size", batch_size), ("device", device), ("num_workers", jobs)):
            if v is not None:
                setattr(tc, key, v)
        res = train(shards, out, tc, mc, name, progress=not quiet)
    except (ConfigError, FileNotFoundError) as e:
        fail(str(e))
    if as_json:
        typer.echo(json.dumps(res))
    else:
        for line in _train_table(res):
            typer.echo(line)


@app.command("evaluate")
def evaluate_cmd(checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="Policy checkpoint or run folder"),
                 shards: Path = typer.Option(..., "--shards"),
                 split: str = typer.Option("test", "--split", help="train, val, test, or all (every row of the folder)"),
                 baselines: str = typer.Option("constant-velocity,straight-to-goal", "--baselines",
                                               help="Comma-separated training-free baselines ('' for none)"),
                 compare: list[str] = typer.Option([], "--compare", help="NAME=CHECKPOINT, e.g. citywalker=runs/cw"),
                 as_json: bool = typer.Option(False, "--json", help="One JSON object: method -> scenario -> metrics"),
                 predictions: Optional[Path] = typer.Option(None, "--predictions", help="Per-sample predictions (Parquet)"),
                 device: Optional[str] = DeviceOpt,
                 executor: Optional[str] = typer.Option(None, "--executor", help="local (default), or ray: an actor "
                                                        "pool of policies"),
                 address: Optional[str] = AddressOpt,
                 jobs: int = typer.Option(2, "--jobs", "-j", help="Ray actors (each loads the checkpoint once)")) -> None:
    """The paper's table (L2, MAOE, arrival per scenario, Mean, All) for the policy and baselines."""
    from ..policy.evaluate import evaluate
    from ..policy.metrics import format_table

    others = {}
    for c in compare:
        if "=" not in c:
            fail(f"--compare takes NAME=CHECKPOINT, got {c!r}")
        k, v = c.split("=", 1)
        others[k] = v
    if split not in ("train", "val", "test", "all"):
        fail(f"--split must be train, val, test or all, got {split!r}")
    try:
        check_executor(executor or "local", "--executor")
        res = evaluate(checkpoint, shards, split, [b for b in baselines.split(",") if b], others, predictions,
                       device or "auto", executor=executor or "local", actors=jobs, address=address or "")
    except (FileNotFoundError, ValueError, ConfigError) as e:
        fail(str(e))
    if as_json:
        typer.echo(json.dumps(res))
    else:
        typer.echo(format_table(res))
        if predictions:
            typer.echo(f"predictions: {predictions}")


@app.command("serve")
def serve_cmd(checkpoint: Path = typer.Option(..., "--checkpoint"), host: str = typer.Option("127.0.0.1", "--host"),
              port: int = typer.Option(8000, "--port"), device: Optional[str] = DeviceOpt) -> None:
    """Serve the policy over HTTP (FastAPI): POST /predict with frames, positions and a sub-goal."""
    import uvicorn

    from ..policy.serve import create_app
    from ..policy.train import pick_device

    try:
        app_ = create_app(checkpoint, str(pick_device(device or "auto")))
    except (FileNotFoundError, ValueError) as e:
        fail(str(e))
    uvicorn.run(app_, host=host, port=port)
