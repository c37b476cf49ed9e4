"""One clip as a Rerun recording (``stereourban view``): the camera moving through its depth, on the
source clock, with the labels and the policy's predictions on the ground.

Entities (each trajectory segment ``k`` in its own world frame, ``world/segment-k``; OpenCV
camera axes, metres; timelines ``source`` (the source video's clock) and ``frame`` (its frame
numbers)):

- ``world/segment-k/camera``: the left camera's pose from the TUM file, one per tracked frame;
  ``.../camera/left`` and ``.../camera/right`` (the baseline along +x) hold the pinholes of
  ``calib.json`` and the rectified images (JPEG); frames the VO could not place go to
  ``unposed/left`` and ``unposed/right``.
- ``world/segment-k/trajectory``: the path so far, a growing line, a colour per segment;
  ``world/segment-k/stops``: where tracking stopped or skipped a frame, labelled with the
  quality CSV's reason (also in the ``events`` log).
- per label row: ``.../camera/depth`` (the row's depth image, mm), ``world/segment-k/depth_points``
  (that depth as coloured points in the world), ``.../camera/left/tracks`` (the point tracks of
  the context), ``world/segment-k/labels/{past,future,target}`` (on the gravity-aligned ground
  plane of the row, at the camera's height) and ``labels/tags`` (the scenario tags, arrival);
  with predictions, ``world/segment-k/labels/predicted`` and ``metrics/{l2_m,maoe_deg}``.
- ``quality/{tracked,inliers,reproj_px}``: the VO's per-frame figures as time series.

The VO keeps no landmark file, so the depth clouds of the labelled frames stand in for its map.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..dataset.shards import read_part
from ..odometry.quality import read_quality
from ..workspace import Workspace, atomic_path
from .figures import DEPTH_RANGE_M  # the depth images' colour range: the report overlay's

INSTALL = "pip install 'stereourban[view]'"
APP_ID = "stereourban"
JPEG_QUALITY = 85
CLOUD_STRIDE = 2  # every 2nd depth pixel in x and y goes into the point cloud
SEGMENT_COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (148, 103, 189), (140, 86, 75), (227, 119, 194)]
PAST, FUTURE, TARGET, PREDICTED = (70, 130, 255), (40, 200, 90), (230, 50, 50), (230, 60, 230)


class ViewError(RuntimeError):
    """The recording cannot be written: the message names the clip or file and the reason."""


def rerun():
    """The ``rerun`` module, or a ViewError that says what to install."""
    try:
        import rerun as rr
    except ImportError as e:
        raise ViewError(f"stereourban view needs the Rerun SDK ({e}): {INSTALL}") from None
    return rr


def view_path(ws: Workspace, clip_id: str) -> Path:
    """Where ``stereourban view`` writes a clip's recording unless told (the report links it)."""
    return ws.root / "view" / f"{clip_id}.rrd"


def _quality(ws: Workspace, clip_id: str) -> list[dict[str, Any]]:
    path = ws.quality_path(clip_id)
    if not path.is_file():
        raise ViewError(f"{clip_id}: no odometry quality file {path} (run the odometry stage first)")
    return read_quality(path)


def _segments(ws: Workspace, clip_id: str) -> dict[int, dict[float, np.ndarray]]:
    """segment (1-based) -> {timestamp_s: camera-to-world pose}."""
    from ..geometry.poses import read_tum

    out = {}
    for k, path in enumerate(ws.trajectories(clip_id), start=1):
        times, poses = read_tum(path)
        out[k] = {round(float(t), 6): p for t, p in zip(times, poses)}
    return out


ROW_COLUMNS = ["timestamp_s", "frame_index", "segment", "pose", "up", "intrinsics", "left_jpeg", "past_xy", "future_xy",
               "target_xy", "arrived", "target_step", "scenarios", "depth_png", "depth_size", "tracks_xy", "tracks_vis"]


def _predictions(path: Path, clip_id: str) -> dict[float, tuple[np.ndarray, float]]:
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path, columns=["clip_id", "timestamp_s", "pred_xy", "arrived_prob"])
    except Exception as e:  # noqa: BLE001 - any unreadable file is the user's to fix; say which and why
        raise ViewError(f"{path}: not a predictions file of `stereourban evaluate --predictions` ({e})") from None
    return {round(r["timestamp_s"], 6): (np.asarray(r["pred_xy"], float).reshape(-1, 2), float(r["arrived_prob"]))
            for r in table.to_pylist() if r["clip_id"] == clip_id}


