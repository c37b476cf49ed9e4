"""Run a stage's tasks on Ray (`--executor ray`): the same stage functions as the local
executor, the same outcomes, the same ledger, written by the driver only.

Each task is a Ray task with the stage's declared resources (``executor.ray.<stage>``:
CPUs, GPUs, memory, retries of a task whose worker died). Model-backed stages (the filter
with the Qwen2-VL scorer) run on a pool of ``executor.ray.actors`` actors instead, so each
worker loads the weights once and keeps them for every clip it scores. Only paths and small
records cross the object store: a task gets its item id and the workspace path and reads
and writes its files itself, so the workspace must be on storage every worker sees (a
shared filesystem; see docs/cluster.md). Ray is an optional extra
(`pip install stereourban[ray]`): nothing imports it unless this executor is asked for.
"""

from __future__ import annotations

import os
from typing import Callable

from ..config import ConfigError
from ..stages.base import Result, Stage, StageContext, Task, died, execute

_ENV = {"TQDM_DISABLE": "1"}  # per-item bars of workers would interleave with the driver's


def ray_module():
    """The ``ray`` package, or a ConfigError saying how to install it."""
    try:
        import ray
    except ImportError:
        raise ConfigError("--executor ray needs Ray: pip install 'stereourban[ray]'") from None
    return ray


def connect(address: str = "") -> None:
    """Join (or start) the Ray cluster once per driver process."""
    ray = ray_module()
    if ray.is_initialized():
        return
    addr = address or os.environ.get("RAY_ADDRESS") or None
    ray.init(address=addr, runtime_env={"env_vars": _ENV}, log_to_driver=False, include_dashboard=False)


def _options(stage: Stage, ctx: StageContext) -> dict:
    # the stage's table of [executor.ray] (the graph gives every stage one), else the default table
    res = getattr(ctx.config.executor.ray, stage.name, None) or ctx.config.executor.ray.default
    opts = {"num_cpus": res.num_cpus, "num_gpus": res.num_gpus, "max_retries": res.max_retries}
    if res.memory_gb > 0:
        opts["memory"] = int(res.memory_gb * 2**30)
    return opts


def run_on_ray(stage: Stage, todo: list[Task], ctx: StageContext, record: Callable[[Result], None],
               jobs: int = 1) -> None:
    """The Ray runner (``executor.RUNNERS["ray"]``); ``jobs`` is unused: Ray schedules by resources."""
    ray = ray_module()
    connect(ctx.config.executor.ray.address)
    opts = _options(stage, ctx)
    if stage.model_backed is not None and stage.model_backed(ctx.config):
        _run_actors(ray, stage, todo, ctx, record, opts)
        return
    remote = ray.remote(execute).options(**opts)
    pending = {remote.remote(stage, t, ctx): t for t in todo}
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            task = pending.pop(ref)
            try:
                res = ray.get(ref)
            except Exception as e:  # noqa: BLE001 - the worker died (crash, OOM kill) after its retries
                res = died(task, e)
            record(res)


class _Worker:
    """One model-holding worker: runs the stage on the tasks it is given, in its own process."""

    def __init__(self, stage: Stage, ctx: StageContext):
        self.stage, self.ctx = stage, ctx

    def run(self, task: Task) -> Result:
        return execute(self.stage, task, self.ctx)


def _run_actors(ray, stage: Stage, todo: list[Task], ctx: StageContext, record: Callable[[Result], None],
                opts: dict) -> None:
    n = max(1, min(ctx.config.executor.ray.actors, len(todo)))
    actor_opts = {k: v for k, v in opts.items() if k in ("num_cpus", "num_gpus", "memory")}
    Actor = ray.remote(_Worker).options(max_restarts=1, max_task_retries=opts.get("max_retries", 1), **actor_opts)
    actors = [Actor.remote(stage, ctx) for _ in range(n)]
    queue = list(todo)
    busy = {}
    for a in actors:
        if queue:
            t = queue.pop(0)
            busy[a.run.remote(t)] = (a, t)
    while busy:
        ready, _ = ray.wait(list(busy), num_returns=1)
        for ref in ready:
            actor, task = busy.pop(ref)
            try:
                res = ray.get(ref)
            except Exception as e:  # noqa: BLE001
                res = died(task, e)
            record(res)
            if queue:
                t = queue.pop(0)
                busy[actor.run.remote(t)] = (actor, t)
    for a in actors:
        ray.kill(a)

