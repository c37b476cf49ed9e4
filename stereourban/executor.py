"""Run one stage over many items: skip finished work, isolate failures, record the ledger.

A stage is a plain function ``run(task, ctx) -> Outcome`` (see ``stages/``). The executor
decides which tasks still need doing, runs them in-process (``jobs=1``) or in a process pool,
and writes each result to the ledger from this (the driver) process only. One item's
exception never stops the others; a worker process that dies is recorded against its item.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import sys
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Callable

from tqdm import tqdm

from .config import PipelineConfig
from .ledger import DONE, FAILED, FILTERED, FINAL, Entry, Ledger
from .manifest import Source
from .workspace import Workspace, atomic_write_text


@dataclass(frozen=True)
class Task:
    """One unit of stage work. ``args`` holds small, picklable values only (paths, ids)."""

    item: str
    video_id: str
    kind: str = "video"  # 'video' or 'clip'
    args: dict[str, Any] = field(default_factory=dict)


@dataclass
class Outcome:
    """What a stage function returns for one task. ``children`` are per-clip outcomes
    (item, status, reason, figures) recorded as their own ledger rows."""

    status: str = DONE
    reason: str = ""
    figures: dict[str, Any] = field(default_factory=dict)
    children: list[tuple[str, str, str, dict[str, Any]]] = field(default_factory=list)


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
    config: PipelineConfig
    force: bool = False


@dataclass(frozen=True)
class Stage:
    """A stage: which tasks it has, how to run one, and whether a task's outputs exist."""

    name: str
    kind: str  # kind of item: 'video' or 'clip'
    tasks: Callable[[list[Source], Workspace, Ledger], list[Task]]
    run: Callable[[Task, StageContext], Outcome]
    complete: Callable[[Task, Workspace, Entry], bool]
    help: str = ""
    check: Callable[[PipelineConfig], None] | None = None  # before any item: raise ConfigError on a bad setup
    # the stage loads a model (an actor pool under Ray: weights once per worker), given the config
    model_backed: Callable[[PipelineConfig], bool] | None = None
    # after the items (also when all were skipped): whole-dataset work, e.g. packing shards.
    # Returns a line for the summary; raising ItemFailed counts as one failure.
    finalize: Callable[[list[Source], "StageContext"], str] | None = None


@dataclass
class StageSummary:
    stage: str
    done: int = 0
    filtered: int = 0
    failed: int = 0
    skipped: int = 0
    failures: list[tuple[str, str]] = field(default_factory=list)
    note: str = ""

    @property
    def ok(self) -> bool:
        return self.failed == 0

    def line(self) -> str:
        return (f"{self.stage}: {self.done} done, {self.filtered} filtered, {self.failed} failed, "
                f"{self.skipped} skipped (already finished)" + (f"; {self.note}" if self.note else ""))


@dataclass
class _Result:
    task: Task
    outcome: Outcome
    started: float
    seconds: float
    trace: str = ""


def _died(task: Task, e: Exception) -> _Result:
    """The outcome of a task whose worker process died under it (local pool or Ray)."""
    first = (str(e).splitlines() or [""])[0][:300]
    return _Result(task, Outcome(FAILED, f"worker process died: {type(e).__name__}: {first}"), time.time(), 0.0)


def _execute(stage: Stage, task: Task, ctx: StageContext) -> _Result:
    """Run one task, turning every exception into a recorded outcome (worker side)."""
    t0 = time.time()
    trace = ""
    try:
        outcome = stage.run(task, ctx)
    except Filtered as e:
        outcome = Outcome(FILTERED, e.reason, e.figures)
    except ItemFailed as e:
        outcome = Outcome(FAILED, e.reason, e.figures)
    except Exception as e:  # noqa: BLE001 - isolate the item, keep the reason and traceback
        outcome = Outcome(FAILED, f"{type(e).__name__}: {e}")
        trace = traceback.format_exc()
    return _Result(task, outcome, t0, time.time() - t0, trace)


def _downstream(stage: Stage) -> list[str]:
    from .stages import all_stages

    names = [s.name for s in all_stages()]
    return names[names.index(stage.name) + 1:] if stage.name in names else []


def _run_pool(stage: Stage, todo: list[Task], ctx: StageContext, jobs: int, record: Callable[[_Result], None]) -> None:
    # spawn, not fork: workers may load torch/OpenCV thread pools
    ctx_mp = mp.get_context("spawn")
    suspects: list[Task] = []
    with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx_mp) as pool:
        futures = {pool.submit(_execute, stage, t, ctx): t for t in todo}
        for fut in cf.as_completed(futures):
            try:
                record(fut.result())
            except Exception:  # a worker died; the pool fails every task still in it
                suspects.append(futures[fut])
    # a dead worker takes the whole pool down: rerun each task it caught alone, so that
    # only the one that really kills its process is recorded as failed
    for task in suspects:
        with cf.ProcessPoolExecutor(max_workers=1, mp_context=ctx_mp) as solo:
            try:
                res = solo.submit(_execute, stage, task, ctx).result()
            except Exception as e:  # it dies on its own too: the culprit
                res = _died(task, e)
        record(res)


def run_stage(stage: Stage, sources: list[Source], ctx: StageContext, *, jobs: int = 1,
              progress: bool = True, executor: str = "local") -> StageSummary:
    """Run ``stage`` over every task that is not finished yet (all of them with ``ctx.force``),
    in-process, in a local process pool (``jobs``) or on Ray (``executor="ray"``); the ledger
    is written here, by the driver, either way. Redoing an item invalidates its later stages'
    outcomes, so they run again too."""
    ws = ctx.workspace
    later = _downstream(stage)
    summary = StageSummary(stage.name)
    with Ledger(ws.ledger_path) as ledger:
        todo = []
        for task in stage.tasks(sources, ws, ledger):
            entry = ledger.get(stage.name, task.item)
            if not ctx.force and entry and entry.status in FINAL and stage.complete(task, ws, entry):
                summary.skipped += 1
            else:
                todo.append(task)
        bar = tqdm(total=len(todo), desc=stage.name, unit=stage.kind, disable=not progress or not todo,
                   file=sys.stderr, dynamic_ncols=True)

        def record(res: _Result) -> None:
            o, t = res.outcome, res.task
            if t.kind == "clip":
                ledger.forget_downstream(later, item=t.item)
            else:
                ledger.forget_downstream(later, video_id=t.video_id)
            ledger.record(stage.name, t.item, t.video_id, t.kind, o.status, o.reason, o.figures,
                          res.started, res.seconds)
            for item, status, reason, figures in o.children:
                ledger.record(stage.name, item, t.video_id, "clip", status, reason, figures, res.started, 0.0)
            if res.trace:
                atomic_write_text(ws.log_path(stage.name, t.item), res.trace)
            if o.status == DONE:
                summary.done += 1
            elif o.status == FILTERED:
                summary.filtered += 1
            else:
                summary.failed += 1
                summary.failures.append((t.item, o.reason))
            bar.update(1)
            bar.set_postfix(done=summary.done, filtered=summary.filtered, failed=summary.failed, refresh=False)

        if executor == "ray" and todo:
            from .ray_executor import run_on_ray

            run_on_ray(stage, todo, ctx, record)
        elif jobs <= 1 or len(todo) <= 1:
            for task in todo:
                record(_execute(stage, task, ctx))
        else:
            _run_pool(stage, todo, ctx, jobs, record)
        bar.close()
    if stage.finalize is not None:
        try:
            summary.note = stage.finalize(sources, ctx)
        except ItemFailed as e:
            summary.failed += 1
            summary.failures.append((f"{stage.name} (all items)", e.reason))
    return summary
