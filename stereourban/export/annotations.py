"""An annotations-only release: everything a dataset is except its pixels (``export --format annotations``).

Internet videos cannot be redistributed, so a dataset is shared as its labels plus links, and
every user rebuilds the pixels (``stereourban rehydrate``). The release folder:

- ``sources.parquet``: per video the URL, title, uploader / channel, licence, yt-dlp format id,
  codec, resolution, fps, duration, byte size and sha256 of what was downloaded, its split, the
  manifest row and the probe result (JSON).
- ``clips.parquet``: per clip its span on the source clock, frame count, calibration (K, size,
  baseline, the right lens's rotation, projection and mesh digest; ``calib_json`` in full), the
  filter's kept spans and decision (``filter_json``) and the odometry's figures.
- ``frames.parquet``: per clip frame its source frame index and timestamp.
- ``poses.parquet``: every trajectory line (``file`` names the TUM file: ``<clip>.tum`` or
  ``<clip>.k.tum``), the numbers exactly as the TUM file holds them.
- ``quality.parquet``: the odometry's per-frame quality (inliers, reprojection error, events).
- ``sources.parquet``'s ``fingerprints_json``: a 64-bit difference hash of three frames of each
  source (at 1/4, 1/2 and 3/4 of its duration); rehydrate checks a re-downloaded source against them.
- ``windows.parquet``: the filter's windows with their scores and keep / drop reasons.
- ``rows/<split>-00000.parquet``: the shards' rows without images, depth or tracks
  (``LABEL_COLUMNS``).
- ``config.toml`` (the pipeline config that built it), ``dataset.json`` (the shards' record),
  ``release.json`` (version and every file's size and sha256: rehydrate refuses a damaged release)
  and ``README.md`` (the dataset card: CC-BY-4.0 for the annotations, the sources' own licences listed).
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..dataset import card
from ..dataset.schema import BY_NAME
from ..dataset.shards import SPLITS, read_dataset, shard_files
from ..geometry.poses import TUM_COLUMNS, read_tum_rows
from ..ledger import DONE, Ledger
from ..odometry.quality import read_quality
from .release import LABEL_COLUMNS, RELEASE, RELEASE_VERSION, TABLES, source_fingerprints
from ..workspace import Workspace, atomic_dir, file_sha256, read_json
from .camera_formats import ExportError


def _write(table: pa.Table, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    # byte_stream_split: smooth float columns (poses, times) compress several times better under zstd
    floats = [f.name for f in table.schema if pa.types.is_floating(f.type)]
    pq.write_table(table, path, compression="zstd", compression_level=9, use_dictionary=True,
                   use_byte_stream_split=floats or False)


def _rows(shards_dir: Path) -> dict[str, pa.Table]:
    """The shards' label columns per split, in the shards' order."""
    out: dict[str, list[pa.Table]] = {s: [] for s in SPLITS}
    for f in shard_files(shards_dir):
        t = pq.read_table(f, columns=list(LABEL_COLUMNS))
        for s in SPLITS:
            part = t.filter(pc.equal(t["split"], s))
            if part.num_rows:
                out[s].append(part)
    return {s: pa.concat_tables(v) for s, v in out.items() if v}


def _source_row(ws: Workspace, video_id: str, split: str) -> dict[str, Any]:
    info = read_json(ws.info_path(video_id))
    dl = read_json(ws.download_record(video_id))
    probe = read_json(ws.probe_path(video_id))
    manifest = (info.get("stereourban") or {}).get("manifest") or {}
    media = ws.media_path(video_id)
    return {
        "video_id": video_id, "url": dl.get("url") or manifest.get("url", ""),
        "webpage_url": info.get("webpage_url") or "", "title": info.get("title") or manifest.get("title", ""),
        "uploader": info.get("uploader") or "", "channel": info.get("channel") or "",
        "license": manifest.get("license") or info.get("license") or "", "split": split,
        "format_id": str(dl.get("format_id") or ""), "vcodec": probe.get("codec", ""),
        "width": int(probe["width"]), "height": int(probe["height"]), "fps": float(probe["fps"]),
        "duration_s": float(probe["duration_s"]), "bytes": media.stat().st_size, "sha256": file_sha256(media),
        "manifest_json": json.dumps(manifest, sort_keys=True), "probe_json": json.dumps(probe, sort_keys=True),
        # what a few frames look like: rehydrate's check that a same-size source is the same video
        "fingerprints_json": json.dumps(source_fingerprints(media, float(probe["duration_s"])), sort_keys=True),
    }


def _clip_row(ws: Workspace, clip_id: str, video_id: str, odo: dict[str, Any]) -> dict[str, Any]:
    cal = read_json(ws.clip_dir(clip_id) / "calib.json")
    fj = ws.filter_result(clip_id)
    decision = read_json(fj) if fj.is_file() else {"spans": [], "windows": []}
    R = np.asarray(cal["R_right_in_left"], float)
    mesh = (cal.get("projection") or {}).get("mesh") or {}
    rp = ws.rig_path(clip_id)
    rig = read_json(rp) if rp.is_file() else {}
    return {
        "clip_id": clip_id, "video_id": video_id, "start_s": float(cal["clip"]["start_s"]),
        "end_s": float(cal["clip"]["end_s"]), "frames": len(read_json(ws.clip_dir(clip_id) / "frames.json")["frame_index"]),
        "K": [float(v) for v in cal["K"]], "width": int(cal["width"]), "height": int(cal["height"]),
        "baseline_m": float(cal["baseline_m"]), "R_right_in_left": R.ravel().tolist(),
        "misalignment_deg": [float(v) for v in (cal.get("misalignment") or {}).get("euler_xyz_deg", [0, 0, 0])],
        "projection": (cal.get("projection") or {}).get("kind", "equirect"), "mesh_digest": mesh.get("digest", ""),
        "rate_hz": float(cal["rate_hz"]), "kept_spans": [[float(a), float(b)] for a, b in decision.get("spans", [])],
        "calib_json": json.dumps(cal, sort_keys=True), "filter_json": json.dumps(decision, sort_keys=True),
        "odometry_json": json.dumps(odo, sort_keys=True),
        # the rig's self-calibration (odometry/rig.py): how sure the clip's metric scale is
        "rig_status": str(rig.get("status", "")), "rig_yaw_deg": float(rig.get("yaw_deg") or 0.0),
        "yaw_sigma_deg": float("nan") if rig.get("yaw_sigma_deg") is None else float(rig["yaw_sigma_deg"]),
        "scale_sigma_pct": float("nan") if rig.get("scale_sigma_pct") is None else float(rig["scale_sigma_pct"]),
        "rig_json": json.dumps(rig, sort_keys=True),
    }


def _quality_records(frames: list[pd.DataFrame]) -> list[dict[str, Any]]:
    """The clips' quality CSVs as one table's records: a column that holds text in any clip (the
    ``event`` column: black spans, blurred frames) is text in all, empty where nothing happened."""
    if not frames:
        return []
    q = pd.concat(frames, ignore_index=True)
    for col in q.columns:
        if q[col].dtype == object or col == "event":
            q[col] = q[col].astype(object).where(q[col].notna(), "").astype(str)
    return q.to_dict("records")


def _windows(clip_id: str, decision: dict[str, Any]) -> list[dict[str, Any]]:
    out = []
    for w in decision.get("windows", []):
        sc = w.get("scores", {})
        q = sc.get("qwen2vl") or {}
        out.append({"clip_id": clip_id, "start_s": float(w["start_s"]), "end_s": float(w["end_s"]),
                    "keep": bool(w.get("keep")), "reason": w.get("reason", ""),
                    "speed_mps": (sc.get("motion") or {}).get("speed_mps"), "p_yes": q.get("p_yes"),
                    "crossing": q.get("crossing"), "scores_json": json.dumps(sc, sort_keys=True)})
    return out


def export_annotations(ws: Workspace, out: Path, progress: bool = False) -> dict[str, Any]:
    """Write the release of ``ws``'s shards into ``out`` (a new folder, swapped in whole); returns release.json."""
    shards_dir = ws.shards_dir()
    try:
        rec = read_dataset(shards_dir)
        rows = _rows(shards_dir)
    except FileNotFoundError:
        raise ExportError(f"{ws.root}: no shards in {shards_dir}: run `stereourban shard --manifest M --workspace "
                          f"{ws.root}` (or `stereourban run`) first") from None
    if not rows:
        raise ExportError(f"{shards_dir}: the shards hold no rows; nothing to release")
    all_rows = pa.concat_tables(rows.values())
    clip_video = dict(zip(all_rows["clip_id"].to_pylist(), all_rows["video_id"].to_pylist()))
    clips = sorted(clip_video)
    split_of = {s["video_id"]: s["split"] for s in rec.get("sources", [])}
    videos = sorted(set(clip_video.values()))
    with Ledger(ws.ledger_path) as led:
        odo = {e.item: e.figures for e in led.entries("odometry") if e.status == DONE}

    from tqdm import tqdm

    tables: dict[str, list[dict[str, Any]]] = {t: [] for t in TABLES}
    quality: list[pd.DataFrame] = []
    for v in tqdm(videos, desc="sources (sha256)", disable=not progress):
        tables["sources"].append(_source_row(ws, v, split_of.get(v, "")))
    for c in clips:
        row = _clip_row(ws, c, clip_video[c], odo.get(c, {}))
        tables["clips"].append(row)
        tables["windows"] += _windows(c, json.loads(row["filter_json"]))
        fr = read_json(ws.clip_dir(c) / "frames.json")
        tables["frames"] += [{"clip_id": c, "frame_index": int(i), "timestamp_s": float(t)}
                             for i, t in zip(fr["frame_index"], fr["timestamp_s"])]
        for tum in ws.trajectories(c):
            for r in read_tum_rows(tum):
                tables["poses"].append({"clip_id": c, "file": tum.name, **dict(zip(TUM_COLUMNS, map(float, r)))})
        qp = ws.quality_path(c)
        if qp.is_file():
            q = pd.DataFrame(read_quality(qp))
            q.insert(0, "clip_id", c)
            quality.append(q)
    tables["quality"] = _quality_records(quality)
    tracked = {p["clip_id"] for p in tables["poses"]}
    missing = [c for c in clips if c not in tracked]
    if missing:
        raise ExportError(f"{ws.root}: clips {', '.join(missing)} have rows in the shards but no trajectory in "
                          f"{ws.odometry_dir()}: the workspace changed since packing; run `stereourban run` again")

    label_schema = pa.schema([pa.field(n, BY_NAME[n].type) for n in LABEL_COLUMNS])
    with atomic_dir(Path(out)) as tmp:
        for name, recs in tables.items():
            _write(pa.Table.from_pylist(recs) if recs else pa.table({"clip_id": pa.array([], pa.string())}),
                   tmp / f"{name}.parquet")
        for s, t in rows.items():
            _write(t.select(list(LABEL_COLUMNS)).cast(label_schema), tmp / "rows" / f"{s}-00000.parquet")
        if ws.config_path.is_file():
            (tmp / "config.toml").write_text(ws.config_path.read_text())
        meta = {k: v for k, v in rec.items() if k not in ("shards", "pack_key")}
        (tmp / "dataset.json").write_text(json.dumps(meta, indent=2) + "\n")
        (tmp / "README.md").write_text(_card(meta, tables["sources"], rows))
        files = sorted(p for p in tmp.rglob("*") if p.is_file())
        release = {"release_version": RELEASE_VERSION, "created_by": "stereourban export --format annotations",
                   "name": rec.get("name", ""), "label_columns": list(LABEL_COLUMNS),
                   "counts": {s: t.num_rows for s, t in rows.items()}, "videos": len(videos), "clips": len(clips),
                   "files": {p.relative_to(tmp).as_posix(): {"bytes": p.stat().st_size, "sha256": file_sha256(p)}
                             for p in files}}
        (tmp / RELEASE).write_text(json.dumps(release, indent=2) + "\n")
    return release


