"""The stage graph: stages in order, each reading its upstream's done items.

Everything that depends on which stages exist derives from one ``Graph``: the order of
``run``, the CLI's stage commands, the pipeline config (one table per stage's settings, one
``[executor.ray.<stage>]`` table per stage), ``inspect``'s columns and downstream
invalidation (redoing an item forgets the outcomes of every stage after it).
"""

from __future__ import annotations

import dataclasses
from dataclasses import field, make_dataclass

from ..config import setting
from .base import RayResources, Stage

EXECUTORS = ("local", "ray")


class Graph:
    def __init__(self, stages: list[Stage]):
        names = [s.name for s in stages]
        if len(set(names)) != len(names):
            raise ValueError(f"stage names repeat: {names}")
        for i, s in enumerate(stages):
            if i and s.upstream not in names[:i]:
                raise ValueError(f"stage {s.name!r} reads {s.upstream!r}, which is not an earlier stage")
            if not i and s.upstream is not None:
                raise ValueError(f"the first stage {s.name!r} cannot have an upstream ({s.upstream!r})")
        self.stages = list(stages)

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.stages]

    def get(self, name: str) -> Stage:
        for s in self.stages:
            if s.name == name:
                return s
        raise KeyError(f"unknown stage {name!r}")

    def downstream(self, name: str) -> list[str]:
        """Every stage that reads ``name``'s outputs, directly or through another."""
        later, frontier = [], {name}
        for s in self.stages:
            if s.upstream in frontier:
                later.append(s.name)
                frontier.add(s.name)
        return later

    def config_classes(self, module: str) -> tuple[type, type, type]:
        """The pipeline config dataclass: ``name``, ``executor`` (with a Ray table per stage) and one
        table per stage with settings; with its executor and Ray tables' classes. ``module`` must
        publish all three under their names (workers unpickle configs by name)."""
        ray_cls = make_dataclass("RayConfig", [
            ("address", str, field(default="", metadata={"doc": '"" starts a local Ray; "auto" joins a cluster; "ray://host:10001"'})),
            ("actors", int, setting(2, at_least=1, doc="actor pool of the model-backed stages: weights loaded once an actor")),
            ("default", RayResources, field(default_factory=RayResources)),  # stages without a table
            *[(s.name, RayResources, field(default_factory=_copy(s.resources))) for s in self.stages]])
        ray_cls.__doc__ = "The Ray executor: cluster address, actor pool size, and per-stage task resources."
        executor_cls = make_dataclass("ExecutorConfig", [
            ("jobs", int, setting(1, at_least=1, doc="worker processes of the local executor; 1 runs in-process (--jobs)")),
            ("progress", bool, field(default=True, metadata={"doc": "progress bars on stderr (--quiet turns them off)"})),
            ("kind", str, setting("local", choices=EXECUTORS, what="executor", doc="local or ray (--executor)")),
            ("ray", ray_cls, field(default_factory=ray_cls))])
        executor_cls.__doc__ = "How per-item stage work is run."
        cls = make_dataclass("PipelineConfig", [
            ("name", str, field(default="default", metadata={"doc": "informational (shown by inspect)"})),
            ("executor", executor_cls, field(default_factory=executor_cls)),
            *[(s.name, s.settings, field(default_factory=s.settings)) for s in self.stages if s.settings]])
        cls.__doc__ = "Every stage's settings, one table per stage, and the executor's."
        for c in (ray_cls, executor_cls, cls):
            c.__module__ = module
        return cls, executor_cls, ray_cls

    def diagram(self) -> str:
        """The graph as text (docs/architecture.md shows it; a test keeps the two equal)."""
        return "\n".join(f"{s.upstream or 'manifest':>8} ─► {s.name:<8} [{s.kind:<5}] ─► {s.outputs}"
                         for s in self.stages)


def _copy(r: RayResources):
    return lambda: dataclasses.replace(r)
