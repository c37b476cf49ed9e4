"""The HTML report's cost against the pipeline's (issue: < 10 % of `make stages`' stage time), and
each clip's Rerun recording (`stereourban view`) against that clip's own pipeline time.

Needs the sample workspace (`make stages`). The stage time is the run's wall clock as the ledger
has it (first start to last end over every stage's items); the report is built from scratch into a
temporary folder, then again with nothing changed.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from stereourban.ledger import Ledger
from stereourban.report.site import build_report
from stereourban.workspace import Workspace


def bench(workspace: str = "data/sample") -> dict:
    ws = Workspace(workspace)
    if not ws.ledger_path.is_file():
        return {}
    with Ledger(ws.ledger_path) as led:
        entries = led.entries()
    wall = max(e.started + e.seconds for e in entries) - min(e.started for e in entries)
    out = Path(tempfile.mkdtemp()) / "report"
    t0 = time.perf_counter()
    first = build_report(ws, out)
    t1 = time.perf_counter()
    again = build_report(ws, out)
    t2 = time.perf_counter()
    return {"workspace": workspace, "stage_wall_s": round(wall, 2), "report_s": round(t1 - t0, 2),
            "rerun_s": round(t2 - t1, 3), "share_of_stage_time": round((t1 - t0) / wall, 4),
            "clips": first["clips_built"], "rerun_built": again["clips_built"], "view": view(ws, entries)}


def view(ws: Workspace, entries) -> list[dict]:
    """Per clip with odometry: the recording's write time and size against the clip's pipeline
    time (its own filter, odometry and shard items, plus its video's download, probe and rectify
    items shared by the video's clips)."""
    from stereourban.clips import RectifiedClip
    from stereourban.report.view import clips_with_odometry, telemetry_off, write_recording

    try:
        import rerun  # noqa: F401 - the [view] extra
    except ImportError:
        return []
    telemetry_off()
    per_video = {}
    for e in entries:
        if e.kind == "video":
            per_video.setdefault(e.video_id, []).append(e)
    clips_of = {}
    for e in entries:
        if e.kind == "clip":
            clips_of.setdefault(e.video_id, set()).add(e.item)
    out = []
    for cid in clips_with_odometry(ws):
        own = [e for e in entries if e.item == cid]
        vid = own[0].video_id if own else ""
        share = sum(e.seconds for e in per_video.get(vid, [])) / max(len(clips_of.get(vid, ())), 1)
        pipeline_s = sum(e.seconds for e in own) + share
        dest = Path(tempfile.mkdtemp()) / f"{cid}.rrd"
        t0 = time.perf_counter()
        rec = write_recording(ws, cid, dest)
        dt = time.perf_counter() - t0
        ts = RectifiedClip(ws.clip_dir(cid)).frames["timestamp_s"]
        duration = ts[-1] - ts[0] if ts else 0.0
        out.append({"clip": cid, "clip_s": round(duration, 2), "frames": rec["frames"], "rows": rec["rows"],
                    "view_s": round(dt, 2), "pipeline_s": round(pipeline_s, 2), "share": round(dt / pipeline_s, 4),
                    "mb": round(rec["bytes"] / 1e6, 2), "view_s_per_clip_minute": round(60 * dt / max(duration, 1e-9), 2)})
    return out
