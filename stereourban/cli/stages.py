"""``stereourban run`` and one command per stage, all made from the stage graph: the shared
options (``--manifest``, ``--workspace``, ``--config``, ``--jobs``, ``--force``, ``--executor``)
and each stage's own (``--preview``, ``--calibrate``)."""

from __future__ import annotations

import contextlib
import inspect
from pathlib import Path
from typing import Optional

import typer

from ..config import ConfigError
from ..manifest import ManifestError, Source, load_manifest, write_manifest
from ..workspace import Workspace, WorkspaceBusy, atomic_write_text
from .common import (AddressOpt, ConfigOpt, ExecutorOpt, ForceOpt, JobsOpt, ManifestOpt, QuietOpt, WorkspaceOpt, app,
               check_executor, fail)


def _prepare(manifest: Optional[Path], workspace: Path, config: Optional[Path], executor: Optional[str], quiet: bool,
             stages: list, options: dict, address: Optional[str] = None, held: Optional[contextlib.ExitStack] = None,
             command: str = "") -> tuple[list[Source], Workspace, object]:
    """Validate everything (config, manifest, each stage's setup: models present) before writing anything."""
    from ..runner.pipeline import dump_config, load_config

    try:
        cfg = load_config(config)
        if executor is not None:
            cfg.executor.kind = executor
        if address is not None:
            cfg.executor.ray.address = address
        check_executor(cfg.executor.kind, "executor")
        if cfg.executor.kind == "ray":
            from ..runner.ray_executor import ray_module

            ray_module()
        if manifest is None:
            manifest = Path(workspace) / "manifest.csv"
            if not manifest.is_file():
                raise ManifestError(f"no --manifest given and {workspace} has no manifest.csv of an earlier run: "
                                    "give --manifest M")
        sources = load_manifest(manifest)
        for stage in stages:
            for opt in stage.options:
                if opt.apply is not None:
                    opt.apply(cfg, options[opt.name])
            stage.check(cfg)
    except (ConfigError, ManifestError) as e:
        fail(str(e))
    if quiet:
        cfg.executor.progress = False
    ws = Workspace(workspace)
    if held is not None:  # nothing is written before the lock is ours
        try:
            held.enter_context(ws.lock(command))
        except WorkspaceBusy as e:
            fail(str(e))
    ws.clean_temporaries()
    atomic_write_text(ws.config_path, dump_config(cfg))  # the resolved config, next to the outputs
    write_manifest(ws.manifest_path, sources)  # what inspect lists as pending
    return sources, ws, cfg


def _run_stages(names: list[str], manifest: Optional[Path], workspace: Path, config: Optional[Path], jobs: Optional[int],
                force: bool, executor: Optional[str], quiet: bool, address: Optional[str] = None,
                **options) -> None:
    with contextlib.ExitStack() as held:  # the workspace lock, from the config it writes to its last stage
        _stages_held(names, manifest, workspace, config, jobs, force, executor, quiet, address, options, held)


def _stages_held(names, manifest, workspace, config, jobs, force, executor, quiet, address, options, held) -> None:
    from ..runner.executor import run_stage
    from ..runner.pipeline import GRAPH
    from ..stages.base import StageContext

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
                        fail(str(e))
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
    shared = [("manifest", Optional[Path], ManifestOpt), ("workspace", Path, WorkspaceOpt), ("config", Optional[Path], ConfigOpt),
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
    from ..runner.pipeline import GRAPH

    for stage in GRAPH.stages:  # the pipeline's order in --help
        _stage_command(stage.name, [stage.name], stage.help, [stage])
    _stage_command("run", GRAPH.names, "Every stage, in order.", GRAPH.stages)


_register()
