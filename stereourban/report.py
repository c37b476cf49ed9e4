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

The pictures are ``report_figures.py``'s. Each page records a key of what it was built from
(``_state.json``: sizes and times of its input files, its ledger records); a page whose key is
unchanged is not rebuilt, and no file is rewritten with the bytes it already has, so a second
run without changes writes nothing.
"""

from __future__ import annotations

import hashlib
import html
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from .inspect import workspace_report
from .report_figures import (DEPTH_RANGE_M, THUMB_W, depth_colour, filter_png, overlay_video, png,  # noqa: F401
                             rectify_png, thumb, trajectory_png)
from .workspace import Workspace, atomic_write_bytes, read_json

REPORT_VERSION = 1  # part of every page's key: a new layout rebuilds every page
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


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


CSS = """
body{font:14px/1.4 system-ui,sans-serif;margin:1.5em;color:#222;background:#fafafa}
h1,h2{font-weight:600}table{border-collapse:collapse;background:#fff}
th,td{border:1px solid #ddd;padding:4px 6px;vertical-align:top;text-align:left}
th{background:#f0f0f0;cursor:pointer;user-select:none}tr.clip td:first-child{padding-left:1.5em}
.done{color:#1a7f37}.filtered{color:#9a6700}.failed{color:#cf222e;font-weight:600}.pending,.upstream{color:#999}
.reason{display:block;font-size:12px;color:#555;max-width:22em}
.totals span{display:inline-block;margin-right:2em}.figs img,.figs video{max-width:100%;margin:.5em 0}
.grid{display:grid;grid-template-columns:repeat(auto-fit,minmax(420px,1fr));gap:1em}
.card{background:#fff;border:1px solid #ddd;padding:.8em}
"""

JS = """
function sortBy(th){const t=th.closest('table'),i=[...th.parentNode.children].indexOf(th);
 const groups=[];let g=null;for(const r of t.tBodies[0].rows){if(r.classList.contains('video')){g=[r];groups.push(g)}else if(g){g.push(r)}}
 const dir=th.dataset.dir==='asc'?-1:1;th.dataset.dir=dir>0?'asc':'desc';
 const val=r=>{const c=r.children[i];const v=c?c.dataset.v??c.textContent:'';const n=parseFloat(v);return isNaN(n)?v:n};
 groups.sort((a,b)=>{const x=val(a[0]),y=val(b[0]);return (x>y?1:x<y?-1:0)*dir});
 for(const grp of groups)for(const r of grp)t.tBodies[0].appendChild(r)}
function applyFilter(){const st=document.getElementById('status').value,sc=document.getElementById('scenario').value;
 for(const r of document.querySelectorAll('#items tbody tr')){const s=(r.dataset.status||'').split(' '),c=(r.dataset.scenarios||'').split(' ');
  r.style.display=((!st||s.includes(st))&&(!sc||c.includes(sc)))?'':'none'}}
document.addEventListener('DOMContentLoaded',()=>{for(const th of document.querySelectorAll('th'))th.addEventListener('click',()=>sortBy(th));
 for(const id of ['status','scenario']){const e=document.getElementById(id);if(e)e.addEventListener('change',applyFilter)}});
"""


def _page(title: str, body: str, depth: int) -> str:
    up = "../" * depth
    return (f"<!doctype html><html lang=en><head><meta charset=utf-8><title>{_e(title)}</title>"
            f"<link rel=stylesheet href='{up}assets/style.css'><script src='{up}assets/report.js' defer></script>"
            f"</head><body>{body}</body></html>\n")


# --- clip pages -----------------------------------------------------------------------------
def _rows(ws: Workspace, clip_id: str) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    p = ws.part_path(clip_id)
    if not p.is_file():
        return []
    cols = ["clip_id", "timestamp_s", "left_jpeg", "intrinsics", "pose", "up", "past_xy", "future_xy", "target_xy",
            "arrived", "scenarios", "depth_png"]
    return sorted(pq.read_table(p, columns=cols).to_pylist(), key=lambda r: r["timestamp_s"])


def _link(out_file: Path, target: Path, text: str) -> str:
    return f"<a href='{_e(os.path.relpath(target, out_file.parent))}'>{_e(text)}</a>"


def build_clip(ws: Workspace, clip: dict[str, Any], out: Path) -> dict[str, Any]:
    """One clip's page and its media into ``out/clips/<clip_id>/``; returns its index figures."""
    cid = clip["clip_id"]
    d = out / "clips" / cid
    d.mkdir(parents=True, exist_ok=True)
    cdir = ws.clip_dir(cid)
    calib = read_json(cdir / "calib.json") if (cdir / "calib.json").is_file() else {}
    decision = read_json(ws.filter_result(cid)) if ws.filter_result(cid).is_file() else {}
    rows = _rows(ws, cid)
    odo = (clip["stages"].get("odometry") or {}).get("figures") or {}
    media: list[str] = []
    if rows:
        video, duration = overlay_video(rows, cdir, d / "overlay.mp4")
        _write(d / "overlay.mp4", video)
        lo, hi = DEPTH_RANGE_M
        media.append(f"<div class=card><h2>Labels at {len(rows)} rows</h2><video id=overlay controls muted "
                     f"preload=auto src='overlay.mp4' data-duration='{duration:.3f}'></video><p>the clip at its "
                     "own rate, each frame with the labels of the nearest row: green: future waypoints on the "
                     "ground, blue: context positions, red: the sub-goal (a star when arrived); right: that row's "
                     f"depth on a fixed log scale, {lo:g} m (red) to {hi:g} m (blue), black: no depth</p></div>")
    for name, picture in (("trajectory.png", trajectory_png(ws, cid, odo)), ("filter.png", filter_png(decision)),
                          ("rectify.png", rectify_png(cdir, calib) if calib else None),
                          ("thumb.jpg", thumb(rows, cdir))):
        if picture is not None:
            _write(d / name, picture)
            if name != "thumb.jpg":
                media.append(f"<div class=card><img src='{name}' alt='{name}'></div>")
    if (cdir / "preview.png").is_file():
        media.append(f"<div class=card><h2>Epipolar lines</h2><img src='{_e(os.path.relpath(cdir / 'preview.png', d))}'"
                     " alt='rectified pair with horizontal lines'></div>")
    files = [p for p in [cdir / "calib.json", cdir / "frames.json", ws.filter_result(cid), *ws.trajectories(cid),
                         ws.quality_path(cid), ws.rig_path(cid), ws.part_path(cid)] if p.is_file()]
    rig = clip.get("rig") or {}
    rig_line = (f"<p>rig from the walk: {_e(rig.get('status'))} ({_e(rig.get('why'))}); yaw {_e(rig.get('yaw_deg'))} "
                f"+- {_e(rig.get('yaw_sigma_deg'))} deg after rectify's fit; scale known to "
                f"{_e(rig.get('scale_sigma_pct'))} % (one sigma)</p>") if rig else ""
    stages = "".join(f"<tr><td>{_e(n)}</td><td class={_e(s['status'])}>{_e(s['status'])}</td>"
                     f"<td>{_e(s.get('reason', ''))}</td></tr>" for n, s in clip["stages"].items())
    body = (f"<p><a href='../../index.html'>all videos</a></p><h1>{_e(cid)}</h1>"
            f"<table><tr><th>stage</th><th>status</th><th>reason</th></tr>{stages}</table>"
            f"<p>lens rotation (x, y, z): {_e((calib.get('misalignment') or {}).get('euler_xyz_deg'))} deg; "
            f"residual |dy| p90 {_e((calib.get('residual_dy_px') or {}).get('p90'))} px</p>{rig_line}"
            f"<div class='grid figs'>{''.join(media)}</div><h2>Files</h2><ul>"
            + "".join(f"<li>{_link(d / 'index.html', p, ws.relative(p))}</li>" for p in files) + "</ul>")
    _write(d / "index.html", _page(cid, body, 2))
    return {"thumb": (d / "thumb.jpg").is_file(), "rows": len(rows)}


def _clip_inputs(ws: Workspace, clip: dict[str, Any]) -> str:
    cid = clip["clip_id"]
    cdir = ws.clip_dir(cid)
    files = sorted(cdir.glob("*")) + ws.trajectories(cid) + [ws.quality_path(cid), ws.rig_path(cid), ws.part_path(cid)]
    return _key(_stamp(files), clip["stages"])


# --- shards page ----------------------------------------------------------------------------
def _shards_page(ws: Workspace, out: Path) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pyarrow as pa
    import pyarrow.parquet as pq

    from .dataset.shards import SCENARIOS, SPLITS, read_dataset, shard_files

    try:
        rec = read_dataset(ws.shards_dir())
        files = shard_files(ws.shards_dir())
    except (FileNotFoundError, ValueError) as e:
        return _write(out / "shards.html", _page("shards", f"<p><a href='index.html'>all videos</a></p>"
                                                 f"<h1>Shards</h1><p>{_e(e)}</p>", 0))
    t = pa.concat_tables([pq.read_table(f, columns=["split", "future_xy", "arrived", "scenarios"]) for f in files]) \
        if files else None
    figs = ""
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
        arr = {s: float(np.mean(np.asarray(t["arrived"].to_pylist())[split == s])) for s in present}
        figs = ("<img src='shards.png' alt='label distributions'><p>arrival share: "
                + ", ".join(f"{s} {v:.0%}" for s, v in arr.items()) + "</p>")
    vids = "".join(f"<tr><td>{_e(s)}</td><td>{rec.get('counts', {}).get(s, 0)}</td><td>"
                   + _e(", ".join(v["video_id"] for v in rec.get("sources", []) if v["split"] == s)) + "</td></tr>"
                   for s in SPLITS)
    body = (f"<p><a href='index.html'>all videos</a></p><h1>Shards: {_e(rec.get('name', ''))}</h1>{figs}"
            f"<h2>Splits</h2><table><tr><th>split</th><th>rows</th><th>videos</th></tr>{vids}</table>"
            f"<p>{_link(out / 'shards.html', ws.shards_dir() / '_dataset.json', 'dataset record')}</p>")
    return _write(out / "shards.html", _page("shards", body, 0))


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
    from .dataset.shards import SCENARIOS

    tot = _totals(ws, rep)
    names = [s.name for s in stages]
    head = ("<tr><th>item</th><th>thumbnail</th>" + "".join(f"<th>{_e(n)}</th>" for n in names)
            + "<th>duration s</th><th>kept s</th><th>speed m/s</th><th>path m</th><th>VO inliers</th><th>rows</th>"
            "<th>scenarios</th></tr>")
    body_rows = []

    def cells(item: dict[str, Any]) -> str:
        out_cells = ""
        for n in names:
            s = item["stages"].get(n)
            if s is None:
                out_cells += "<td></td>"
                continue
            reason = f"<span class=reason>{_e(s.get('reason', ''))}</span>" if s.get("reason") else ""
            out_cells += f"<td class={_e(s['status'])} data-v='{_e(s['status'])}'>{_e(s['status'])}{reason}</td>"
        return out_cells

    for v in rep["videos"]:
        vid = v["video_id"]
        probe = read_json(ws.probe_path(vid)) if ws.probe_path(vid).is_file() else {}
        statuses = {s["status"] for s in v["stages"].values()} | {s["status"] for c in v["clips"] for s in c["stages"].values()}
        mix_all: dict[str, int] = {}
        for c in v["clips"]:
            for k, n in (_fig(c["stages"].get("shard"), "scenarios", {}) or {}).items():
                mix_all[k] = mix_all.get(k, 0) + n
        body_rows.append(
            f"<tr class=video data-status='{_e(' '.join(sorted(statuses)))}' data-scenarios='{_e(' '.join(mix_all))}'>"
            f"<td><b>{_e(vid)}</b><br><small>{_e(v.get('url', ''))}</small></td><td></td>{cells(v)}"
            f"<td>{probe.get('duration_s', '')}</td><td></td><td></td><td></td><td></td>"
            f"<td>{sum(_fig(c['stages'].get('shard'), 'rows', 0) or 0 for c in v['clips'])}</td>"
            f"<td>{_e(', '.join(f'{k} {n}' for k, n in mix_all.items()))}</td></tr>")
        for c in v["clips"]:
            cid = c["clip_id"]
            st = c["stages"]
            small = out / "clips" / cid / "thumb.jpg"
            img = f"<img src='clips/{_e(cid)}/thumb.jpg' width={THUMB_W} alt=''>" if small.is_file() else ""
            odo = _fig(st.get("odometry"), "median_inliers", "")
            mix = _fig(st.get("shard"), "scenarios", {}) or {}
            rect = (st.get("rectify") or {}).get("figures") or {}
            dur = round(rect["end_s"] - rect["start_s"], 2) if "end_s" in rect else ""
            cst = {s["status"] for s in st.values()}
            body_rows.append(
                f"<tr class=clip data-status='{_e(' '.join(sorted(cst)))}' data-scenarios='{_e(' '.join(mix))}'>"
                f"<td><a href='clips/{_e(cid)}/index.html'>{_e(cid)}</a></td><td>{img}</td>{cells(c)}"
                f"<td>{dur}</td><td>{_fig(st.get('filter'), 'kept_s')}</td><td>{_fig(st.get('filter'), 'speed_mps')}</td>"
                f"<td>{_fig(st.get('odometry'), 'length_m')}</td><td>{odo}</td><td>{_fig(st.get('shard'), 'rows')}</td>"
                f"<td>{_e(', '.join(f'{k} {n}' for k, n in mix.items()))}</td></tr>")
    stage_time = ", ".join(f"{n} {tot['stage_seconds'].get(n, 0):.1f} s" for n in names)
    status_opts = "".join(f"<option>{s}</option>" for s in ("done", "filtered", "failed", "pending", "upstream"))
    scen_opts = "".join(f"<option>{s}</option>" for s in SCENARIOS)
    body = (f"<h1>StereoUrban report: {_e(ws.root.name)}</h1><p class=totals>"
            f"<span>hours in <b>{tot['hours_in']:.3f}</b></span><span>hours kept <b>{tot['hours_kept']:.3f}</b></span>"
            f"<span>rows <b>{tot['rows']}</b></span><span>videos <b>{len(rep['videos'])}</b></span>"
            f"<span>clips <b>{sum(len(v['clips']) for v in rep['videos'])}</b></span></p>"
            f"<p>time per stage (summed over items): {_e(stage_time)}</p><p><a href='shards.html'>shards</a></p>"
            f"<p>status <select id=status><option value=''>any</option>{status_opts}</select> scenario "
            f"<select id=scenario><option value=''>any</option>{scen_opts}</select></p>"
            f"<table id=items><thead>{head}</thead><tbody>{''.join(body_rows)}</tbody></table>")
    return _write(out / "index.html", _page("StereoUrban report", body, 0))


def build_report(ws: Workspace, out: Path | None = None, progress: bool = False) -> dict[str, Any]:
    """Build (or bring up to date) the report of ``ws`` in ``out`` (default ``W/report``)."""
    from tqdm import tqdm

    from .pipeline import GRAPH

    t0 = time.perf_counter()
    out = Path(out) if out is not None else ws.root / "report"
    out.mkdir(parents=True, exist_ok=True)
    stages = [GRAPH.get(n) for n in GRAPH.names]
    rep = workspace_report(ws, stages)
    state_path = out / STATE
    state = read_json(state_path) if state_path.is_file() else {}
    new_state: dict[str, str] = {}
    built = skipped = 0
    _write(out / "assets" / "style.css", CSS)
    _write(out / "assets" / "report.js", JS)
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
