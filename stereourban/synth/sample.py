"""The embedded sample set that ``make stages`` builds: a few synthetic VR180 videos with
ground truth, and ``manifests/sample.csv`` pointing at them. Rendered once: a video whose
ground truth records the same config is not rendered again."""

from __future__ import annotations

import os
import time
from pathlib import Path

from ..manifest import Source, write_manifest
from .video import RENDERER_VERSION, SynthConfig, config_from_rig, load_rig, render_video

# video_id -> config. Square eyes and YouTube's 16:9 layout (non-square eyes) are both here,
# with a standing clip the filter must drop and a mono upload probe must refuse.
SAMPLE: dict[str, SynthConfig] = {
    "walk-01": SynthConfig(preset="walk", seconds=12.0, seed=1),
    "crowd-01": SynthConfig(preset="crowd", seconds=12.0, seed=2, eye_width=960, eye_height=1080),
    "stand-01": SynthConfig(preset="stand", seconds=12.0, seed=3),
    "mono-01": SynthConfig(preset="walk", seconds=2.0, seed=4, eye_width=480, eye_height=480, layout="dup"),
}
CAPTIONS = {
    "walk-01": "Walking down Main Street and turning right at the crossing, VR180 3D",
    "crowd-01": "Busy afternoon walk through the shopping street, VR180",
    "stand-01": "Standing at the corner looking around, VR180",
    "mono-01": "Street walk (2D upload)",
}


def is_rendered(out_dir: Path, video_id: str, cfg: SynthConfig) -> bool:
    """The video and its ground truth exist and record this config and renderer."""
    mp4, gt = out_dir / f"{video_id}.{cfg.container}", out_dir / f"{video_id}.gt"
    return (mp4.is_file() and (gt / "rig.json").is_file() and config_from_rig(gt) == cfg
            and load_rig(gt).get("renderer") == RENDERER_VERSION)


def render_set(configs: dict[str, SynthConfig], captions: dict[str, str], out_dir: str | Path,
               manifest: str | Path, jobs: int = 2, progress: bool = True,
               rendered: dict[str, float] | None = None) -> list[Source]:
    """Render each config not rendered yet and write the manifest of them all (paths relative to it).
    ``rendered`` gets the seconds each render took (the cached ones are not in it)."""
    out_dir, manifest = Path(out_dir), Path(manifest)
    sources = []
    for vid, cfg in configs.items():
        if not is_rendered(out_dir, vid, cfg):
            t0 = time.perf_counter()
            render_video(cfg, out_dir, vid, jobs=jobs, progress=progress)
            if rendered is not None:
                rendered[vid] = round(time.perf_counter() - t0, 2)
        path = out_dir / f"{vid}.{cfg.container}"
        rel = os.path.relpath(path.resolve(), manifest.resolve().parent)
        sources.append(Source(video_id=vid, url=rel, title=f"Synthetic {cfg.preset} ({vid})", caption=captions[vid],
                              city="Synthville", license="CC-BY-4.0 (StereoUrban synthetic)",
                              baseline_m=cfg.baseline_m))
    write_manifest(manifest, sources)
    return sources


def build_sample(out_dir: str | Path, manifest: str | Path, jobs: int = 2, progress: bool = True) -> list[Source]:
    return render_set(SAMPLE, CAPTIONS, out_dir, manifest, jobs, progress)
