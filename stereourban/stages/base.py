"""The stage protocol: what a stage declares, what one unit of its work is, and how a unit is run.

A leaf module: stages and runners import it, it imports neither. A stage is a ``Stage`` record
(its name, the upstream stage it reads, its outputs, its resources, its settings class) and a
plain function ``run(task, ctx) -> Outcome``. ``execute`` runs one task anywhere (in-process, a
pool worker, a Ray worker) and turns every exception into a recorded ``Result``; only the
driver writes the ledger and the outputs record.
"""

from __future__ import annotations

import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from ..config import validate
from ..ledger import DONE, FAILED, FILTERED, Entry
from ..manifest import Source
from ..workspace import Workspace, file_sha256


@dataclass
class RayResources:
    """What one task of a stage asks Ray for (``--executor ray``; ``[executor.ray.<stage>]``)."""

    num_cpus: float = 1.0  # CPUs one task holds
    num_gpus: float = 0.0  # GPUs one task holds (fractions share one)
    memory_gb: float = 0.0  # 0: no memory reservation
    max_retries: int = 1  # re-runs of a task whose worker died (an exception is never retried)


@dataclass(frozen=True)
class Task:
    """One unit of stage work. ``args`` holds small, picklable values only (paths, ids)."""

    item: str
    video_id: str
    kind: str = "video"  # 'video' or 'clip'
    args: dict[str, Any] = field(default_factory=dict)


@dataclass
class Outcome:
    """What a stage function returns for one task. ``outputs``: the files (or folders) it wrote,
    which decide later whether the task is complete; ``children``: per-clip outcomes (item,
    status, reason, figures) recorded as their own ledger rows."""

    status: str = DONE
    reason: str = ""
    figures: dict[str, Any] = field(default_factory=dict)
    children: list[tuple[str, str, str, dict[str, Any]]] = field(default_factory=list)
    outputs: list[Path] = field(default_factory=list)


class Filtered(Exception):
    """Raised by a stage to drop an item deliberately (refused input, filtered clip)."""

    def __init__(self, reason: str, figures: dict[str, Any] | None = None):
        super().__init__(reason)
        self.reason = reason
        self.figures = figures or {}


class ItemFailed(Exception):
    """Raised by a stage for an expected failure with a clear reason (no traceback needed)."""

    def __init__(self, reason: str, figures: dict[str, Any] | None = None):
        super().__init__(reason)
        self.reason = reason
        self.figures = figures or {}


@dataclass(frozen=True)
class StageContext:
    workspace: Workspace
    config: Any  # the pipeline config (pipeline.PipelineConfig): one table per stage
    force: bool = False


@dataclass(frozen=True)
class StageOption:
    """A command-line option of a stage's command (and of ``run``) beyond the shared ones.
    ``apply`` sets config from the value before anything runs; ``after`` runs once the stage has
    (also when items failed), with the workspace and the value."""

    name: str  # the flag, e.g. "--preview"
    help: str
    type: type = bool
    apply: Callable[[Any, Any], None] | None = None
    after: Callable[[Workspace, Any], None] | None = None


def _no_args(item: str, source: Source, ws: Workspace) -> dict[str, Any]:
    return {}


def source_args(item: str, source: Source, ws: Workspace) -> dict[str, Any]:
    """Task arguments of the stages that read the manifest row itself (download, rectify)."""
    return {"source": source.to_row()}


def outputs_complete(task: Task, ws: Workspace, entry: Entry, stage: str) -> bool:
    """A done task is complete when every file of its outputs record is still there, as written."""
    if entry.status != DONE:
        return True  # filtered: final until --force or an upstream redo
    return ws.outputs_intact(stage, task.item)


