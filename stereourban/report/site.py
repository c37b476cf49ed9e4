"""A static HTML report of a workspace (``stereourban report``): audit every video and clip in a browser.

``W/report/`` (or ``--out``), opened from disk, no server and nothing from the internet:

- ``index.html``: totals (hours in, hours kept, rows, time per stage), then one row per video
  and clip: thumbnail, each stage's status with the reason of a refusal or failure, the key
  figures (duration, kept span, speed, path length, VO inlier ratio, rows, scenario mix);
  sortable by any column, filterable by status and scenario.
- ``clips/<clip_id>/index.html``: an H.264 MP4 of the rectified left view at the clip's own
  (odometry) rate, each frame with the nearest row's future waypoints drawn on the ground plane
  (metric: the clip's calibration and the camera height measured from the row's depth), the
  sub-goal, the arrival flag and the scenario tags, beside that row's depth on a fixed log
  colour scale (``DEPTH_RANGE_M``, with its legend); the top-down trajectory of each segment coloured by the
  VO's inlier ratio, with where tracking ended and why; the filter's timeline against its
  thresholds; the rectification check (epipolar lines, residual |dy| histogram, the lens
  rotation found); links to the clip's files.
- ``shards.html``: the scenario mix, label distributions (step length, turn angle, arrival
  share), the splits and their videos.

The pictures are ``figures.py``'s. Each page records a key of what it was built from
(``_state.json``: sizes and times of its input files, its ledger records); a page whose key is
unchanged is not rebuilt, and no file is rewritten with the bytes it already has, so a second
run without changes writes nothing.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..dataset.shards import read_part
from .inspect import workspace_report
from .view import view_path
from .figures import (DEPTH_RANGE_M, THUMB_W, depth_colour, filter_png, overlay_video, png,  # noqa: F401
                             rectify_png, thumb, trajectory_png)
from ..workspace import Workspace, atomic_write_bytes, read_json

REPORT_VERSION = 2  # part of every page's key: a new layout rebuilds every page (2: Jinja2 templates)
STATE = "_state.json"


# --- small helpers --------------------------------------------------------------------------
def _write(path: Path, data: bytes | str) -> bool:
    """Write ``data`` unless the file already holds exactly it; True when written."""
    data = data.encode() if isinstance(data, str) else data
    if path.is_file() and path.stat().st_size == len(data) and path.read_bytes() == data:
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, data)
    return True


def _stamp(paths: list[Path]) -> list:
    out = []
    for p in paths:
        try:
            st = p.stat()
            out.append([str(p), st.st_size, st.st_mtime_ns])
        except OSError:
            out.append([str(p), None])
    return out


def _key(*parts: Any) -> str:
    blob = json.dumps([REPORT_VERSION, __version__, *parts], sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


TEMPLATES = Path(__file__).parent / "templates"


def _render(template: str, depth: int = 0, **context: Any) -> str:
    """A page from its Jinja2 template (autoescaped: every value from a file or the ledger is text)."""
    import jinja2

    env = _render.env = getattr(_render, "env", None) or jinja2.Environment(
        loader=jinja2.FileSystemLoader(TEMPLATES), autoescape=True, undefined=jinja2.StrictUndefined)
    return env.get_template(template).render(up="../" * depth, **context) + "\n"


# --- clip pages -----------------------------------------------------------------------------
ROW_COLUMNS = ["clip_id", "timestamp_s", "left_jpeg", "intrinsics", "pose", "up", "past_xy", "future_xy", "target_xy",
               "arrived", "scenarios", "depth_png"]  # what the overlay draws


def _href(out_file: Path, target: Path) -> str:
    return os.path.relpath(target, out_file.parent)


def build_clip(ws: Workspace, clip: dict[str, Any], out: Path) -> dict[str, Any]:
    """One clip's page and its media into ``out/clips/<clip_id>/``; returns its index figures."""
    cid = clip["clip_id"]
    d = out / "clips" / cid
    d.mkdir(parents=True, exist_ok=True)
    cdir = ws.clip_dir(cid)
    calib = read_json(cdir / "calib.json") if (cdir / "calib.json").is_file() else {}
    decision = read_json(ws.filter_result(cid)) if ws.filter_result(cid).is_file() else {}
    rows = read_part(ws.part_path(cid), ROW_COLUMNS)
    odo = (clip["stages"].get("odometry") or {}).get("figures") or {}
    overlay = None
    if rows:
        video, duration = overlay_video(rows, cdir, d / "overlay.mp4")
        _write(d / "overlay.mp4", video)
        overlay = {"rows": len(rows), "duration": duration, "near": DEPTH_RANGE_M[0], "far": DEPTH_RANGE_M[1]}
    pictures = []
    for name, picture in (("trajectory.png", trajectory_png(ws, cid, odo)), ("filter.png", filter_png(decision)),
                          ("rectify.png", rectify_png(cdir, calib) if calib else None),
                          ("thumb.jpg", thumb(rows, cdir))):
        if picture is not None:
            _write(d / name, picture)
            if name != "thumb.jpg":
                pictures.append(name)
    files = [p for p in [cdir / "calib.json", cdir / "frames.json", ws.filter_result(cid), *ws.trajectories(cid),
                         ws.quality_path(cid), ws.rig_path(cid), ws.part_path(cid)] if p.is_file()]
    preview = _href(d / "index.html", cdir / "preview.png") if (cdir / "preview.png").is_file() else None
    rrd = view_path(ws, cid)
    recording = {"href": _href(d / "index.html", rrd) if rrd.is_file() else None, "path": ws.relative(rrd),
                 "command": f"stereourban view --workspace {ws.root} --clip {cid}"}
    _write(d / "index.html", _render(
        "clip.html", 2, title=cid, clip_id=cid, stages=list(clip["stages"].items()),
        rotation=(calib.get("misalignment") or {}).get("euler_xyz_deg"),
        dy_p90=(calib.get("residual_dy_px") or {}).get("p90"), rig=clip.get("rig") or None, overlay=overlay,
        pictures=pictures, preview=preview, recording=recording,
        files=[(_href(d / "index.html", p), ws.relative(p)) for p in files]))
    return {"thumb": (d / "thumb.jpg").is_file(), "rows": len(rows)}


