"""Rebuild a workspace from an annotations release (``stereourban rehydrate``).

1. The release is checked whole (``release.load_release``: every file's size and sha256) and every
   id and file name in it against the manifest's rules (``release.check_names``: nothing can be
   written outside the workspace, whatever the release says); then its pipeline config, manifest
   rows and per-clip records are laid into ``W/release/``.
2. ``download`` fetches each source again through yt-dlp, the released format id first;
   ``probe`` reads it; ``verify`` compares it with the release: resolution, fps, duration, layout,
   projection (field of view, crop offset, pose, mesh digest) and three frames' fingerprints
   (``release.fingerprint``) must match (a changed video would shift every label in time or
   scale), the sha256 is reported (a site may re-mux the same stream).
   A video that is gone, private or changed stops there, with its reason in the ledger and in
   ``W/rehydrate.json``; the others go on.
3. ``rectify`` cuts the released clips (spans, sampled frames) with the released lens rotation:
   the plans reach it as task arguments from here, so ``stereourban run`` on the same workspace
   plans as always.
4. ``filter`` and ``odometry`` are not run again: their released decisions and trajectories are
   restored (the TUM files byte for byte), after checking that the rebuilt clip sampled the
   released frames.
5. ``shard`` rebuilds images, depth and tracks; the label columns are the release's
   (``release.apply_labels``). A clip whose rebuilt labels differ is reported as ``differs``
   with the count of differing rows.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from ..runner.executor import run_stage
from ..geometry.poses import TUM_COLUMNS, tum_text
from ..ledger import DONE, Ledger
from ..odometry.quality import quality_text
from ..manifest import Source, write_manifest
from .release import LABEL_COLUMNS, RELEASE, ReleaseError, check_names, hamming, load_release, source_fingerprints
from ..stages import download, probe, rectify, shard
from ..stages.base import ItemFailed, Outcome, Stage, StageContext, Task, source_args
from ..workspace import ClipFiles, Workspace, atomic_dir, atomic_write_json, atomic_write_text, file_sha256, read_json

ORDER = ("download", "probe", "verify", "rectify", "filter", "odometry", "shard")
MAX_HAMMING = 10  # of a frame fingerprint's 64 bits: re-encodes stay within ~4, other pictures ~32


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
    rp = want.get("probe") or {}
    for key, what in (("layout", "layout"), ("projection", "projection"), ("eye_hfov_deg", "eye field of view"),
                      ("eye_vfov_deg", "eye vertical field of view"), ("eye_offset_deg", "crop offset"),
                      ("pose_ypr_deg", "projection pose"), ("fisheye_fov_deg", "fisheye field of view")):
        if key in rp and not _close(got.get(key), rp[key]):
            differ.append(f"{what} {got.get(key)}, released {rp[key]}")
    mesh_got, mesh_want = (got.get("mesh") or {}).get("digest"), (rp.get("mesh") or {}).get("digest")
    if "mesh" in rp and mesh_got != mesh_want:
        differ.append(f"mesh digest {str(mesh_got)[:12]}, released {str(mesh_want)[:12]}")
    media = ws.media_path(task.video_id)
    want_fp = json.loads(want.get("fingerprints_json") or "{}")
    if want_fp and not differ:
        got_fp = source_fingerprints(media, float(want["duration_s"]), len(want_fp))  # the times export used
        far = {t: hamming(got_fp[t], h) if t in got_fp else 64 for t, h in want_fp.items()}
        far = {t: d for t, d in far.items() if d > MAX_HAMMING}
        if far:
            t, d = next(iter(far.items()))
            differ.append(f"the pictures differ (the frame at {t} s: {d} of 64 fingerprint bits, at most "
                          f"{MAX_HAMMING} allowed)")
    same_bytes = media.stat().st_size == want["bytes"] and file_sha256(media) == want["sha256"]
    figures = {"same_bytes": same_bytes, "format_id": read_json(ws.download_record(task.video_id)).get("format_id"),
               "released_format_id": want["format_id"]}
    if differ:
        raise ItemFailed("changed source: " + "; ".join(differ) + " (labels would not fit it; not rebuilt)", figures)
    return Outcome(figures=figures, outputs=[])


def _close(a: Any, b: Any) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return abs(a - b) <= 1e-3
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))
    return a == b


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
    rows = rec["quality"]
    atomic_write_text(ws.quality_path(task.item), quality_text(rows, list(rows[0])) if rows else "")
    outputs = [*paths, ws.quality_path(task.item)]
    if rec.get("rig"):  # the released rig: the shard stage's depth maps use its disparity offset
        atomic_write_json(ws.rig_path(task.item), rec["rig"])
        outputs.append(ws.rig_path(task.item))
    return Outcome(figures={"from_release": True, "segments": len(paths),
                            "frames": sum(len(r) for r in rec["trajectories"].values())},
                   outputs=outputs)


RESTORE_FILTER = Stage("filter", "clip", restore_filter, upstream="rectify", help="The released filter decision.")
RESTORE_ODOMETRY = Stage("odometry", "clip", restore_odometry, upstream="filter", help="The released trajectories.")


def _rectify_args(item: str, source: Source, ws: Workspace) -> dict[str, Any]:
    """The released clips of a video (their records' paths): rectify cuts those, not its own plan."""
    return {**source_args(item, source, ws), "released": [str(p) for p in ws.released_clips(source.video_id)]}


def _shard_args(item: str, source: Source, ws: Workspace) -> dict[str, Any]:
    rows = ws.released_rows(item)
    return {"released_rows": str(rows) if rows.is_file() else ""}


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
            rec = {k: v for k, v in s.items() if k not in ("probe_json",)}
            rec["probe"] = json.loads(s["probe_json"]) if s.get("probe_json") else {}
            p.write_text(json.dumps(rec, indent=1))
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
                    n = e.figures.get("release_rows_recomputed_differently")
                    cs["labels_recomputed_differently"] = n
                    if n:
                        cs.update(status="differs", reason=f"{n} of {e.figures.get('rows')} rows' labels rebuilt "
                                  "differently from the release (the released labels are kept)")
                vid["clips"][c] = cs
            if vid["status"] == "done" and any(c["status"] != "done" for c in vid["clips"].values()):
                failed = any(c["status"] not in ("done", "differs") for c in vid["clips"].values())
                vid.update(status="failed" if failed else "differs", stage="clips", reason="; ".join(
                    f"{k}: {v['reason']}" for k, v in vid["clips"].items() if v["status"] != "done"))
            out[s.video_id] = vid
    return out


def rehydrate(release_dir: str | Path, workspace: str | Path, jobs: int | None = None, progress: bool = True,
              executor: str | None = None, echo=print) -> dict[str, Any]:
    """Rebuild ``workspace`` from the release in ``release_dir``; returns (and writes to
    ``W/rehydrate.json``) the per-video report. ``jobs``: the release's config's ``executor.jobs``
    unless given; ``executor``: local unless given (the release may come from a Ray cluster).
    Raises ReleaseError for a damaged or hostile release (nothing written), WorkspaceBusy when
    another process holds the workspace."""
    rel = load_release(release_dir)
    check_names(rel)
    ws = Workspace(workspace)
    with ws.lock("rehydrate"):
        return _rehydrate(rel, ws, release_dir, jobs, progress, executor, echo)


def _rehydrate(rel, ws: Workspace, release_dir, jobs: int | None, progress: bool, executor: str | None,
               echo) -> dict[str, Any]:
    from ..runner.pipeline import dump_config, load_config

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
    rectify_stage = replace(rectify.STAGE, args=_rectify_args)
    shard_stage = replace(shard.STAGE, args=_shard_args)
    for stage in (download.STAGE, probe.STAGE, VERIFY, rectify_stage, RESTORE_FILTER, RESTORE_ODOMETRY, shard_stage):
        with Ledger(ws.ledger_path) as led:
            ok = {e.video_id for e in led.entries("verify") if e.status == DONE}
        todo = sources if stage in (download.STAGE, probe.STAGE, VERIFY) else [s for s in sources if s.video_id in ok]
        later = list(ORDER[ORDER.index(stage.name) + 1:])
        summary = run_stage(stage, todo, ctx, later=later, jobs=jobs or cfg.executor.jobs, progress=progress,
                            executor=executor or "local")
        echo(summary.line())
        for item, reason in summary.failures:
            echo(f"  failed {item}: {reason}")
    report = {"release": str(Path(release_dir).resolve()), "videos": _report(ws, sources)}
    for v in report["videos"].values():
        for c, cs in v["clips"].items():
            if cs["status"] == "differs":
                echo(f"  differs {c}: {cs['reason']}")
    atomic_write_json(ws.rehydrate_report_path, report)
    return report


__all__ = ["LABEL_COLUMNS", "ReleaseError", "rehydrate"]
