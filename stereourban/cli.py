"""The ``stereourban`` command: a thin layer that parses options, calls the library and sets
the exit status (0: every item done or deliberately filtered; 1: some item failed, after all
others ran; 2: bad usage, config or manifest, before anything is written)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer

from . import __version__
from .config import ConfigError, PipelineConfig, dump_config, load_config
from .manifest import ManifestError, Source, load_manifest, write_manifest
from .workspace import Workspace, atomic_write_text

app = typer.Typer(add_completion=False, no_args_is_help=True, rich_markup_mode=None,
                  help="StereoUrban: Internet VR180 walking videos -> a metric stereo navigation dataset.")

ManifestOpt = typer.Option(..., "--manifest", "-m", help="Source list (CSV or JSONL; see README).")
WorkspaceOpt = typer.Option(..., "--workspace", "-w", help="Output folder; re-runs skip finished work.")
ConfigOpt = typer.Option(None, "--config", "-c", help="Pipeline TOML (default: built-in defaults).")
JobsOpt = typer.Option(None, "--jobs", "-j", help="Worker processes (default: executor.jobs of the config).")
ForceOpt = typer.Option(False, "--force", help="Redo finished items.")
ExecutorOpt = typer.Option(None, "--executor", help="local (default) or ray (needs stereourban[ray]).")
AddressOpt = typer.Option(None, "--address", help="Ray cluster: auto, ray://host:10001, or empty for a local Ray.")
QuietOpt = typer.Option(False, "--quiet", "-q", help="No progress bars.")


def _fail(msg: str, code: int = 2) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code)


def _check_executor(kind: str, what: str) -> None:
    if kind not in ("local", "ray"):
        raise ConfigError(f"{what} {kind!r} is not one of: local, ray")


def _prepare(manifest: Path, workspace: Path, config: Optional[Path], executor: Optional[str],
             quiet: bool, preview: bool = False, stages: list = (), address: Optional[str] = None
             ) -> tuple[list[Source], Workspace, PipelineConfig]:
    """Validate everything (config, manifest, each stage's setup: models present) before writing anything."""
    try:
        cfg = load_config(config)
        if executor is not None:
            cfg.executor.kind = executor
        if address is not None:
            cfg.executor.ray.address = address
        _check_executor(cfg.executor.kind, "executor")
        if cfg.executor.kind == "ray":
            from .ray_executor import _ray

            _ray()
        sources = load_manifest(manifest)
        for stage in stages:
            if stage.check:
                stage.check(cfg)
    except (ConfigError, ManifestError) as e:
        _fail(str(e))
    if quiet:
        cfg.executor.progress = False
    if preview:
        cfg.rectify.preview = True
    ws = Workspace(workspace)
    ws.clean_temporaries()
    atomic_write_text(ws.config_path, dump_config(cfg))  # the resolved config, next to the outputs
    write_manifest(ws.root / "manifest.csv", sources)  # what inspect lists as pending
    return sources, ws, cfg


def _run_stages(names: list[str], manifest: Path, workspace: Path, config: Optional[Path], jobs: Optional[int],
                force: bool, executor: Optional[str], quiet: bool, preview: bool = False,
                address: Optional[str] = None) -> None:
    from .executor import StageContext, run_stage
    from .stages import get_stage

    stages = [get_stage(n) for n in names]
    sources, ws, cfg = _prepare(manifest, workspace, config, executor, quiet, preview, stages, address)
    ctx = StageContext(ws, cfg, force)
    failed = 0
    for stage in stages:
        summary = run_stage(stage, sources, ctx, jobs=jobs or cfg.executor.jobs, progress=cfg.executor.progress,
                            executor=cfg.executor.kind)
        typer.echo(summary.line(), err=True)
        for item, reason in summary.failures:
            typer.echo(f"  failed {item}: {reason}", err=True)
        failed += summary.failed
    if failed:
        typer.echo(f"{failed} item(s) failed; see `stereourban inspect --workspace {workspace}` "
                   f"and {ws.root / 'logs'}", err=True)
        raise typer.Exit(1)


PreviewOpt = typer.Option(False, "--preview", help="Write preview.png and anaglyph.png per clip.")


def _stage_command(name: str, help_text: str) -> None:
    def command(manifest: Path = ManifestOpt, workspace: Path = WorkspaceOpt, config: Optional[Path] = ConfigOpt,
                jobs: Optional[int] = JobsOpt, force: bool = ForceOpt, executor: Optional[str] = ExecutorOpt,
                quiet: bool = QuietOpt, address: Optional[str] = AddressOpt) -> None:
        _run_stages([name], manifest, workspace, config, jobs, force, executor, quiet, address=address)

    command.__doc__ = help_text
    app.command(name)(command)


def _register() -> None:
    from .stages import all_stages

    for stage in all_stages():
        if stage.name not in ("rectify", "filter"):  # these two have options of their own, below
            _stage_command(stage.name, stage.help)


_register()  # download, probe first in --help: the pipeline's order


@app.command("rectify")
def rectify_cmd(manifest: Path = ManifestOpt, workspace: Path = WorkspaceOpt, config: Optional[Path] = ConfigOpt,
                jobs: Optional[int] = JobsOpt, force: bool = ForceOpt, executor: Optional[str] = ExecutorOpt,
                quiet: bool = QuietOpt, preview: bool = PreviewOpt, address: Optional[str] = AddressOpt) -> None:
    """Cut clips and turn each eye into a rectified pinhole view, correcting the lens misalignment."""
    _run_stages(["rectify"], manifest, workspace, config, jobs, force, executor, quiet, preview, address)


@app.command("filter")
def filter_cmd(manifest: Path = ManifestOpt, workspace: Path = WorkspaceOpt, config: Optional[Path] = ConfigOpt,
               jobs: Optional[int] = JobsOpt, force: bool = ForceOpt, executor: Optional[str] = ExecutorOpt,
               quiet: bool = QuietOpt, address: Optional[str] = AddressOpt,
               calibrate: Optional[Path] = typer.Option(None, "--calibrate", help="labels.csv (clip_id,start_s,end_s,"
                                                        "walking): print precision/recall per threshold")) -> None:
    """Keep the windows of egocentric forward walking (motion check, optional Qwen2-VL scorer)."""
    try:
        _run_stages(["filter"], manifest, workspace, config, jobs, force, executor, quiet, address=address)
    finally:
        if calibrate is not None:
            from .filters.calibrate import CalibrationError, calibrate as run_calibration, print_calibration

            try:
                report = run_calibration(Workspace(workspace), calibrate)
            except CalibrationError as e:
                _fail(str(e))
            atomic_write_text(Workspace(workspace).root / "filter_calibration.json", json.dumps(report, indent=2))
            print_calibration(report)


@app.command("run")
def run_all(manifest: Path = ManifestOpt, workspace: Path = WorkspaceOpt, config: Optional[Path] = ConfigOpt,
            jobs: Optional[int] = JobsOpt, force: bool = ForceOpt, executor: Optional[str] = ExecutorOpt,
            quiet: bool = QuietOpt, preview: bool = PreviewOpt, address: Optional[str] = AddressOpt) -> None:
    """Every stage, in order."""
    from .stages import all_stages

    _run_stages([s.name for s in all_stages()], manifest, workspace, config, jobs, force, executor, quiet, preview,
                address)


@app.command("train")
def train_cmd(shards: Path = typer.Option(..., "--shards", help="Shard folder (W/shards)"),
              out: Path = typer.Option(..., "--out", help="Run folder; an existing run resumes from its last checkpoint"),
              config: Optional[Path] = typer.Option(None, "--config", "-c", help="Training TOML ([train], [model], preset)"),
              preset: Optional[str] = typer.Option(None, "--preset", help="stereo4dwalker (default), citywalker, patch, "
                                                   "patch-depth, mono"),
              max_steps: Optional[int] = typer.Option(None, "--max-steps"),
              batch_size: Optional[int] = typer.Option(None, "--batch-size"),
              device: Optional[str] = typer.Option(None, "--device", help="auto (default), cpu, cuda"),
              workers: Optional[int] = typer.Option(None, "--workers", help="Data loader worker processes"),
              quiet: bool = QuietOpt) -> None:
    """Train the bundled policy on the shards' train split (validation on val), with checkpoints."""
    from .policy.train import load_train_config, train

    try:
        tc, mc, name = load_train_config(config, preset)
        for key, v in (("max_steps", max_steps), ("batch_size", batch_size), ("device", device), ("num_workers", workers)):
            if v is not None:
                setattr(tc, key, v)
        res = train(shards, out, tc, mc, name, progress=not quiet)
    except (ConfigError, FileNotFoundError) as e:
        _fail(str(e))
    typer.echo(json.dumps(res))


@app.command("evaluate")
def evaluate_cmd(checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="Policy checkpoint or run folder"),
                 shards: Path = typer.Option(..., "--shards"),
                 split: str = typer.Option("test", "--split"),
                 baselines: str = typer.Option("constant-velocity,straight-to-goal", "--baselines",
                                               help="Comma-separated training-free baselines ('' for none)"),
                 compare: list[str] = typer.Option([], "--compare", help="NAME=CHECKPOINT, e.g. citywalker=runs/cw"),
                 as_json: bool = typer.Option(False, "--json", help="One JSON object: method -> scenario -> metrics"),
                 predictions: Optional[Path] = typer.Option(None, "--predictions", help="Per-sample predictions (Parquet)"),
                 device: str = typer.Option("auto", "--device"),
                 executor: str = typer.Option("local", "--executor", help="local, or ray: an actor pool of policies"),
                 address: Optional[str] = AddressOpt,
                 actors: int = typer.Option(2, "--actors", help="Ray actors (each loads the checkpoint once)")) -> None:
    """The paper's table (L2, MAOE, arrival per scenario, Mean, All) for the policy and baselines."""
    from .policy.evaluate import evaluate
    from .policy.metrics import format_table

    others = {}
    for c in compare:
        if "=" not in c:
            _fail(f"--compare takes NAME=CHECKPOINT, got {c!r}")
        k, v = c.split("=", 1)
        others[k] = v
    try:
        _check_executor(executor, "--executor")
        res = evaluate(checkpoint, shards, split, [b for b in baselines.split(",") if b], others, predictions, device,
                       executor=executor, actors=actors, address=address or "")
    except (FileNotFoundError, ValueError, ConfigError) as e:
        _fail(str(e))
    if as_json:
        typer.echo(json.dumps(res))
    else:
        typer.echo(format_table(res))
        if predictions:
            typer.echo(f"predictions: {predictions}")