def _clip_inputs(ws: Workspace, clip: dict[str, Any]) -> str:
    cid = clip["clip_id"]
    cdir = ws.clip_dir(cid)
    files = sorted(cdir.glob("*")) + ws.trajectories(cid) + [ws.quality_path(cid), ws.rig_path(cid), ws.part_path(cid),
                                                            view_path(ws, cid)]
    return _key(_stamp(files), clip["stages"])


# --- shards page ----------------------------------------------------------------------------
def _shards_page(ws: Workspace, out: Path) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pyarrow as pa
    import pyarrow.parquet as pq

    from ..dataset.shards import SCENARIOS, SPLITS, read_dataset, shard_files

    try:
        rec = read_dataset(ws.shards_dir())
        files = shard_files(ws.shards_dir())
    except (FileNotFoundError, ValueError) as e:
        return _write(out / "shards.html", _render("shards.html", title="shards", error=str(e)))
    t = pa.concat_tables([pq.read_table(f, columns=["split", "future_xy", "arrived", "scenarios"]) for f in files]) \
        if files else None
    arrival: list[tuple[str, float]] = []
    if t is not None and t.num_rows:
        split = np.asarray(t["split"].to_pylist())
        fut = np.asarray(t["future_xy"].to_pylist(), float).reshape(t.num_rows, -1, 2)
        steps = np.linalg.norm(np.diff(np.concatenate([np.zeros((len(fut), 1, 2)), fut], 1), axis=1), axis=2).ravel()
        turn = np.degrees(np.arctan2(fut[:, -1, 0], fut[:, -1, 1]))
        fig, axs = plt.subplots(1, 3, figsize=(13, 3.2))
        present = [s for s in SPLITS if (split == s).any()]
        for k, s in enumerate(present):
            tags = [x for r, sp in zip(t["scenarios"].to_pylist(), split) if sp == s for x in r]
            axs[0].bar(np.arange(len(SCENARIOS)) + 0.8 * k / len(present), [tags.count(x) for x in SCENARIOS],
                       0.8 / len(present), label=s)
        axs[0].set_xticks(range(len(SCENARIOS)), SCENARIOS, rotation=30)
        axs[0].legend()
        axs[0].set_title("scenario mix (rows)")
        axs[1].hist(steps, bins=30, color="#0969da")
        axs[1].set_title("waypoint step length (m)")
        axs[2].hist(turn, bins=36, range=(-90, 90), color="#8250df")
        axs[2].set_title("turn angle of the last waypoint (deg)")
        _write(out / "shards.png", png(fig))
        arrival = [(s, float(np.mean(np.asarray(t["arrived"].to_pylist())[split == s]))) for s in present]
    splits = [(s, rec.get("counts", {}).get(s, 0), ", ".join(v["video_id"] for v in rec.get("sources", []) if v["split"] == s))
              for s in SPLITS]
    return _write(out / "shards.html", _render("shards.html", title="shards", error=None, name=rec.get("name", ""),
                                               arrival=arrival, splits=splits,
                                               record=_href(out / "shards.html", ws.shards_dir() / "_dataset.json")))


# --- index ----------------------------------------------------------------------------------
def _totals(ws: Workspace, rep: dict[str, Any]) -> dict[str, Any]:
    hours_in = kept = 0.0
    rows = 0
    per_stage: dict[str, float] = {}
    for v in rep["videos"]:
        for name, s in v["stages"].items():
            per_stage[name] = per_stage.get(name, 0.0) + s.get("seconds", 0.0)
        pf = (v["stages"].get("probe") or {}).get("figures") or {}
        if ws.probe_path(v["video_id"]).is_file():
            hours_in += read_json(ws.probe_path(v["video_id"])).get("duration_s", 0.0) / 3600
        elif pf.get("duration_s"):
            hours_in += pf["duration_s"] / 3600
        for c in v["clips"]:
            for name, s in c["stages"].items():
                per_stage[name] = per_stage.get(name, 0.0) + s.get("seconds", 0.0)
            kept += ((c["stages"].get("filter") or {}).get("figures") or {}).get("kept_s", 0.0) / 3600
            rows += ((c["stages"].get("shard") or {}).get("figures") or {}).get("rows", 0)
    return {"hours_in": hours_in, "hours_kept": kept, "rows": rows, "stage_seconds": per_stage}


