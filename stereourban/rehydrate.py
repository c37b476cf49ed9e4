"""Rebuild a workspace from an annotations release (``stereourban rehydrate``).

1. The release is checked whole (``release.load_release``: every file's size and sha256), and its
   pipeline config, manifest rows and per-clip records are laid into ``W/release/``.
2. ``download`` fetches each source again through yt-dlp, the released format id first;
   ``probe`` reads it; ``verify`` compares it with the release: resolution, fps and duration must
   match (a changed video would shift every label in time or scale), the sha256 is reported
   (a site may re-mux the same stream). A video that is gone, private or changed stops there, with
   its reason in the ledger and in ``W/rehydrate.json``; the others go on.
3. ``rectify`` cuts the released clips (spans, sampled frames) with the released lens rotation.
4. ``filter`` and ``odometry`` are not run again: their released decisions and trajectories are
   restored (the TUM files byte for byte), after checking that the rebuilt clip sampled the
   released frames.
5. ``shard`` rebuilds images, depth and tracks; the label columns are the release's
   (``release.apply_labels``), and its figures count rows whose rebuilt labels differed.
"""

from __future__ import annotations

import csv
import io
import json
import shutil
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from .executor import run_stage
from .geometry.poses import TUM_COLUMNS, tum_text
from .ledger import DONE, Ledger
from .manifest import Source, write_manifest
from .release import LABEL_COLUMNS, RELEASE, ReleaseError, load_release
from .stages import download, probe, rectify, shard
from .stages.base import ItemFailed, Outcome, Stage, StageContext, Task, source_args
from .workspace import ClipFiles, Workspace, atomic_dir, atomic_write_json, atomic_write_text, file_sha256, read_json

ORDER = ("download", "probe", "verify", "rectify", "filter", "odometry", "shard")


def _source_record(ws: Workspace, video_id: str) -> Path:
    return ws.release_dir() / "sources" / f"{video_id}.json"


def _clip_record(ws: Workspace, video_id: str, clip_id: str) -> Path:
    return ws.release_dir() / "clips" / video_id / f"{clip_id}.json"


# --- verify: is the downloaded video the released one?
def verify_source(task: Task, ctx: StageContext) -> Outcome:
    ws = ctx.workspace
    want = read_json(_source_record(ws, task.video_id))
    got = read_json(ws.probe_path(task.video_id))
    differ = []
    if (got["width"], got["height"]) != (want["width"], want["height"]):
        differ.append(f"resolution {got['width']}x{got['height']}, released {want['width']}x{want['height']}")
    if abs(got["fps"] - want["fps"]) > 1e-3:
        differ.append(f"fps {got['fps']:.3f}, released {want['fps']:.3f}")
    if abs(got["duration_s"] - want["duration_s"]) > max(0.05, 1.5 / want["fps"]):
        differ.append(f"duration {got['duration_s']:.3f} s, released {want['duration_s']:.3f} s")
    media = ws.media_path(task.video_id)
    same_bytes = media.stat().st_size == want["bytes"] and file_sha256(media) == want["sha256"]
    figures = {"same_bytes": same_bytes, "format_id": read_json(ws.download_record(task.video_id)).get("format_id"),
               "released_format_id": want["format_id"]}
    if differ:
        raise ItemFailed("changed source: " + "; ".join(differ) + " (labels would not fit it; not rebuilt)", figures)
    return Outcome(figures=figures, outputs=[])


VERIFY = Stage("verify", "video", verify_source, upstream="probe", args=source_args,
               help="Compare a re-downloaded source with the release (resolution, fps, duration, sha256).")


# --- filter and odometry: restored, not re-estimated
def _released(task: Task, ctx: StageContext) -> dict[str, Any]:
    rec = read_json(_clip_record(ctx.workspace, task.video_id, task.item))
    frames = read_json(ctx.workspace.clip_dir(task.item) / ClipFiles.FRAMES)
    if frames["frame_index"] != rec["frame_index"]:
        gone = sorted(set(rec["frame_index"]) - set(frames["frame_index"]))
        raise ItemFailed(f"the rebuilt clip sampled other frames than the release ({len(gone)} released frames "
                         f"missing, first {gone[:3]}): the source differs from the released one")
    return rec


