"""Shared fixtures: small synthetic VR180 files rendered by the project itself (session-cached)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from stereourban.synth.video import SynthConfig, render_video

REPO = Path(__file__).resolve().parents[1]


def _fixtures() -> Path:
    """The project's shared real-file fixtures: $STEREOURBAN_FIXTURES, ../shared/fixtures beside the
    checkout (as CI lays it out), or the workplace's copy."""
    for cand in (os.environ.get("STEREOURBAN_FIXTURES"), REPO.parent / "shared" / "fixtures", "/work/shared/fixtures"):
        if cand and (Path(cand) / "vr180_sbs_equi_spatialmedia.mp4").is_file():
            return Path(cand)
    return REPO.parent / "shared" / "fixtures"


FIXTURES = _fixtures()
SPATIALMEDIA_MP4 = FIXTURES / "vr180_sbs_equi_spatialmedia.mp4"


@pytest.fixture
def spatialmedia_mp4() -> Path:
    if not SPATIALMEDIA_MP4.is_file():
        pytest.skip(f"shared fixture not found ({SPATIALMEDIA_MP4}); set STEREOURBAN_FIXTURES")
    return SPATIALMEDIA_MP4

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
