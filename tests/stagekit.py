"""A tiny stage for executor tests; module-level so spawned workers can import it."""

from __future__ import annotations

import os
import time

from stereourban.stages.base import Filtered, ItemFailed, Outcome, Stage
from stereourban.workspace import atomic_path


def out_path(ws, item):
    return ws.root / "out" / f"{item}.txt"


def args(item, source, ws):
    return {"mode": source.title or "ok"}


def run(task, ctx):
    mode = task.args["mode"]
    if mode == "fail":
        raise ItemFailed("told to fail")
    if mode == "crash":
        raise ZeroDivisionError("boom")
    if mode == "filter":
        raise Filtered("not walking", {"score": 0.1})
    if mode == "die":
        os._exit(3)  # the worker process dies without a word
    if mode == "slow":
        with atomic_path(out_path(ctx.workspace, task.item)) as tmp, open(tmp, "wb") as f:
            for _ in range(400):
                f.write(b"x" * 100_000)
                f.flush()
                time.sleep(0.01)
        return Outcome(figures={"bytes": 40_000_000}, outputs=[out_path(ctx.workspace, task.item)])
    p = out_path(ctx.workspace, task.item)
    with atomic_path(p) as tmp:
        tmp.write_text(f"{task.item} {time.time()}")
    return Outcome(figures={"n": 1}, children=[(f"{task.item}-c000", "done", "", {"k": 2})], outputs=[p])


STAGE = Stage("echo", "video", run, help="test stage", args=args)