def restore_filter(task: Task, ctx: StageContext) -> Outcome:
    rec = _released(task, ctx)
    out = ctx.workspace.filter_result(task.item)
    atomic_write_json(out, rec["filter"])
    return Outcome(figures={"from_release": True, "spans": rec["filter"].get("spans", [])}, outputs=[out])


def restore_odometry(task: Task, ctx: StageContext) -> Outcome:
    ws = ctx.workspace
    rec = _released(task, ctx)
    ws.odometry_dir().mkdir(parents=True, exist_ok=True)
    for old in ws.trajectories(task.item):
        old.unlink()
    paths = []
    for name, rows in rec["trajectories"].items():
        p = ws.odometry_dir() / name
        atomic_write_text(p, tum_text(rows))
        paths.append(p)
    buf = io.StringIO()
    if rec["quality"]:
        w = csv.DictWriter(buf, fieldnames=list(rec["quality"][0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rec["quality"])
    atomic_write_text(ws.quality_path(task.item), buf.getvalue())
    outputs = [*paths, ws.quality_path(task.item)]
    if rec.get("rig"):  # the released rig: the shard stage's depth maps use its disparity offset
        atomic_write_json(ws.rig_path(task.item), rec["rig"])
        outputs.append(ws.rig_path(task.item))
    return Outcome(figures={"from_release": True, "segments": len(paths),
                            "frames": sum(len(r) for r in rec["trajectories"].values())},
                   outputs=outputs)


RESTORE_FILTER = Stage("filter", "clip", restore_filter, upstream="rectify", help="The released filter decision.")
RESTORE_ODOMETRY = Stage("odometry", "clip", restore_odometry, upstream="filter", help="The released trajectories.")


def lay_out(rel, ws: Workspace) -> list[Source]:
    """Put the release's records into ``W/release/`` (one folder, swapped in whole); the manifest rows."""
    clips = rel.table("clips")
    frames: dict[str, list[dict]] = {}
    for r in rel.table("frames"):
        frames.setdefault(r["clip_id"], []).append(r)
    poses: dict[str, dict[str, list[list[float]]]] = {}
    for r in rel.table("poses"):
        poses.setdefault(r["clip_id"], {}).setdefault(r["file"], []).append([r[k] for k in TUM_COLUMNS])
    quality: dict[str, list[dict]] = {}
    for r in rel.table("quality"):
        quality.setdefault(r.pop("clip_id"), []).append(r)
    rows: dict[str, list[dict]] = {}
    for r in rel.rows():
        rows.setdefault(r["clip_id"], []).append(r)
    sources = []
    with atomic_dir(ws.release_dir()) as tmp:
        shutil.copy2(rel.root / RELEASE, tmp / RELEASE)
        for s in rel.table("sources"):
            row = json.loads(s["manifest_json"]) or {"video_id": s["video_id"], "url": s["url"]}
            sources.append(Source.from_row(row))
            p = tmp / "sources" / f"{s['video_id']}.json"
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text(json.dumps({k: v for k, v in s.items() if k not in ("probe_json",)}, indent=1))
        for c in clips:
            fr = sorted(frames.get(c["clip_id"], []), key=lambda r: r["frame_index"])
            rec = {"clip_id": c["clip_id"], "video_id": c["video_id"], "start_s": c["start_s"], "end_s": c["end_s"],
                   "frame_index": [r["frame_index"] for r in fr], "calib": json.loads(c["calib_json"]),
                   "filter": json.loads(c["filter_json"]), "trajectories": poses.get(c["clip_id"], {}),
                   "rig": json.loads(c["rig_json"]) if c.get("rig_json") else None,
                   "quality": quality.get(c["clip_id"], [])}
            p = tmp / "clips" / c["video_id"] / f"{c['clip_id']}.json"
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text(json.dumps(rec))
            if c["clip_id"] in rows:
                r = rows[c["clip_id"]]
                t = pa.Table.from_pylist(r, schema=pa.schema([f for f in _row_schema(rel) if f.name in r[0]]))
                (tmp / "rows").mkdir(exist_ok=True)
                pq.write_table(t, tmp / "rows" / f"{c['clip_id']}.parquet")
    return sources


def _row_schema(rel) -> pa.Schema:
    first = sorted(f for f in rel.meta["files"] if f.startswith("rows/"))[0]
    return pq.read_schema(rel.root / first)


def _report(ws: Workspace, sources: list[Source]) -> dict[str, Any]:
    """Per video: where it got to, and why it stopped (the first stage not done)."""
    out: dict[str, Any] = {}
    with Ledger(ws.ledger_path) as led:
        for s in sources:
            vid = {"status": "done", "stage": "shard", "reason": "", "clips": {}}
            for st in ORDER[:4]:
                e = led.get(st, s.video_id)
                if e is None or e.status != DONE:
                    vid.update(status=e.status if e else "not run", stage=st, reason=e.reason if e else "")
                    break
            for c in [p.stem for p in ws.released_clips(s.video_id)]:
                cs = {"status": "done", "stage": "shard", "reason": ""}
                for st in ORDER[3:]:
                    e = led.get(st, c)
                    if e is None or e.status != DONE:
                        cs = {"status": e.status if e else "not run", "stage": st, "reason": e.reason if e else ""}
                        break
                e = led.get("shard", c)
                if e is not None and e.status == DONE:
                    cs["labels_recomputed_differently"] = e.figures.get("release_rows_recomputed_differently")
                vid["clips"][c] = cs
            if vid["status"] == "done" and any(c["status"] != "done" for c in vid["clips"].values()):
                vid.update(status="failed", stage="clips", reason="; ".join(
                    f"{k}: {v['reason']}" for k, v in vid["clips"].items() if v["status"] != "done"))
            out[s.video_id] = vid
    return out


def rehydrate(release_dir: str | Path, workspace: str | Path, jobs: int = 1, progress: bool = True,
              executor: str = "local", echo=print) -> dict[str, Any]:
    """Rebuild ``workspace`` from the release in ``release_dir``; returns (and writes to
    ``W/rehydrate.json``) the per-video report. Raises ReleaseError for a damaged release."""
    from .pipeline import dump_config, load_config

    rel = load_release(release_dir)
    ws = Workspace(workspace)
    ws.clean_temporaries()
    if rel.config_text:
        atomic_write_text(ws.config_path, rel.config_text)
        cfg = load_config(ws.config_path)
    else:
        cfg = load_config(None)
    cfg.executor.progress = progress
    sources = lay_out(rel, ws)
    cfg.download.formats = {s["video_id"]: s["format_id"] for s in rel.table("sources") if s["format_id"]}
    atomic_write_text(ws.config_path, dump_config(cfg))
    write_manifest(ws.manifest_path, sources)
    shard.STAGE.check(cfg)
    ctx = StageContext(ws, cfg)
    for stage in (download.STAGE, probe.STAGE, VERIFY, rectify.STAGE, RESTORE_FILTER, RESTORE_ODOMETRY, shard.STAGE):
        with Ledger(ws.ledger_path) as led:
            ok = {e.video_id for e in led.entries("verify") if e.status == DONE}
        todo = sources if stage in (download.STAGE, probe.STAGE, VERIFY) else [s for s in sources if s.video_id in ok]
        later = list(ORDER[ORDER.index(stage.name) + 1:])
        summary = run_stage(stage, todo, ctx, later=later, jobs=jobs, progress=progress, executor=executor)
        echo(summary.line())
        for item, reason in summary.failures:
            echo(f"  failed {item}: {reason}")
    report = {"release": str(Path(release_dir).resolve()), "videos": _report(ws, sources)}
    atomic_write_json(ws.rehydrate_report_path, report)
    return report


__all__ = ["LABEL_COLUMNS", "ReleaseError", "rehydrate"]