@app.command("serve")
def serve_cmd(checkpoint: Path = typer.Option(..., "--checkpoint"), host: str = typer.Option("127.0.0.1", "--host"),
              port: int = typer.Option(8000, "--port"), device: str = typer.Option("cpu", "--device")) -> None:
    """Serve the policy over HTTP (FastAPI): POST /predict with frames, positions and a sub-goal."""
    import uvicorn

    from .policy.serve import create_app

    try:
        app_ = create_app(checkpoint, device)
    except (FileNotFoundError, ValueError) as e:
        _fail(str(e))
    uvicorn.run(app_, host=host, port=port)


@app.command("evaluate-odometry")
def evaluate_odometry_cmd(workspace: Path = WorkspaceOpt,
                          gt: Path = typer.Option(..., "--gt", help="Ground truth: DIR/<video_id>.gt/left.tum "
                                                  "(synthetic source), DIR/<clip_id>.tum or DIR/<video_id>.tum"),
                          as_json: bool = typer.Option(False, "--json")) -> None:
    """ATE/RPE of every trajectory against ground truth (evo; SE(3) and Sim(3)), with plots."""
    from .ledger import Ledger
    from .odometry.evaluate import evaluate_tum, find_ground_truth, summary
    from .stages.odometry import tum_paths

    ws = Workspace(workspace)
    if not ws.ledger_path.is_file():
        _fail(f"{workspace} has no ledger: run the pipeline first")
    rows, missing = [], []
    with Ledger(ws.ledger_path) as led:
        clips = [(e.item, e.video_id) for e in led.entries("odometry") if e.status == "done"]
    for clip_id, video_id in clips:
        ref = find_ground_truth(gt, video_id, clip_id)
        if ref is None:
            missing.append(clip_id)
            continue
        for est in tum_paths(ws, clip_id):
            rows.append(evaluate_tum(est, ref, plot=est.with_suffix(".eval.png")))
    report = {"trajectories": rows, "mean": summary(rows), "without_ground_truth": missing}
    atomic_write_text(ws.odometry_dir() / "eval.json", json.dumps(report, indent=2))
    if as_json:
        typer.echo(json.dumps(report, indent=2))
        return
    for r in rows:
        typer.echo(f"{Path(r['estimate']).name}: ATE {100 * r['ate_se3_rmse_m']:.2f} cm = "
                   f"{r['ate_se3_pct_of_length']:.3f}% of {r['path_length_m']:.2f} m (SE3), "
                   f"scale error {r['scale_error_pct']:.3f}%, RPE {100 * r.get('rpe_m_per_m', float('nan')):.2f} cm/m")
    if missing:
        typer.echo(f"no ground truth for: {', '.join(missing)}", err=True)
    if not rows:
        _fail("nothing to evaluate", 1)