def _card(meta: dict[str, Any], sources: list[dict[str, Any]], rows: dict[str, pa.Table]) -> str:
    header = {
        "license": "cc-by-4.0",
        "pretty_name": f"StereoUrban annotations: {meta.get('name', '')}",
        "task_categories": ["robotics"],
        "tags": ["stereourban", "vr180", "stereo", "navigation", "annotations-only"],
        "configs": [card.split_files([f"rows/{s}-00000.parquet" for s in rows], "rows")]
        + [{"config_name": t, "data_files": f"{t}.parquet"} for t in TABLES],
    }
    table = "\n".join(f"| {s['video_id']} | {s['split']} | {s['license'] or 'unknown'} | {s['url']} | "
                      f"{s['width']}x{s['height']} @ {s['fps']:g} fps, {s['duration_s']:.1f} s | {s['format_id']} |"
                      for s in sources)
    buf = io.StringIO()
    buf.write(f"""# {header['pretty_name']}

Annotations of VR180 walking videos made with StereoUrban: trajectories (metric, on each source
video's clock), stereo calibration, filter decisions and navigation labels (waypoints, sub-goals,
arrival, scenarios). **No pixels**: the videos stay with their owners. Rebuild the images with

```bash
stereourban rehydrate --annotations THIS_FOLDER --workspace W
```

which downloads each source again, checks it is the same video (resolution, fps, duration; the
sha256 where the bytes match) and rebuilds clips, rectified pairs and shards from the released
calibration and poses: the label columns come out byte-identical to `rows/`.

The annotations are licensed CC-BY-4.0. The videos are not part of this release and keep their
own licences:

| video | split | licence | URL | stream | yt-dlp format |
| --- | --- | --- | --- | --- | --- |
{table}

## Tables

- `rows` (splits train / validation / test): {', '.join(f'`{c}`' for c in LABEL_COLUMNS)}.
- `sources`, `clips`, `frames`, `poses`, `quality`, `windows`: see StereoUrban's README, "Release and exchange".
""")
    return card.render(header, buf.getvalue())