@dataclass(frozen=True)
class Stage:
    """A stage of the graph. ``upstream`` names the stage whose done items it takes (none for the
    first); ``kind`` the kind of item it runs on (``video``, or ``clip``: the upstream's clip rows).

    - ``run(task, ctx) -> Outcome``: one item's work (raise ``Filtered`` / ``ItemFailed``).
    - ``args(item, source, ws) -> dict``: the task's small arguments (default: none).
    - ``complete(task, ws, entry)``: whether a finished item's outputs still hold (default: its
      outputs record, see ``Workspace.outputs_intact``); a stage adds its own input checks.
    - ``settings``: its settings dataclass, nested into the pipeline config as ``[<name>]``.
    - ``environment(cfg)``: checks of the machine before any item (weights present, a detector
      available); ``check(cfg)`` runs it after the settings' declared rules.
    - ``model_backed(cfg)``: the stage loads a model (an actor pool under Ray: weights once a worker).
    - ``finalize(sources, ctx) -> str``: whole-dataset work after the items (also when all were
      skipped), e.g. packing shards; a line for the summary. ``ItemFailed`` counts as one failure.
    - ``summary(figures) -> list[str]``: the ``key=value`` words ``inspect`` shows for an item.
    - ``outputs``: what it writes, for people (the README's diagram: ``Graph.diagram()``).
    """

    name: str
    kind: str
    run: Callable[[Task, StageContext], Outcome]
    help: str = ""
    upstream: str | None = None
    outputs: str = ""
    args: Callable[[str, Source, Workspace], dict[str, Any]] = _no_args
    complete: Callable[[Task, Workspace, Entry], bool] | None = None
    settings: type | None = None
    resources: RayResources = field(default_factory=RayResources)
    environment: Callable[[Any], None] | None = None
    model_backed: Callable[[Any], bool] | None = None
    finalize: Callable[[list[Source], StageContext], str] | None = None
    summary: Callable[[dict[str, Any]], list[str]] | None = None
    options: tuple[StageOption, ...] = ()
    digest: bool = False  # record the sha256 of each output (for outputs that identify a dataset)

    def is_complete(self, task: Task, ws: Workspace, entry: Entry) -> bool:
        own = self.complete(task, ws, entry) if self.complete is not None else True
        return own and outputs_complete(task, ws, entry, self.name)

    def check(self, cfg: Any) -> None:
        """Before any item: the settings' declared rules (a config built in code skips the
        load-time checks), then the stage's environment checks. Raises ConfigError."""
        if self.settings is not None:
            validate(getattr(cfg, self.name), f"{self.name}.")
        if self.environment is not None:
            self.environment(cfg)


def show(keys: tuple[str, ...], figures: dict[str, Any]) -> list[str]:
    """``key=value`` words of the named figures that are present: ``summary=partial(show, keys)``
    (a Stage travels to worker processes: no lambdas in it)."""
    return [f"{k}={fmt(figures[k])}" for k in keys if k in figures]


def fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    if isinstance(v, int) and not isinstance(v, bool) and v > 10_000:
        return f"{v / 1e6:.1f}MB"
    return str(v)


@dataclass
class Result:
    """What ``execute`` hands back to the driver for one task."""

    task: Task
    outcome: Outcome
    started: float
    seconds: float
    trace: str = ""
    outputs: dict[str, dict[str, Any]] = field(default_factory=dict)  # path (workspace-relative) -> size [, sha256]


def died(task: Task, e: Exception) -> Result:
    """The outcome of a task whose worker process died under it (local pool or Ray)."""
    first = (str(e).splitlines() or [""])[0][:300]
    return Result(task, Outcome(FAILED, f"worker process died: {type(e).__name__}: {first}"), time.time(), 0.0)


def _describe_outputs(paths: list[Path], ws: Workspace, digest: bool) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for p in paths:
        files = sorted(f for f in Path(p).rglob("*") if f.is_file()) if Path(p).is_dir() else [Path(p)]
        for f in files:
            rec: dict[str, Any] = {"bytes": f.stat().st_size}
            if digest:
                rec["sha256"] = file_sha256(f)
            out[ws.relative(f)] = rec
    return out


def execute(stage: Stage, task: Task, ctx: StageContext) -> Result:
    """Run one task, turning every exception into a recorded outcome (worker side)."""
    t0 = time.time()
    trace = ""
    outputs: dict[str, dict[str, Any]] = {}
    try:
        outcome = stage.run(task, ctx)
        outputs = _describe_outputs(outcome.outputs, ctx.workspace, stage.digest)
        outcome.outputs = []  # described above; paths need not cross processes
    except Filtered as e:
        outcome = Outcome(FILTERED, e.reason, e.figures)
    except ItemFailed as e:
        outcome = Outcome(FAILED, e.reason, e.figures)
    except Exception as e:  # noqa: BLE001 - isolate the item, keep the reason and traceback
        outcome = Outcome(FAILED, f"{type(e).__name__}: {e}")
        trace = traceback.format_exc()
    return Result(task, outcome, t0, time.time() - t0, trace, outputs)
