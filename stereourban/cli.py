"""The ``stereourban`` command: a thin layer that parses options, calls the library and sets
the exit status (0: every item done or deliberately filtered; 1: some item failed, after all
others ran; 2: bad usage, config or manifest, before anything is written)."""

from __future__ import annotations

import contextlib
import inspect
import json
import sys
from pathlib import Path
from typing import Optional

import typer

from . import __version__
from .config import ConfigError
from .manifest import ManifestError, Source, load_manifest, write_manifest
from .workspace import Workspace, WorkspaceBusy, atomic_write_text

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
    from .stages.graph import EXECUTORS

    if kind not in EXECUTORS:
        raise ConfigError(f"{what} {kind!r} is not one of: {', '.join(EXECUTORS)}")


def _prepare(manifest: Path, workspace: Path, config: Optional[Path], executor: Optional[str], quiet: bool,
             stages: list, options: dict, address: Optional[str] = None, held: Optional[contextlib.ExitStack] = None,
             command: str = "") -> tuple[list[Source], Workspace, object]:
    """Validate everything (config, manifest, each stage's setup: models present) before writing anything."""
    from .pipeline import dump_config, load_config

    try:
        cfg = load_config(config)
        if executor is not None:
            cfg.executor.kind = executor
        if address is not None:
            cfg.executor.ray.address = address
        _check_executor(cfg.executor.kind, "executor")
        if cfg.executor.kind == "ray":
            from .ray_executor import ray_module

            ray_module()
        sources = load_manifest(manifest)
        for stage in stages:
            for opt in stage.options:
                if opt.apply is not None:
                    opt.apply(cfg, options[opt.name])
            stage.check(cfg)
    except (ConfigError, ManifestError) as e:
        _fail(str(e))
    if quiet:
        cfg.executor.progress = False
    ws = Workspace(workspace)
    if held is not None:  # nothing is written before the lock is ours
        try:
            held.enter_context(ws.lock(command))
        except WorkspaceBusy as e:
            _fail(str(e))
    ws.clean_temporaries()
    atomic_write_text(ws.config_path, dump_config(cfg))  # the resolved config, next to the outputs
    write_manifest(ws.manifest_path, sources)  # what inspect lists as pending
    return sources, ws, cfg


def _run_stages(names: list[str], manifest: Path, workspace: Path, config: Optional[Path], jobs: Optional[int],
                force: bool, executor: Optional[str], quiet: bool, address: Optional[str] = None,
                **options) -> None:
    with contextlib.ExitStack() as held:  # the workspace lock, from the config it writes to its last stage
        _stages_held(names, manifest, workspace, config, jobs, force, executor, quiet, address, options, held)


def _stages_held(names, manifest, workspace, config, jobs, force, executor, quiet, address, options, held) -> None:
    from .executor import run_stage
    from .pipeline import GRAPH
    from .stages.base import StageContext

    stages = [GRAPH.get(n) for n in names]
    sources, ws, cfg = _prepare(manifest, workspace, config, executor, quiet, stages, options, address,
                                held, " ".join(["stereourban", *names]))
    ctx = StageContext(ws, cfg, force)
    failed = 0
    try:
        for stage in stages:
            summary = run_stage(stage, sources, ctx, later=GRAPH.downstream(stage.name), jobs=jobs or cfg.executor.jobs,
                                progress=cfg.executor.progress, executor=cfg.executor.kind)
            typer.echo(summary.line(), err=True)
            for item, reason in summary.failures:
                typer.echo(f"  failed {item}: {reason}", err=True)
            failed += summary.failed
    finally:  # e.g. filter --calibrate reports on what was scored, also when items failed
        for stage in stages:
            for opt in stage.options:
                if opt.after is not None:
                    try:
                        opt.after(ws, options[opt.name])
                    except ValueError as e:
                        _fail(str(e))
    if failed:
        typer.echo(f"{failed} item(s) failed; see `stereourban inspect --workspace {workspace}` "
                   f"and {ws.root / 'logs'}", err=True)
        raise typer.Exit(1)


