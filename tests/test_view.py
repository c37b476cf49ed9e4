"""`stereourban view`: a clip's Rerun recording, read back with Rerun's own chunk reader."""

from __future__ import annotations

import csv
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from stereourban.cli import app
from stereourban.dataset.labels import ground_frame
from stereourban.geometry.poses import read_tum
from stereourban.report.view import read_recording, telemetry_off
from stereourban.workspace import Workspace

telemetry_off()  # Rerun's analytics setting, in a private config folder (nothing here reaches the network)


def test_the_private_rerun_config_is_removed_when_the_process_exits():
    code = ("import os; from stereourban.report.view import telemetry_off; telemetry_off(); "
            "print(os.environ['XDG_CONFIG_HOME'])")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    folder = Path(r.stdout.strip().splitlines()[-1])
    assert folder.name.startswith("stereourban-rerun-") and not folder.exists()


@pytest.fixture(scope="module")
def ws(built, tmp_path_factory):
    root = tmp_path_factory.mktemp("view") / "ws"
    shutil.copytree(built["ws"].root, root)
    return Workspace(root)


def _entities(rec: dict, suffix: str) -> dict[str, dict]:
    return {e: c for e, c in rec.items() if e.endswith(suffix)}


def test_a_clip_recording_holds_every_frame_its_poses_labels_depth_tracks_and_predictions(ws, tmp_path):
    from stereourban.policy.evaluate import write_predictions

    cid = "walk-c000"
    rows = sorted(pq.read_table(ws.part_path(cid)).to_pylist(), key=lambda r: r["timestamp_s"])
    future = np.array([np.reshape(r["future_xy"], (-1, 2)) for r in rows])
    preds = tmp_path / "pred.parquet"  # every waypoint 0.5 m off (0.3 right, 0.4 ahead)
    write_predictions(preds, {"clip_id": [cid] * len(rows), "timestamp_s": [r["timestamp_s"] for r in rows]},
                      future + [0.3, 0.4], np.full(len(rows), 0.9))
    res = CliRunner().invoke(app, ["view", "--workspace", str(ws.root), "--clip", cid, "--predictions", str(preds)])
    assert res.exit_code == 0, res.output
    path = ws.root / "view" / f"{cid}.rrd"
    assert f"open it with `rerun {path}`" in res.output
    rec = read_recording(path)

    with ws.quality_path(cid).open() as f:
        quality = list(csv.DictReader(f))
    images = [c for c in _entities(rec, "/left").values() if "EncodedImage:blob" in c]
    assert sum(len(c["EncodedImage:blob"]) for c in images) == len(quality)  # one image per odometry frame
    assert len(rec["/world/segment-1/camera/right"]["EncodedImage:blob"]) == len(quality)
    # the camera poses are the TUM file's, on the source clock
    (tum,) = ws.trajectories(cid)
    times, poses = read_tum(tum)
    cam = rec["/world/segment-1/camera"]
    assert np.allclose(cam["source"], times, atol=1e-6)
    assert np.allclose(np.concatenate(cam["Transform3D:translation"]), poses[:, :3, 3], atol=1e-9)
    mats = np.array([np.reshape(m, (3, 3)).T for (m,) in cam["Transform3D:mat3x3"]])  # Rerun is column-major
    assert np.allclose(mats, poses[:, :3, :3], atol=1e-9)
    assert len(rec["/world/segment-1/trajectory"]["LineStrips3D:strips"]) == len(times)  # the growing line
    assert rec["/world/segment-1/camera/left"]["Pinhole:image_from_camera"]  # the clip's intrinsics
    # one set of waypoints per label row, on the row's ground plane, and the depth, cloud and tracks of each
    fut = rec["/world/segment-1/labels/future"]
    assert np.allclose(fut["source"], [r["timestamp_s"] for r in rows])
    pose, up = np.reshape(rows[0]["pose"], (4, 4)), np.array(rows[0]["up"])
    assert np.allclose(np.reshape(fut["Points3D:positions"][0], (-1, 3)), pose[:3, 3] + future[0] @ ground_frame(pose, up))
    for name in ("labels/past", "labels/target", "labels/predicted", "camera/depth", "depth_points", "camera/left/tracks"):
        ent = rec[f"/world/segment-1/{name}"]
        assert len(ent["source"]) == len(rows), name
    assert len(rec["/world/segment-1/depth_points"]["Points3D:positions"][0]) > 1000
    assert len(rec["/labels/tags"]["TextLog:text"]) == len(rows)
    assert np.allclose(rec["/metrics/l2_m"]["Scalars:scalars"], 0.5, atol=1e-5)  # the per-row L2 of the predictions
    # the VO's figures as time series, and where tracking ended with its reason
    assert np.allclose(np.concatenate(rec["/quality/tracked"]["Scalars:scalars"]), [float(q["tracked"]) for q in quality])
    from stereourban.ledger import Ledger

    with Ledger(ws.ledger_path) as led:
        (odo,) = [e for e in led.entries(stage="odometry") if e.item == cid]
    stop = rec["/world/segment-1/stops"]
    assert stop["Points3D:labels"] == [[odo.figures["ends"][-1]]] and np.isclose(stop["source"][0], times[-1])
    assert np.allclose(np.reshape(stop["Points3D:positions"][0], 3), poses[-1, :3, 3])


def test_the_report_links_the_recording_and_view_says_what_to_install(ws, monkeypatch):
    runner = CliRunner()
    assert runner.invoke(app, ["view", "--workspace", str(ws.root), "--all", "--quiet"]).exit_code == 0
    assert {p.name for p in (ws.root / "view").glob("*.rrd")} == {"walk-c000.rrd", "walk2-c000.rrd"}
    assert runner.invoke(app, ["report", "--workspace", str(ws.root), "--quiet"]).exit_code == 0
    page = (ws.root / "report" / "clips" / "walk2-c000" / "index.html").read_text()
    assert "href='../../../view/walk2-c000.rrd'" in page and "rerun view/walk2-c000.rrd" in page
    res = runner.invoke(app, ["view", "--workspace", str(ws.root), "--clip", "walk-c009"])
    assert res.exit_code == 2 and "walk-c009: no rectified clip" in res.output
    monkeypatch.setitem(sys.modules, "rerun", None)  # as without the extra
    res = runner.invoke(app, ["view", "--workspace", str(ws.root), "--clip", "walk-c000"])
    assert res.exit_code == 2 and "pip install 'stereourban[view]'" in res.output
