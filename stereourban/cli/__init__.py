"""The ``stereourban`` command: a thin layer that parses options, calls the library and sets
the exit status (0: every item done or deliberately filtered; 1: some item failed, after all
others ran; 2: bad usage, config or manifest, before anything is written).

One vocabulary across the commands (``tests/test_cli.py`` walks every option): ``--out`` names
every folder or file a command writes, ``--workspace`` the workspace, ``--jobs`` every count of
parallel workers (processes, loader workers, Ray actors), ``--eye-size`` and ``--fov-deg`` the
synthetic eye, ``--device`` is ``auto`` (a GPU when there is one) unless a flag or the config
says otherwise, and a flag left out takes the config's value. The commands live by subject:
``stages.py`` (``run`` and one command per stage), ``data.py`` (inspect, report, export,
rehydrate), ``policy.py`` (train, evaluate, serve), ``sources.py`` (synth, sample, corpus,
discover).
"""

from __future__ import annotations

import sys

import typer

# each registers its commands on ``app``, in the order --help lists them
from . import stages  # noqa: F401, I001
from . import policy, data, sources  # noqa: F401, I001
from .common import app


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:
        typer.echo("interrupted: finished items are kept; re-run to continue", err=True)
        sys.exit(130)


__all__ = ["app", "main"]
