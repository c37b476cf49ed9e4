"""Shared fixtures: small synthetic VR180 files rendered by the project itself (session-cached)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from stereourban.synth.video import SynthConfig, render_video

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO.parent / "shared" / "fixtures"
SPATIALMEDIA_MP4 = FIXTURES / "vr180_sbs_equi_spatialmedia.mp4"

os.environ.setdefault("TQDM_DISABLE", "1")


def small(**kw) -> SynthConfig:
    """A short, small render: enough for decoding, metadata and content checks."""
    base = dict(preset="walk", seconds=1.0, fps=10.0, eye_width=320, eye_height=320, seed=5, depth_every_s=0.5)
    base.update(kw)
    return SynthConfig(**base)


@pytest.fixture(scope="session")
def synth_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("synth")


@pytest.fixture(scope="session")
def render(synth_dir):
    """render(name, **config) -> mp4 path; each distinct name is rendered once per session."""
    cache: dict[str, Path] = {}

    def _render(name: str, **kw) -> Path:
        if name not in cache:
            cache[name] = render_video(small(**kw), synth_dir, name, jobs=1, progress=False)
        return cache[name]

    return _render
