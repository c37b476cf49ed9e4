"""Where videos come from: ``synth`` (one synthetic walk with ground truth), ``sample``,
``corpus``, ``discover`` (a manifest from a YouTube search), and ``version``."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .. import __version__
from ..config import ConfigError
from ..manifest import ManifestError
from .common import QuietOpt, app, fail


def _eye_size(text: str) -> tuple[int, int]:
    try:
        if "x" in text:
            w, h = (int(v) for v in text.lower().split("x"))
        else:
            w = h = int(text)
    except ValueError:
        fail(f"--eye-size must be N or WxH, got {text!r}")
    return w, h


@app.command("synth")
def synth_cmd(out_dir: Optional[Path] = typer.Argument(None, help="Folder for NAME.mp4 and NAME.gt/ (or --out)"),
              out: Optional[Path] = typer.Option(None, "--out", help="Folder for NAME.mp4 and NAME.gt/"),
              preset: str = typer.Option("walk", help="walk, crowd, stand or straight"),
              name: Optional[str] = typer.Option(None, help="File name (default: the preset)"),
              seconds: float = typer.Option(10.0), fps: float = typer.Option(30.0),
              eye_size: str = typer.Option("960", "--eye-size", help="Per-eye size: N (square) or WxH, e.g. "
                                           "960x1080 for 16:9"),
              seed: int = typer.Option(0), layout: str = typer.Option("sbs", help="sbs, rl, tb, mono, dup"),
              baseline: float = typer.Option(0.063, help="Stereo baseline, metres"),
              misalignment: str = typer.Option("0.25,-0.35,0.2", help="Right-eye rotation X,Y,Z in degrees"),
              pedestrians: int = typer.Option(-1, help="-1: the preset's number"),
              projection: str = typer.Option("equirect", help="equirect (half-equirect eyes) or fisheye (equidistant)"),
              fov: float = typer.Option(190.0, "--fov-deg", "--fov", help="Fisheye field of view, degrees (the "
                                        "manifest's fov_deg)"),
              meta: str = typer.Option("equi", help="Spherical metadata: equi, mesh (equirect lattice or fisheye "
                                       "mesh), none"),
              container: str = typer.Option("mp4", help="mp4, or webm (VP9/AV1 with Matroska StereoMode + Projection)"),
              codec: str = typer.Option("h264", help="h264, hevc, av1, vp9"),
              pix_fmt: str = typer.Option("yuv420p", "--pix-fmt", help="yuv420p or yuv420p10le"),
              rolling_shutter_ms: float = typer.Option(0.0, "--rolling-shutter-ms",
                                                       help="Sensor readout, ms: row v exposed at t + (v/H - 1/2) R"),
              exposure_ms: float = typer.Option(0.0, "--exposure-ms", help="Exposure, ms: motion blur from "
                                                "sub-frame renders"),
              exposure_steps: int = typer.Option(0, "--exposure-steps", help="Auto-exposure gain steps over the walk"),
              white_balance_steps: int = typer.Option(0, "--white-balance-steps", help="White-balance steps"),
              eye_colour: str = typer.Option("1,1,1", "--eye-colour", help="The right eye's fixed R,G,B gain"),
              stream_mbps: float = typer.Option(0.0, "--stream-mbps", help="Re-encode as streamed: Mb/s at "
                                                "3840x2160 30 fps, scaled to this size (YouTube 4K: 12-20)"),
              stream_codec: str = typer.Option("vp9", "--stream-codec", help="vp9 or av1"),
              pixel_samples: int = typer.Option(1, "--pixel-samples", help="Rays per pixel side, averaged over "
                                                "the pixel (a sensor's area; n x n the render time)"),
              jobs: int = typer.Option(2, "--jobs", "-j"), quiet: bool = QuietOpt) -> None:
    """Render a synthetic VR180 walking video with exact ground truth (and, on request, a real
    camera's nuisances: rolling shutter, blur, exposure and colour steps, a streaming re-encode)."""
    from ..synth.video import SynthConfig, render_video

    if (out_dir is None) == (out is None):
        fail("give the output folder once: --out DIR (or OUT_DIR)")
    w, h = _eye_size(eye_size)
    try:
        mis = [float(v) for v in misalignment.split(",")]
    except ValueError:
        fail(f"--misalignment must be three comma-separated degrees, got {misalignment!r}")
    try:
        colour = [float(v) for v in eye_colour.split(",")]
    except ValueError:
        fail(f"--eye-colour must be three comma-separated gains, got {eye_colour!r}")
    cfg = SynthConfig(preset=preset, seconds=seconds, fps=fps, eye_width=w, eye_height=h, seed=seed, layout=layout,
                      baseline_m=baseline, misalignment_deg=mis, pedestrians=pedestrians, projection=projection,
                      fov_deg=fov, meta=meta, container=container, codec=codec, pix_fmt=pix_fmt,
                      rolling_shutter_ms=rolling_shutter_ms, exposure_ms=exposure_ms, exposure_steps=exposure_steps,
                      white_balance_steps=white_balance_steps, eye_colour=colour, stream_mbps_4k=stream_mbps,
                      stream_codec=stream_codec, pixel_samples=pixel_samples)
    try:
        cfg.validate()
    except ConfigError as e:
        fail(str(e))
    path = render_video(cfg, out or out_dir, name or preset, jobs=jobs, progress=not quiet)
    typer.echo(str(path))


@app.command("sample")
def sample_cmd(out: Path = typer.Option(Path("data/sample-source"), help="Folder for the rendered videos"),
               manifest: Path = typer.Option(Path("manifests/sample.csv"), help="Manifest to write"),
               jobs: int = typer.Option(2, "--jobs", "-j"), quiet: bool = QuietOpt) -> None:
    """Render the embedded sample set once (cached) and write its manifest."""
    from ..synth.sample import build_sample

    sources = build_sample(out, manifest, jobs=jobs, progress=not quiet)
    typer.echo(f"{len(sources)} sample videos in {out}; manifest {manifest}")


@app.command("corpus")
def corpus_cmd(out: Path = typer.Option(Path("data/corpus-source"), help="Folder for the rendered walks"),
               manifest: Path = typer.Option(Path("manifests/corpus.csv"), help="Manifest to write"),
               config: Path = typer.Option(Path("pipelines/corpus.toml"), "--config", "-c",
                                           help="The corpus's pipeline config: its [shard] val_videos and "
                                           "test_videos are the corpus's split"),
               videos: int = typer.Option(18, "--videos", help="Walks (the config names which are val and test)"),
               seconds: float = typer.Option(50.0, "--seconds"), fps: float = typer.Option(10.0, "--fps"),
               eye_size: int = typer.Option(480, "--eye-size", "--eye", help="Square eye size, px"),
               seed: int = typer.Option(0, "--seed"),
               jobs: int = typer.Option(2, "--jobs", "-j"), quiet: bool = QuietOpt) -> None:
    """Render the synthetic training corpus once (cached) and write its manifest."""
    from ..runner.pipeline import load_config
    from ..synth.corpus import CorpusConfig, build_corpus

    if not config.is_file():
        fail(f"{config}: no such pipeline config (the corpus's split is its [shard] val_videos and test_videos)")
    try:
        sh = load_config(config).shard
        cc = CorpusConfig(videos=videos, seconds=seconds, fps=fps, eye=eye_size, seed=seed).with_split(
            sh.val_videos, sh.test_videos)
    except ConfigError as e:
        fail(str(e))
    except ValueError as e:
        fail(f"{config}: {e}: change --videos or the config so they agree")
    sources = build_corpus(out, manifest, cc, jobs=jobs, progress=not quiet)
    typer.echo(f"{len(sources)} corpus walks in {out}; manifest {manifest}")


@app.command("discover")
def discover_cmd(query: str = typer.Argument(..., help="Search words, e.g. 'VR180 walking tour Tokyo'"),
                 max_results: int = typer.Option(20, "--max", help="Search hits to examine"),
                 out: Path = typer.Option(..., "--out", help="Manifest to write or merge into")) -> None:
    """Build (or extend) a manifest from a YouTube search, keeping VR180-looking videos."""
    from ..discover import discover

    try:
        kept, skipped = discover(query, max_results, out)
    except ManifestError as e:
        fail(str(e))
    for vid, why in skipped:
        typer.echo(f"skipped {vid}: {why}", err=True)
    typer.echo(f"{len(kept)} new VR180 video(s) added to {out}")


@app.command("version")
def version_cmd() -> None:
    """Print the version."""
    typer.echo(__version__)