def _option_params(stages: list) -> list[inspect.Parameter]:
    """The typer parameters of the stages' own options (--preview, --calibrate, ...)."""
    params = []
    for stage in stages:
        for opt in stage.options:
            default = typer.Option(False if opt.type is bool else None, opt.name, help=opt.help)
            annotation = bool if opt.type is bool else Optional[opt.type]
            params.append(inspect.Parameter(opt.name.lstrip("-").replace("-", "_"), inspect.Parameter.KEYWORD_ONLY,
                                            default=default, annotation=annotation))
    return params


def _stage_command(name: str, names: list[str], help_text: str, stages: list) -> None:
    """Register command ``name`` running ``names`` in order, with the shared options and the stages' own."""
    shared = [("manifest", Path, ManifestOpt), ("workspace", Path, WorkspaceOpt), ("config", Optional[Path], ConfigOpt),
              ("jobs", Optional[int], JobsOpt), ("force", bool, ForceOpt), ("executor", Optional[str], ExecutorOpt),
              ("quiet", bool, QuietOpt), ("address", Optional[str], AddressOpt)]
    own = _option_params(stages)
    flags = {p.name: opt.name for p, opt in zip(own, [o for s in stages for o in s.options])}

    def command(**kw) -> None:
        options = {flags[k]: kw.pop(k) for k in list(kw) if k in flags}
        _run_stages(names, **kw, **options)

    params = [inspect.Parameter(n, inspect.Parameter.KEYWORD_ONLY, default=d, annotation=t) for n, t, d in shared]
    command.__signature__ = inspect.Signature(params + own)
    command.__annotations__ = {p.name: p.annotation for p in params + own}
    command.__doc__ = help_text
    app.command(name)(command)


def _register() -> None:
    from .pipeline import GRAPH

    for stage in GRAPH.stages:  # the pipeline's order in --help
        _stage_command(stage.name, [stage.name], stage.help, [stage])
    _stage_command("run", GRAPH.names, "Every stage, in order.", GRAPH.stages)


_register()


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
                 split: str = typer.Option("test", "--split", help="train, val, test, or all (every row of the folder)"),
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
    if split not in ("train", "val", "test", "all"):
        _fail(f"--split must be train, val, test or all, got {split!r}")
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
    from .odometry.evaluate import evaluate_workspace, report_lines

    ws = Workspace(workspace)
    if not ws.ledger_path.is_file():
        _fail(f"{workspace} has no ledger: run the pipeline first")
    report = evaluate_workspace(ws, gt)
    if as_json:
        typer.echo(json.dumps(report, indent=2))
        return
    for line in report_lines(report):
        typer.echo(line)
    if report["without_ground_truth"]:
        typer.echo(f"no ground truth for: {', '.join(report['without_ground_truth'])}", err=True)
    if not report["trajectories"]:
        _fail("nothing to evaluate", 1)


EXPORT_FORMATS = ("annotations", "lerobot", "kitti", "opencv", "ros")