def _jpeg(rr, image: np.ndarray):
    import cv2

    ok, buf = cv2.imencode(".jpg", image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    return rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg")


def _on_ground(xy: np.ndarray, pose: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Ground-plane (x right, y forward) points of a row -> world points at the camera's height."""
    from ..dataset.labels import ground_frame

    return pose[:3, 3] + np.asarray(xy, float).reshape(-1, 2) @ ground_frame(pose, up)


def _log_row(rr, rec, row: dict[str, Any], base: str, K: np.ndarray, pred=None) -> int:
    """One label row's depth, cloud, tracks and labels; returns the number of cloud points."""
    import cv2

    from ..dataset.depth import decode_png_mm

    pose, up = np.asarray(row["pose"], float).reshape(4, 4), np.asarray(row["up"], float)
    past, future = _on_ground(row["past_xy"], pose, up), _on_ground(row["future_xy"], pose, up)
    target = _on_ground(row["target_xy"], pose, up)
    rec.log(f"{base}/labels/past", rr.LineStrips3D([past], colors=[PAST]),
            rr.Points3D(past, colors=[PAST], radii=[0.06]))
    rec.log(f"{base}/labels/future", rr.LineStrips3D([np.vstack([pose[:3, 3], future])], colors=[FUTURE]),
            rr.Points3D(future, colors=[FUTURE], radii=[0.08]))
    what = "arrived" if row["arrived"] else f"sub-goal, {row['target_step']} steps"
    rec.log(f"{base}/labels/target", rr.Points3D(target, colors=[TARGET], radii=[0.15], labels=[what]))
    tags = ", ".join(row["scenarios"]) or "no tag"
    rec.log("labels/tags", rr.TextLog(f"{tags}; {'arrived' if row['arrived'] else 'not arrived'}"))
    rec.log("labels/arrived", rr.Scalars(float(bool(row["arrived"]))))
    if pred is not None:
        from ..policy.metrics import per_sample

        xy, prob = pred
        rec.log(f"{base}/labels/predicted", rr.LineStrips3D([np.vstack([pose[:3, 3], _on_ground(xy, pose, up)])],
                                                            colors=[PREDICTED]),
                rr.Points3D(_on_ground(xy, pose, up), colors=[PREDICTED], radii=[0.08]))
        m = per_sample(xy[None], np.asarray(row["future_xy"], float).reshape(1, -1, 2), np.array([prob]),
                       np.array([row["arrived"]]))
        rec.log("metrics/l2_m", rr.Scalars(float(m["l2_m"][0])))
        if not math.isnan(m["maoe_deg"][0]):
            rec.log("metrics/maoe_deg", rr.Scalars(float(m["maoe_deg"][0])))
        rec.log("metrics/arrived_prob", rr.Scalars(prob))
    # the point tracks of the context, from the stored view's pixels to the rectified view's
    n, s = len(row["past_xy"]) // 2, K[0, 0] / float(row["intrinsics"][0])
    tracks = (np.asarray(row["tracks_xy"], float).reshape(n, -1, 2) + 0.5) * s - 0.5
    vis = np.asarray(row["tracks_vis"], bool).reshape(n, -1)
    strips = [tracks[vis[:, p], p] for p in range(tracks.shape[1]) if vis[-1, p] and vis[:, p].sum() >= 2]
    if strips:
        rec.log(f"{base}/camera/left/tracks", rr.LineStrips2D(strips, colors=[(255, 220, 0)], radii=[0.8]))
    if not row["depth_png"]:
        return 0
    depth_m = decode_png_mm(row["depth_png"][-1])  # metres; the current frame's map: the context's last
    h, w = depth_m.shape
    # as stored, millimetres (uint16); the range is in the image's own units
    rec.log(f"{base}/camera/depth", rr.DepthImage(np.round(depth_m * 1000).astype(np.uint16), meter=1000.0,
                                                  colormap="turbo", depth_range=[1000 * d for d in DEPTH_RANGE_M]))
    # the coloured cloud in the world frame, from the row's own view and intrinsics
    img = cv2.imdecode(np.frombuffer(row["left_jpeg"], np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    fx, fy, cx, cy = _depth_intrinsics(row, w, img.shape[1])
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    v, u = np.mgrid[0:h:CLOUD_STRIDE, 0:w:CLOUD_STRIDE]
    z = depth_m[v, u]
    ok = z > 0
    u, v, z = u[ok], v[ok], z[ok]
    cam = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=1)
    world = cam @ pose[:3, :3].T + pose[:3, 3]
    rec.log(f"{base}/depth_points", rr.Points3D(world, colors=img[v, u], radii=[0.03]))
    return len(world)


def _depth_intrinsics(row: dict[str, Any], width: int, image_width: int) -> tuple[float, float, float, float]:
    """The row's intrinsics (of its stored view, ``image_width`` px) at its depth maps' ``width``
    (the maps are that view, resized; OpenCV pixel centres)."""
    fx, fy, cx, cy = (float(v) for v in row["intrinsics"])
    s = width / image_width
    return fx * s, fy * s, (cx + 0.5) * s - 0.5, (cy + 0.5) * s - 0.5


def _segment_ends(ws: Workspace, clip_id: str, segments: dict[int, dict[float, np.ndarray]],
                  quality: list[dict[str, Any]]) -> dict[int, tuple[float, str]]:
    """segment -> (its last pose's time, why tracking stopped there): the first event of the
    quality CSV after it, else the odometry stage's recorded end (the clip's or its kept span's)."""
    from ..ledger import Ledger

    recorded = []
    if ws.ledger_path.is_file():
        with Ledger(ws.ledger_path) as led:
            odo = [e for e in led.entries(stage="odometry") if e.item == clip_id]
        recorded = (odo[-1].figures.get("ends") or []) if odo else []
    out = {}
    for k, poses in segments.items():
        last = max(poses)
        why = next((q["event"] for q in quality if q["timestamp_s"] > last + 1e-6 and q.get("event")), None)
        out[k] = (last, why or (recorded[-1] if recorded else "end of clip"))
    return out


def _jpeg_width(data: bytes) -> int:
    import cv2

    return int(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE).shape[1])


def write_recording(ws: Workspace, clip_id: str, out: str | Path | None = None,
                    predictions: str | Path | None = None, require_predictions: bool = True) -> dict[str, Any]:
    """Write ``clip_id``'s recording to ``out`` (default ``W/view/<clip_id>.rrd``), atomically.
    Returns what went in: frames, posed frames, label rows, predicted rows, stops, cloud points."""
    from ..clips import RectifiedClip

    rr = rerun()
    clip = RectifiedClip(ws.clip_dir(clip_id))
    if not clip.exists():
        raise ViewError(f"{clip_id}: no rectified clip in {ws.clip_dir(clip_id)} (run the stages first)")
    quality = _quality(ws, clip_id)
    segments = _segments(ws, clip_id)
    rows = read_part(ws.part_path(clip_id), ROW_COLUMNS)
    preds = _predictions(Path(predictions), clip_id) if predictions else {}
    if predictions and not preds and require_predictions:
        raise ViewError(f"{predictions}: no prediction for clip {clip_id}")
    cal = clip.calib
    fx, fy, cx, cy = cal["K"]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    size = [int(cal["width"]), int(cal["height"])]
    out = Path(out) if out else view_path(ws, clip_id)
    out.parent.mkdir(parents=True, exist_ok=True)
    by_time = {round(q["timestamp_s"], 6): q for q in quality}
    ends = _segment_ends(ws, clip_id, segments, quality)
    counts = {"frames": 0, "posed": 0, "rows": 0, "predicted": 0, "stops": 0, "cloud_points": 0}
    with atomic_path(out) as tmp:
        rec = rr.RecordingStream(APP_ID, recording_id=f"{clip_id}")
        rec.save(str(tmp))
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Y_DOWN, static=True)  # the first left camera's axes
        pinhole = rr.Pinhole(image_from_camera=K, resolution=size, camera_xyz=rr.ViewCoordinates.RDF,
                             image_plane_distance=0.5)  # both eyes' (the views are rectified)
        depth_pinhole = None
        if rows and rows[0]["depth_size"]:
            w, h = (int(v) for v in rows[0]["depth_size"])
            dfx, dfy, dcx, dcy = _depth_intrinsics(rows[0], w, _jpeg_width(rows[0]["left_jpeg"]))
            depth_pinhole = rr.Pinhole(focal_length=[dfx, dfy], principal_point=[dcx, dcy], resolution=[w, h],
                                       camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.5)
        for k in segments:
            base = f"world/segment-{k}"
            rec.log(f"{base}/camera/left", pinhole, static=True)
            rec.log(f"{base}/camera/right", rr.Transform3D(translation=[cal["baseline_m"], 0.0, 0.0]), pinhole,
                    static=True)
            if depth_pinhole is not None:
                rec.log(f"{base}/camera/depth", depth_pinhole, static=True)
        path: dict[int, list[np.ndarray]] = {k: [] for k in segments}
        # a frame's pose by its time: the quality CSV numbers every tracked run, the TUM files only
        # the kept ones, so its segment numbers can differ from theirs
        placed = {t: (k, pose) for k, poses in segments.items() for t, pose in poses.items()}
        for frame_index, t, left, right in clip.pairs():
            q = by_time.get(round(t, 6))
            if q is None:  # outside the kept spans: the VO never saw it
                continue
            rec.set_time("source", duration=t)
            rec.set_time("frame", sequence=int(frame_index))
            k, pose = placed.get(round(t, 6), (0, None))
            counts["frames"] += 1
            if q.get("event"):  # a skipped frame, or why a segment stopped
                rec.log("events", rr.TextLog(f"{t:.2f} s: {q['event']}", level=rr.TextLogLevel.WARN))
            if pose is None:
                rec.log("unposed/left", _jpeg(rr, left))
                rec.log("unposed/right", _jpeg(rr, right))
                continue
            base = f"world/segment-{k}"
            counts["posed"] += 1
            rec.log(f"{base}/camera", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
            rec.log(f"{base}/camera/left", _jpeg(rr, left))
            rec.log(f"{base}/camera/right", _jpeg(rr, right))
            path[k].append(pose[:3, 3].copy())
            colour = SEGMENT_COLOURS[(k - 1) % len(SEGMENT_COLOURS)]
            rec.log(f"{base}/trajectory", rr.LineStrips3D([np.asarray(path[k])], colors=[colour], radii=[0.03]))
            if round(t, 6) == ends[k][0]:  # the segment's last pose: where and why tracking stopped
                rec.log(f"{base}/stops", rr.Points3D([pose[:3, 3]], colors=[(220, 0, 0)], radii=[0.12],
                                                     labels=[ends[k][1]]))
                rec.log("events", rr.TextLog(f"{t:.2f} s: segment {k} ended: {ends[k][1]}", level=rr.TextLogLevel.WARN))
                counts["stops"] += 1
        for row in rows:
            t = float(row["timestamp_s"])
            rec.set_time("source", duration=t)
            rec.set_time("frame", sequence=int(row["frame_index"]))
            pred = preds.get(round(t, 6))
            counts["cloud_points"] += _log_row(rr, rec, row, f"world/segment-{row['segment']}", K, pred)
            counts["rows"] += 1
            counts["predicted"] += pred is not None
        times = [q["timestamp_s"] for q in quality]
        for name in ("tracked", "inliers", "reproj_px"):
            vals = np.array([q[name] for q in quality], float)  # typed by read_quality (NaN: nothing fitted)
            ok = np.isfinite(vals)
            if ok.any():
                rec.send_columns(f"quality/{name}", indexes=[rr.TimeColumn("source", duration=np.asarray(times)[ok])],
                                 columns=rr.Scalars.columns(scalars=vals[ok]))
        rec.send_blueprint(_layout(sorted(segments), counts["frames"] > counts["posed"], _eye(segments, rows)))
        rec.flush()
        rec.disconnect()
    counts["bytes"] = out.stat().st_size
    counts["path"] = str(out)
    return counts


def _eye(segments: dict[int, dict[float, np.ndarray]], rows: list[dict[str, Any]]):
    """Where the 3D view looks from: above and behind the first segment's path, at its middle."""
    import rerun.blueprint as rrb

    if not segments or not segments[min(segments)]:
        return None
    poses = np.array(list(segments[min(segments)].values()))
    centres = poses[:, :3, 3]
    up = np.asarray(rows[0]["up"], float) if rows else np.array([0.0, -1.0, 0.0])
    fwd = poses[0, :3, 2] - (poses[0, :3, 2] @ up) * up
    fwd /= max(np.linalg.norm(fwd), 1e-9)
    mid = centres.mean(axis=0)
    reach = max(float(np.linalg.norm(centres.max(axis=0) - centres.min(axis=0))), 4.0)
    return rrb.archetypes.EyeControls3D(position=mid - 0.8 * reach * fwd + 0.6 * reach * up, look_target=mid, eye_up=up)


def _layout(segments: list[int], unposed: bool, eye=None):
    """The viewer's layout: the walk in 3D; each segment's left, right and depth images; the
    VO's figures, the labels and metrics over time; the events and tags."""
    import rerun.blueprint as rrb

    def images(k: int):
        cam = f"/world/segment-{k}/camera"
        return rrb.Vertical(rrb.Spatial2DView(name=f"left ({k})", origin=f"{cam}/left"),
                            rrb.Spatial2DView(name=f"right ({k})", origin=f"{cam}/right"),
                            rrb.Spatial2DView(name=f"depth ({k})", origin=f"{cam}/depth"), name=f"segment {k}")

    pairs = [images(k) for k in segments]
    if unposed:
        pairs.append(rrb.Vertical(rrb.Spatial2DView(name="unposed left", origin="/unposed/left"),
                                  rrb.Spatial2DView(name="unposed right", origin="/unposed/right"), name="unposed"))
    charts = rrb.Vertical(
        rrb.TimeSeriesView(name="tracked features and inliers", contents=["/quality/tracked", "/quality/inliers"]),
        rrb.TimeSeriesView(name="reprojection error (px)", origin="/quality/reproj_px"),
        rrb.TimeSeriesView(name="arrival, L2 (m), MAOE (deg)", contents=["/labels/arrived", "/metrics/**"]),
        rrb.TextLogView(name="events and tags", contents=["/events", "/labels/tags"]))
    # the depth images stay 2D: their coloured cloud is depth_points
    walk = rrb.Spatial3DView(name="the walk", origin="/world", eye_controls=eye,
                             contents=["+ /world/**", *[f"- /world/segment-{k}/camera/depth" for k in segments]])
    return rrb.Blueprint(rrb.Horizontal(walk, pairs[0] if len(pairs) == 1 else rrb.Tabs(*pairs), charts,
                                        column_shares=[3, 1.2, 1.4]), collapse_panels=True)


def read_recording(path: str | Path) -> dict[str, dict[str, list]]:
    """A recording as plain lists, for checks: entity -> component -> values, with the entity's
    ``source`` times (seconds) under ``"source"``. Reads with Rerun's own chunk reader."""
    rerun()  # the error that says what to install
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, list]] = {}
    for chunk in RrdReader(str(path)).stream():
        batch = chunk.to_record_batch().to_pydict()
        ent = out.setdefault(chunk.entity_path, {})
        for name, values in batch.items():
            if name in ("rerun.controls.RowId", "log_time"):
                continue
            if name == "source":
                values = [v.total_seconds() for v in values]
            ent.setdefault(name, []).extend(values)
    return out


