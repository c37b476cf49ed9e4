"""Stage 2, probe: decide each downloaded file's VR180 layout, projection and field of view.

Writes ``W/videos/<video_id>/probe.json``. Refused input (mono, flat, unsupported projection,
audio-only) is recorded as ``filtered`` with the reason; unreadable files (empty, truncated,
corrupt) as ``failed``. Neither goes on to later stages.
"""

from __future__ import annotations

from ..executor import Filtered, ItemFailed, Outcome, Stage, StageContext, Task
from ..ledger import DONE, Entry, Ledger
from ..manifest import Source
from ..video.probe import Broken, Refused, probe, summarise
from ..workspace import Workspace, atomic_write_json


def _tasks(sources: list[Source], ws: Workspace, ledger: Ledger) -> list[Task]:
    return [Task(s.video_id, s.video_id, "video", {"layout": s.layout or ""})
            for s in sources if ledger.status("download", s.video_id) == DONE]


def _complete(task: Task, ws: Workspace, entry: Entry) -> bool:
    # a refusal has no probe.json: it is final until --force or a new download
    return entry.status != DONE or ws.probe_path(task.video_id).is_file()


def run(task: Task, ctx: StageContext) -> Outcome:
    cfg = ctx.config.probe
    path = ctx.workspace.media_path(task.video_id)
    try:
        result = probe(path, task.args.get("layout") or None, cfg.check_frames, cfg.min_eye_px,
                       cfg.mono_max_parallax, cfg.min_match_ratio)
    except Refused as e:
        raise Filtered(f"refused: {e}") from None
    except Broken as e:
        raise ItemFailed(f"{path}: {e}") from None
    atomic_write_json(ctx.workspace.probe_path(task.video_id), result.to_dict())
    return Outcome(figures=summarise(result))


STAGE = Stage("probe", "video", _tasks, run, _complete,
              help="Read each file's VR180 layout and projection from its metadata, and check the content agrees.")