@app.command("inspect")
def inspect_cmd(workspace: Optional[Path] = typer.Option(None, "--workspace", "-w", help="A workspace to report on."),
                shards: Optional[Path] = typer.Option(None, "--shards", help="A shard folder: counts, scenario mix "
                                                      "and a contact sheet PNG"),
                sheet: Optional[Path] = typer.Option(None, "--sheet", help="Contact sheet path (default: "
                                                     "SHARDS/../contact_sheet.png)"),
                samples: int = typer.Option(8, "--samples", help="Samples on the contact sheet"),
                as_json: bool = typer.Option(False, "--json", help="One JSON object on stdout.")) -> None:
    """Per video and clip: each stage's status, reason and key figures (or, with --shards, what the shards hold)."""
    if shards is not None:
        from .dataset.report import contact_sheet, print_shards_report, shards_report

        try:
            rep = shards_report(shards)
            if sum(rep["rows"].values()):
                rep["contact_sheet"] = str(contact_sheet(shards, sheet or shards.parent / "contact_sheet.png", samples))
        except (FileNotFoundError, ValueError) as e:
            _fail(str(e))
        if as_json:
            typer.echo(json.dumps(rep, indent=2))
        else:
            print_shards_report(rep)
            if rep.get("contact_sheet"):
                typer.echo(f"contact sheet: {rep['contact_sheet']}")
        return
    if workspace is None:
        _fail("give --workspace W (or --shards DIR)")
    from .inspect import print_report, workspace_report
    from .stages import all_stages

    if not workspace.is_dir():
        _fail(f"workspace {workspace} does not exist")
    stages = [(s.name, s.kind) for s in all_stages()]
    report = workspace_report(Workspace(workspace), stages)
    if as_json:
        typer.echo(json.dumps(report, indent=2, default=str))
    else:
        print_report(report, stages)


