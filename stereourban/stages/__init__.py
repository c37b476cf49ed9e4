"""The pipeline's stages, in order. Each module owns one stage and exposes ``STAGE``."""

from __future__ import annotations

from ..executor import Stage


def all_stages() -> list[Stage]:
    from . import download, filter, odometry, probe, rectify, shard

    return [download.STAGE, probe.STAGE, rectify.STAGE, filter.STAGE, odometry.STAGE, shard.STAGE]


def get_stage(name: str) -> Stage:
    for s in all_stages():
        if s.name == name:
            return s
    raise KeyError(f"unknown stage {name!r}")
