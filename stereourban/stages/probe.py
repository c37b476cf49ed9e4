"""Stage 2, probe: decide each downloaded file's VR180 layout, projection and field of view.

Writes ``W/videos/<video_id>/probe.json``: container, codec, bit depth, layout and stereo mode,
projection (equirect with its bounds, fisheye with its FOV, or a mesh: its kind, coverage and
digest), the eyes' places in the frame, and the content evidence. Refused input (mono, flat,
unsupported or malformed projection, eyes that contradict it, audio-only) is recorded as
``filtered`` with the reason; unreadable files (empty, truncated,
corrupt) as ``failed``. Neither goes on to later stages.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any

from ..config import setting
from ..manifest import Source
from ..video.probe import Broken, Refused, probe, summarise
from ..workspace import Workspace, atomic_write_json
from .base import Filtered, ItemFailed, Outcome, Stage, StageContext, Task, show


@dataclass
class ProbeConfig:
    """Layout detection and the stereo content check (video/probe.py)."""

    check_frames: int = setting(4, at_least=1)  # frames sampled across the file for the content check
    min_eye_px: int = setting(256, at_least=16)  # smaller eyes are refused
    mono_max_parallax: float = 1.2  # |L-R| relative to the image's 1-px texture; below: one picture twice
    min_match_ratio: float = setting(0.15, at_least=0, at_most=1)  # left features matched in the right half with a stereo-like shift


def _args(item: str, source: Source, ws: Workspace) -> dict[str, Any]:
    return {"layout": source.layout or "", "projection": source.projection or "", "fov_deg": source.fov_deg}


def run(task: Task, ctx: StageContext) -> Outcome:
    cfg = ctx.config.probe
    path = ctx.workspace.media_path(task.video_id)
    try:
        result = probe(path, task.args.get("layout") or None, cfg.check_frames, cfg.min_eye_px,
                       cfg.mono_max_parallax, cfg.min_match_ratio, task.args.get("projection") or None,
                       task.args.get("fov_deg"))
    except Refused as e:
        raise Filtered(f"refused: {e}") from None
    except Broken as e:
        raise ItemFailed(f"{path}: {e}") from None
    out = ctx.workspace.probe_path(task.video_id)
    atomic_write_json(out, result.to_dict())
    return Outcome(figures=summarise(result), outputs=[out])


STAGE = Stage("probe", "video", run, upstream="download", outputs="videos/<video_id>/probe.json",
              help="Read each file's VR180 layout and projection from its metadata, and check the content agrees.",
              args=_args, settings=ProbeConfig,
              summary=partial(show, ("layout", "projection", "eye", "fov_deg", "fps", "duration_s", "codec", "bit_depth",
                                     "stereo_match_ratio")))