def _fig(st: dict, key: str, default: Any = "") -> Any:
    return ((st or {}).get("figures") or {}).get(key, default)


def _index(ws: Workspace, rep: dict[str, Any], stages: list, out: Path) -> bool:
    from ..dataset.shards import SCENARIOS

    tot = _totals(ws, rep)
    names = [s.name for s in stages]

    def cells(item: dict[str, Any]) -> list[dict[str, Any] | None]:
        return [item["stages"].get(n) for n in names]

    items = []
    for v in rep["videos"]:
        vid = v["video_id"]
        probe = read_json(ws.probe_path(vid)) if ws.probe_path(vid).is_file() else {}
        statuses = {s["status"] for s in v["stages"].values()} | {s["status"] for c in v["clips"] for s in c["stages"].values()}
        mix_all: dict[str, int] = {}
        for c in v["clips"]:
            for k, n in (_fig(c["stages"].get("shard"), "scenarios", {}) or {}).items():
                mix_all[k] = mix_all.get(k, 0) + n
        rows = sum(_fig(c["stages"].get("shard"), "rows", 0) or 0 for c in v["clips"])
        items.append({"kind": "video", "id": vid, "url": v.get("url", ""), "status": " ".join(sorted(statuses)),
                      "scenarios": " ".join(mix_all), "thumb": False, "cells": cells(v),
                      "figures": [probe.get("duration_s", ""), "", "", "", "", rows],
                      "mix": ", ".join(f"{k} {n}" for k, n in mix_all.items())})
        for c in v["clips"]:
            cid, st = c["clip_id"], c["stages"]
            mix = _fig(st.get("shard"), "scenarios", {}) or {}
            rect = (st.get("rectify") or {}).get("figures") or {}
            items.append({
                "kind": "clip", "id": cid, "status": " ".join(sorted({s["status"] for s in st.values()})),
                "scenarios": " ".join(mix), "thumb": (out / "clips" / cid / "thumb.jpg").is_file(), "cells": cells(c),
                "figures": [round(rect["end_s"] - rect["start_s"], 2) if "end_s" in rect else "",
                            _fig(st.get("filter"), "kept_s"), _fig(st.get("filter"), "speed_mps"),
                            _fig(st.get("odometry"), "length_m"), _fig(st.get("odometry"), "median_inliers", ""),
                            _fig(st.get("shard"), "rows")],
                "mix": ", ".join(f"{k} {n}" for k, n in mix.items())})
    return _write(out / "index.html", _render(
        "index.html", title="StereoUrban report", workspace=ws.root.name, hours_in=tot["hours_in"],
        hours_kept=tot["hours_kept"], rows=tot["rows"], videos=len(rep["videos"]),
        clips=sum(len(v["clips"]) for v in rep["videos"]),
        stage_time=", ".join(f"{n} {tot['stage_seconds'].get(n, 0):.1f} s" for n in names),
        statuses=("done", "filtered", "failed", "pending", "upstream"), scenarios=SCENARIOS, stage_names=names,
        items=items, thumb_w=THUMB_W))


def build_report(ws: Workspace, out: Path | None = None, progress: bool = False) -> dict[str, Any]:
    """Build (or bring up to date) the report of ``ws`` in ``out`` (default ``W/report``)."""
    from tqdm import tqdm

    from ..runner.pipeline import GRAPH

    t0 = time.perf_counter()
    out = Path(out) if out is not None else ws.root / "report"
    out.mkdir(parents=True, exist_ok=True)
    stages = [GRAPH.get(n) for n in GRAPH.names]
    rep = workspace_report(ws, stages)
    state_path = out / STATE
    state = read_json(state_path) if state_path.is_file() else {}
    new_state: dict[str, str] = {}
    built = skipped = 0
    _write(out / "assets" / "style.css", (TEMPLATES / "style.css").read_text())
    _write(out / "assets" / "report.js", (TEMPLATES / "report.js").read_text())
    clips = [c for v in rep["videos"] for c in v["clips"]]
    for c in tqdm(clips, desc="report", unit="clip", disable=not progress):
        key = _clip_inputs(ws, c)
        page = f"clips/{c['clip_id']}"
        if state.get(page) == key and (out / page / "index.html").is_file():
            skipped += 1
        else:
            build_clip(ws, c, out)
            built += 1
        new_state[page] = key
    shards_key = _key(_stamp(sorted(ws.shards_dir().glob("*"))) if ws.shards_dir().is_dir() else [])
    if state.get("shards") != shards_key or not (out / "shards.html").is_file():
        _shards_page(ws, out)
    new_state["shards"] = shards_key
    _index(ws, rep, stages, out)
    _write(state_path, json.dumps(new_state, indent=1, sort_keys=True) + "\n")
    return {"out": str(out), "clips_built": built, "clips_skipped": skipped, "seconds": round(time.perf_counter() - t0, 3)}
