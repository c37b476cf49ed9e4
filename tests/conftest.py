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
            cfg = small(**kw)
            # the tests run one at a time: a render of more than ~10 960-px frames takes both cores
            # (the same frames, in order: the output does not depend on the worker count)
            big = cfg.n_frames * cfg.eye_width * cfg.eye_height > 10 * 960 * 960
            cache[name] = render_video(cfg, synth_dir, name, jobs=2 if big else 1, progress=False)
        return cache[name]

    return _render


@pytest.fixture(scope="session")
def built(tmp_path_factory, render):
    """Two videos served on 127.0.0.1, built through yt-dlp into a workspace (walk: train, walk2:
    test), and its annotations release (tests of the release, the exports and the report)."""
    import shutil

    from httpserver import MediaServer
    from stereourban.runner.executor import run_stage
    from stereourban.export.annotations import export_annotations
    from stereourban.manifest import Source
    from stereourban.runner.pipeline import dump_config
    from stereourban.stages import shard
    from test_odometry import pipeline
    from test_shard import shard_ctx

    mp4 = render("o-walk", preset="walk", eye_width=960, eye_height=960, seconds=6.0, gop_s=1.0)  # as test_shard
    root = tmp_path_factory.mktemp("release")
    www = root / "www"
    www.mkdir()
    for v in ("walk", "walk2"):
        shutil.copyfile(mp4, www / f"{v}.mp4")
    with MediaServer(www) as srv:
        ctx = shard_ctx(root / "ws")
        ctx.config.shard.splits, ctx.config.shard.test_videos = [1.0, 0.0, 0.0], ["walk2"]
        ctx.workspace.config_path.write_text(dump_config(ctx.config))  # what the CLI saves next to the outputs
        sources = [Source(v, f"{srv.url}/{v}.mp4", title=f"a walk ({v})", license="CC-BY-4.0") for v in ("walk", "walk2")]
        pipeline(ctx, sources)
        summary = run_stage(shard.STAGE, sources, ctx, progress=False)
        assert summary.done == 2, summary.failures
        rel = root / "rel"
        export_annotations(ctx.workspace, rel)
        yield {"root": root, "www": www, "srv": srv, "ctx": ctx, "ws": ctx.workspace, "rel": rel, "mp4": mp4}
