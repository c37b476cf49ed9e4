"""Run one stage over many items: skip finished work, isolate failures, record the ledger.

``run_stage`` decides which tasks still need doing and hands them to a runner; every runner
(in-process, a local process pool, Ray in ``ray_executor.py``) has the same signature
``runner(stage, todo, ctx, record, jobs)`` and is picked from ``RUNNERS``. Results come back to
this (the driver) process, which alone writes each item's outputs record and ledger row. One
item's exception never stops the others; a worker process that dies is recorded against its item.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import sys
from dataclasses import dataclass, field
from typing import Callable, Sequence

from tqdm import tqdm

from ..ledger import DONE, FILTERED, FINAL, Ledger
from ..manifest import Source
from ..stages.base import ItemFailed, Result, Stage, StageContext, Task, died, execute
from ..workspace import atomic_write_text

Record = Callable[[Result], None]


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


def run_in_process(stage: Stage, todo: list[Task], ctx: StageContext, record: Record, jobs: int = 1) -> None:
    for task in todo:
        record(execute(stage, task, ctx))


def run_in_pool(stage: Stage, todo: list[Task], ctx: StageContext, record: Record, jobs: int = 1) -> None:
    """``jobs`` spawned worker processes (spawn, not fork: workers may load torch/OpenCV thread pools)."""
    if jobs <= 1 or len(todo) <= 1:
        run_in_process(stage, todo, ctx, record)
        return
    ctx_mp = mp.get_context("spawn")
    suspects: list[Task] = []
    with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx_mp) as pool:
        futures = {pool.submit(execute, stage, t, ctx): t for t in todo}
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
                res = solo.submit(execute, stage, task, ctx).result()
            except Exception as e:  # it dies on its own too: the culprit
                res = died(task, e)
        record(res)


def run_on_ray(stage: Stage, todo: list[Task], ctx: StageContext, record: Record, jobs: int = 1) -> None:
    from .ray_executor import run_on_ray as ray_runner  # Ray is optional: imported only when asked for

    ray_runner(stage, todo, ctx, record, jobs)


RUNNERS: dict[str, Callable[[Stage, list[Task], StageContext, Record, int], None]] = {
    "local": run_in_pool, "ray": run_on_ray}


def ready_tasks(stage: Stage, sources: list[Source], ctx: StageContext, ledger: Ledger) -> list[Task]:
    """The stage's tasks: every manifest row for the first stage, else the upstream's done items
    of this stage's kind (videos, or the clips a video stage made), for videos in the manifest."""
    by_video = {s.video_id: s for s in sources}
    if stage.upstream is None:
        items = [(s.video_id, s) for s in sources]
    else:
        items = [(e.item, by_video[e.video_id]) for e in ledger.entries(stage.upstream)
                 if e.kind == stage.kind and e.status == DONE and e.video_id in by_video]
    return [Task(item, src.video_id, stage.kind, stage.args(item, src, ctx.workspace)) for item, src in items]


def run_stage(stage: Stage, sources: list[Source], ctx: StageContext, *, later: Sequence[str] = (), jobs: int = 1,
              progress: bool = True, executor: str = "local") -> StageSummary:
    """Run ``stage`` over every task that is not finished yet (all of them with ``ctx.force``) on
    the runner ``executor`` names; the ledger is written here, by the driver, either way.
    ``later``: the stages downstream of this one (``Graph.downstream``): redoing an item forgets
    their outcomes for it, so they run again too."""
    ws = ctx.workspace
    summary = StageSummary(stage.name)
    with ws.lock(f"stage {stage.name}"), Ledger(ws.ledger_path) as ledger:
        todo = []
        for task in ready_tasks(stage, sources, ctx, ledger):
            entry = ledger.get(stage.name, task.item)
            if not ctx.force and entry and entry.status in FINAL and stage.is_complete(task, ws, entry):
                summary.skipped += 1
            else:
                todo.append(task)
        bar = tqdm(total=len(todo), desc=stage.name, unit=stage.kind, disable=not progress or not todo,
                   file=sys.stderr, dynamic_ncols=True)

        def record(res: Result) -> None:
            o, t = res.outcome, res.task
            if t.kind == "clip":
                ledger.forget_downstream(list(later), item=t.item)
            else:
                ledger.forget_downstream(list(later), video_id=t.video_id)
            if o.status == DONE:  # the outputs record first: a done row always has one
                ws.write_outputs(stage.name, t.item, res.outputs)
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

        if todo:
            if executor not in RUNNERS:
                raise ValueError(f"unknown executor {executor!r} (choose from {', '.join(RUNNERS)})")
            RUNNERS[executor](stage, todo, ctx, record, jobs)
        bar.close()
    if stage.finalize is not None:
        try:
            summary.note = stage.finalize(sources, ctx)
        except ItemFailed as e:
            summary.failed += 1
            summary.failures.append((f"{stage.name} (all items)", e.reason))
    return summary