def _eye_size(text: str) -> tuple[int, int]:
    try:
        if "x" in text:
            w, h = (int(v) for v in text.lower().split("x"))
        else:
            w = h = int(text)
    except ValueError:
        _fail(f"--eye-size must be N or WxH, got {text!r}")
    return w, h


@app.command("synth")
def synth_cmd(out_dir: Path = typer.Argument(..., help="Folder for NAME.mp4 and NAME.gt/"),
              preset: str = typer.Option("walk", help="walk, crowd, stand or straight"),
              name: Optional[str] = typer.Option(None, help="File name (default: the preset)"),
              seconds: float = typer.Option(10.0), fps: float = typer.Option(30.0),
              eye_size: str = typer.Option("960", help="Per-eye size: N (square) or WxH, e.g. 960x1080 for 16:9"),
              seed: int = typer.Option(0), layout: str = typer.Option("sbs", help="sbs, rl, tb, mono, dup"),
              baseline: float = typer.Option(0.063, help="Stereo baseline, metres"),
              misalignment: str = typer.Option("0.25,-0.35,0.2", help="Right-eye rotation X,Y,Z in degrees"),
              pedestrians: int = typer.Option(-1, help="-1: the preset's number"),
              jobs: int = typer.Option(2, "--jobs", "-j"), quiet: bool = QuietOpt) -> None:
    """Render a synthetic VR180 walking video with exact ground truth."""
    from .synth.video import SynthConfig, render_video

    w, h = _eye_size(eye_size)
    try:
        mis = [float(v) for v in misalignment.split(",")]
    except ValueError:
        _fail(f"--misalignment must be three comma-separated degrees, got {misalignment!r}")
    cfg = SynthConfig(preset=preset, seconds=seconds, fps=fps, eye_width=w, eye_height=h, seed=seed, layout=layout,
                      baseline_m=baseline, misalignment_deg=mis, pedestrians=pedestrians)
    try:
        cfg.validate()
    except ConfigError as e:
        _fail(str(e))
    path = render_video(cfg, out_dir, name or preset, jobs=jobs, progress=not quiet)
    typer.echo(str(path))


@app.command("sample")
def sample_cmd(out: Path = typer.Option(Path("data/sample-source"), help="Folder for the rendered videos"),
               manifest: Path = typer.Option(Path("manifests/sample.csv"), help="Manifest to write"),
               jobs: int = typer.Option(2, "--jobs", "-j"), quiet: bool = QuietOpt) -> None:
    """Render the embedded sample set once (cached) and write its manifest."""
    from .synth.sample import build_sample

    sources = build_sample(out, manifest, jobs=jobs, progress=not quiet)
    typer.echo(f"{len(sources)} sample videos in {out}; manifest {manifest}")


@app.command("discover")
def discover_cmd(query: str = typer.Argument(..., help="Search words, e.g. 'VR180 walking tour Tokyo'"),
                 max_results: int = typer.Option(20, "--max", help="Search hits to examine"),
                 out: Path = typer.Option(..., "--out", help="Manifest to write or merge into")) -> None:
    """Build (or extend) a manifest from a YouTube search, keeping VR180-looking videos."""
    from .discover import discover

    try:
        kept, skipped = discover(query, max_results, out)
    except ManifestError as e:
        _fail(str(e))
    for vid, why in skipped:
        typer.echo(f"skipped {vid}: {why}", err=True)
    typer.echo(f"{len(kept)} new VR180 video(s) added to {out}")


@app.command("version")
def version_cmd() -> None:
    """Print the version."""
    typer.echo(__version__)


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:
        typer.echo("interrupted: finished items are kept; re-run to continue", err=True)
        sys.exit(130)


__all__ = ["app", "main", "write_manifest"]