def clips_with_odometry(ws: Workspace) -> list[str]:
    """The clips the odometry stage wrote a quality file for: the ones a recording can be made of."""
    return sorted({p.name.removesuffix(".quality.csv") for p in ws.odometry_dir().glob("*.quality.csv")})


def write_all(ws: Workspace, out_dir: str | Path | None = None, predictions: str | Path | None = None,
              progress: bool = False) -> dict[str, dict[str, Any]]:
    """A recording per clip that has odometry into ``out_dir`` (default ``W/view/``): clip -> counts
    or {"error": reason}."""
    from tqdm import tqdm

    clips = clips_with_odometry(ws)
    out_dir = Path(out_dir) if out_dir else ws.root / "view"
    done: dict[str, dict[str, Any]] = {}
    for cid in tqdm(clips, desc="view", unit="clip", disable=not progress):
        try:
            done[cid] = write_recording(ws, cid, out_dir / f"{cid}.rrd", predictions, require_predictions=False)
        except ViewError as e:
            done[cid] = {"error": str(e)}
    return done


def telemetry_off() -> None:
    """Rerun's viewer and SDK ask to send usage analytics; ``rerun analytics disable`` keeps that
    setting in ``$XDG_CONFIG_HOME/rerun/analytics.json``. Our tests and scripts point that at a
    private folder with analytics off (nothing here reaches the network anyway), removed when the
    process exits (each run left one in the temporary folder)."""
    import atexit
    import json
    import shutil
    import tempfile

    root = Path(tempfile.mkdtemp(prefix="stereourban-rerun-"))
    atexit.register(shutil.rmtree, root, True)
    cfg = root / "rerun"
    cfg.mkdir(parents=True)
    (cfg / "analytics.json").write_text(json.dumps({"analytics_enabled": False, "analytics_id": "0" * 32,
                                                   "metadata": {}, "config_file_path": str(cfg / "analytics.json"),
                                                   "data_dir_path": str(cfg / "data")}))
    os.environ["XDG_CONFIG_HOME"] = str(cfg.parent)