@app.command("export")
def export_cmd(workspace: Path = WorkspaceOpt,
               fmt: str = typer.Option(..., "--format", help="annotations (everything but pixels, with a dataset "
                                       "card), lerobot (LeRobot v3.0), kitti, opencv or ros (per trajectory segment)"),
               out: Path = typer.Option(..., "--out", help="Folder to write (annotations and lerobot: replaced whole)"),
               quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars.")) -> None:
    """A workspace in the formats other tools read: an annotations release, LeRobot, KITTI, OpenCV, ROS."""
    from .export.camera_formats import ExportError, export

    if fmt not in EXPORT_FORMATS:
        _fail(f"unknown format {fmt!r} (choose from {', '.join(EXPORT_FORMATS)})")
    if not workspace.is_dir():
        _fail(f"workspace {workspace} does not exist")
    ws = Workspace(workspace)
    try:
        if fmt == "annotations":
            from .export.annotations import export_annotations

            rel = export_annotations(ws, out, progress=not quiet)
            size = sum(f["bytes"] for f in rel["files"].values())
            typer.echo(f"annotations of {rel['videos']} video(s), {rel['clips']} clip(s), "
                       f"{sum(rel['counts'].values())} rows in {out} ({size / 1e3:.1f} kB)")
        elif fmt == "lerobot":
            from .export.lerobot import export_lerobot

            info = export_lerobot(ws, out, progress=not quiet)
            typer.echo(f"LeRobot v3.0 dataset: {info['total_episodes']} episode(s), {info['total_frames']} frames "
                       f"at {info['fps']} fps in {out}")
        else:
            written = export(ws, fmt, out)
            typer.echo(f"{len(written)} file(s) in {out}")
    except ExportError as e:
        _fail(str(e))


@app.command("rehydrate")
def rehydrate_cmd(annotations: Path = typer.Option(..., "--annotations", help="An annotations release folder"),
                  workspace: Path = WorkspaceOpt, jobs: Optional[int] = typer.Option(None, "--jobs", "-j"),
                  executor: Optional[str] = typer.Option(None, "--executor", help="local or ray"),
                  quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars."),
                  as_json: bool = typer.Option(False, "--json", help="Print the per-video report as JSON.")) -> None:
    """Rebuild a workspace from an annotations release: download each source again, check it is the
    released video, rebuild clips, pairs and shards with the released calibration, poses and labels."""
    from .rehydrate import ReleaseError, rehydrate

    try:
        if executor is not None:
            _check_executor(executor, "--executor")
        report = rehydrate(annotations, workspace, jobs=jobs or 1, progress=not quiet, executor=executor or "local",
                           echo=lambda m: typer.echo(m, err=True))
    except (ReleaseError, ConfigError, WorkspaceBusy) as e:
        _fail(str(e))
    bad = {v: r for v, r in report["videos"].items() if r["status"] != "done"}
    if as_json:
        typer.echo(json.dumps(report, indent=2))
    else:
        for v, r in report["videos"].items():
            typer.echo(f"{v}: {r['status']}" + (f" at {r['stage']}: {r['reason']}" if r["status"] != "done" else
                                               f" ({len(r['clips'])} clip(s))"))
    if bad:
        typer.echo(f"{len(bad)} of {len(report['videos'])} video(s) not rebuilt; see {workspace / 'rehydrate.json'}",
                   err=True)
        raise typer.Exit(1)


@app.command("report")
def report_cmd(workspace: Path = WorkspaceOpt,
               out: Optional[Path] = typer.Option(None, "--out", help="Folder of the site (default W/report)"),
               quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar.")) -> None:
    """A static HTML report of the workspace: every video and clip, its decisions, overlay videos and plots."""
    from .report import build_report

    if not workspace.is_dir():
        _fail(f"workspace {workspace} does not exist")
    rep = build_report(Workspace(workspace), out, progress=not quiet)
    typer.echo(f"report: {rep['clips_built']} clip page(s) built, {rep['clips_skipped']} up to date, "
               f"{rep['seconds']:.1f} s: {Path(rep['out']) / 'index.html'}")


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
        from .dataset.card import write_shards_card
        from .dataset.report import contact_sheet, print_shards_report, shards_report

        try:
            rep = shards_report(shards)
            rep["card"] = str(write_shards_card(shards))  # README.md: the folder as a Hugging Face dataset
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
            typer.echo(f"dataset card: {rep['card']}")
        return
    if workspace is None:
        _fail("give --workspace W (or --shards DIR)")
    from .inspect import print_report, workspace_report
    from .pipeline import GRAPH

    if not workspace.is_dir():
        _fail(f"workspace {workspace} does not exist")
    report = workspace_report(Workspace(workspace), GRAPH.stages)
    if as_json:
        typer.echo(json.dumps(report, indent=2, default=str))
    else:
        print_report(report, GRAPH.stages)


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
              projection: str = typer.Option("equirect", help="equirect (half-equirect eyes) or fisheye (equidistant)"),
              fov: float = typer.Option(190.0, "--fov", help="Fisheye field of view, degrees"),
              meta: str = typer.Option("equi", help="Spherical metadata: equi, mesh (equirect lattice or fisheye "
                                       "mesh), none"),
              container: str = typer.Option("mp4", help="mp4, or webm (VP9/AV1 with Matroska StereoMode + Projection)"),
              codec: str = typer.Option("h264", help="h264, hevc, av1, vp9"),
              pix_fmt: str = typer.Option("yuv420p", "--pix-fmt", help="yuv420p or yuv420p10le"),
              rolling_shutter_ms: float = typer.Option(0.0, "--rolling-shutter-ms",
                                                       help="Sensor readout, ms: row v exposed at t + (v/H - 1/2) R"),
              exposure_ms: float = typer.Option(0.0, "--exposure-ms", help="Exposure, ms: motion blur from "
                                                "sub-frame renders"),
              exposure_steps: int = typer.Option(0, "--exposure-steps", help="Auto-exposure gain steps over the walk"),
              white_balance_steps: int = typer.Option(0, "--white-balance-steps", help="White-balance steps"),
              eye_colour: str = typer.Option("1,1,1", "--eye-colour", help="The right eye's fixed R,G,B gain"),
              stream_mbps: float = typer.Option(0.0, "--stream-mbps", help="Re-encode as streamed: Mb/s at "
                                                "3840x2160 30 fps, scaled to this size (YouTube 4K: 12-20)"),
              stream_codec: str = typer.Option("vp9", "--stream-codec", help="vp9 or av1"),
              jobs: int = typer.Option(2, "--jobs", "-j"), quiet: bool = QuietOpt) -> None:
    """Render a synthetic VR180 walking video with exact ground truth (and, on request, a real
    camera's nuisances: rolling shutter, blur, exposure and colour steps, a streaming re-encode)."""
    from .synth.video import SynthConfig, render_video

    w, h = _eye_size(eye_size)
    try:
        mis = [float(v) for v in misalignment.split(",")]
    except ValueError:
        _fail(f"--misalignment must be three comma-separated degrees, got {misalignment!r}")
    try:
        colour = [float(v) for v in eye_colour.split(",")]
    except ValueError:
        _fail(f"--eye-colour must be three comma-separated gains, got {eye_colour!r}")
    cfg = SynthConfig(preset=preset, seconds=seconds, fps=fps, eye_width=w, eye_height=h, seed=seed, layout=layout,
                      baseline_m=baseline, misalignment_deg=mis, pedestrians=pedestrians, projection=projection,
                      fov_deg=fov, meta=meta, container=container, codec=codec, pix_fmt=pix_fmt,
                      rolling_shutter_ms=rolling_shutter_ms, exposure_ms=exposure_ms, exposure_steps=exposure_steps,
                      white_balance_steps=white_balance_steps, eye_colour=colour, stream_mbps_4k=stream_mbps,
                      stream_codec=stream_codec)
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


@app.command("corpus")
def corpus_cmd(out: Path = typer.Option(Path("data/corpus-source"), help="Folder for the rendered walks"),
               manifest: Path = typer.Option(Path("manifests/corpus.csv"), help="Manifest to write"),
               videos: int = typer.Option(18, "--videos", help="Walks (the last 4 are the test split, the 2 before "
                                          "them val: pipelines/corpus.toml names them)"),
               seconds: float = typer.Option(50.0, "--seconds"), fps: float = typer.Option(10.0, "--fps"),
               eye: int = typer.Option(480, "--eye", help="Square eye size, px"),
               seed: int = typer.Option(0, "--seed"),
               jobs: int = typer.Option(2, "--jobs", "-j"), quiet: bool = QuietOpt) -> None:
    """Render the synthetic training corpus once (cached) and write its manifest."""
    from .synth.corpus import CorpusConfig, build_corpus

    sources = build_corpus(out, manifest, CorpusConfig(videos=videos, seconds=seconds, fps=fps, eye=eye, seed=seed),
                           jobs=jobs, progress=not quiet)
    typer.echo(f"{len(sources)} corpus walks in {out}; manifest {manifest}")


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
