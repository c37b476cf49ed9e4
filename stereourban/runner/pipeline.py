"""The pipeline: the stage graph, declared once, and the config it implies.

Adding a stage is one module under ``stages/`` (a ``STAGE`` record, see ``stages/base.py``)
plus one line in ``GRAPH`` below: its command, its place in ``run``, its ``[<stage>]`` and
``[executor.ray.<stage>]`` config tables, its ``inspect`` column and downstream invalidation
all follow from it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .. import config
from ..config import ConfigError, dump_config
from ..stages import download, filter, odometry, probe, rectify, shard
from ..stages.graph import Graph

GRAPH = Graph([
    download.STAGE,  # manifest rows -> videos/<video_id>/source.media
    probe.STAGE,  # -> probe.json: layout, projection, FOV
    rectify.STAGE,  # -> clips/<clip_id>/: rectified pairs, calibration
    filter.STAGE,  # -> filter.json: kept walking spans
    odometry.STAGE,  # -> odometry/<clip_id>.tum
    shard.STAGE,  # -> samples/, shards/
])

# every stage's settings, one table each, and the executor's: see stages/graph.py
PipelineConfig, ExecutorConfig, RayConfig = GRAPH.config_classes(__name__)


def load_config(path: str | Path | None) -> Any:
    """Load a pipeline TOML (``pipelines/*.toml``); ``None`` gives the defaults."""
    return config.load_config(path, PipelineConfig)


__all__ = ["GRAPH", "ConfigError", "ExecutorConfig", "PipelineConfig", "RayConfig", "dump_config", "load_config"]
