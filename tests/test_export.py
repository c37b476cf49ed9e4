"""Exports into the formats other tools read, read back by those tools' own readers."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from stereourban.export.camera_formats import ExportError, export
from stereourban.geometry.poses import make_pose, read_tum, rot_xyz_deg, write_tum
from stereourban.workspace import Workspace


@pytest.fixture
def ws(tmp_path):
    """A workspace holding one clip's calibration and a two-segment trajectory (what odometry writes)."""
    w = Workspace(tmp_path / "ws")
    clip = w.clip_dir("v-c000")
    clip.mkdir(parents=True)
    (clip / "rectified.mp4").write_bytes(b"\0")
    (clip / "calib.json").write_text(json.dumps({"K": [320.0, 320.0, 319.5, 239.5], "width": 640, "height": 480,
                                                 "baseline_m": 0.063}))
    (clip / "frames.json").write_text(json.dumps({"frame_index": [0, 3], "timestamp_s": [0.0, 0.1]}))
    t = np.arange(20) / 10.0 + 4.0
    poses = np.stack([make_pose(rot_xyz_deg([0, 3 * k, 0]), np.array([0.1 * k, 0.0, 1.3 * k / 10])) for k in range(20)])
    poses = make_pose(rot_xyz_deg([5, 20, 0]), np.array([2.0, 1.0, 0.5]))[None] @ poses  # not at the origin
    for k in (1, 2):
        write_tum(w.trajectory("v-c000", k), t, poses)
    return w


def test_kitti_poses_start_at_the_origin_and_match_the_tum_trajectory(ws, tmp_path):
    from evo.tools import file_interface

    export(ws, "kitti", tmp_path / "kitti")
    seg = tmp_path / "kitti" / "v-c000.1"
    kitti = file_interface.read_kitti_poses_file(str(seg / "poses.txt"))  # evo's own reader
    t, poses = read_tum(ws.trajectory("v-c000", 1))
    rel = np.linalg.inv(poses[0])[None] @ poses
    assert np.allclose(np.stack(kitti.poses_se3), rel, atol=1e-9)
    assert np.allclose(kitti.poses_se3[0], np.eye(4))
    assert np.allclose(np.loadtxt(seg / "times.txt"), t)
    calib = {ln.split(":")[0]: np.array(ln.split(":")[1].split(), float).reshape(3, 4)
             for ln in (seg / "calib.txt").read_text().splitlines()}
    assert calib["P0"][0, 0] == 320.0 and calib["P1"][0, 3] == pytest.approx(-320.0 * 0.063)
    assert (tmp_path / "kitti" / "v-c000.2" / "poses.txt").is_file()  # one folder per segment


def test_opencv_and_ros_calibration_read_back_with_the_clip_values(ws, tmp_path):
    export(ws, "opencv", tmp_path / "cv")
    fs = cv2.FileStorage(str(tmp_path / "cv" / "v-c000.1" / "stereo.yaml"), cv2.FILE_STORAGE_READ)
    K1, K2, T, P2, Q = (fs.getNode(k).mat() for k in ("K1", "K2", "T", "P2", "Q"))
    assert np.allclose(K1, [[320, 0, 319.5], [0, 320, 239.5], [0, 0, 1]]) and np.allclose(K1, K2)
    assert np.allclose(T.ravel(), [-0.063, 0, 0]) and P2[0, 3] == pytest.approx(-320 * 0.063)
    assert np.allclose(fs.getNode("R").mat(), np.eye(3)) and np.allclose(fs.getNode("D1").mat(), 0)
    # Q reprojects a disparity to the depth f * B / d
    X = Q @ np.array([319.5, 239.5, 4.0, 1.0])
    assert X[2] / X[3] == pytest.approx(320 * 0.063 / 4.0)
    assert int(fs.getNode("image_width").real()) == 640
    fs.release()
    export(ws, "ros", tmp_path / "ros")
    import yaml

    right = yaml.safe_load((tmp_path / "ros" / "v-c000.1" / "right.yaml").read_text())
    assert right["distortion_model"] == "plumb_bob" and right["image_height"] == 480
    assert right["projection_matrix"]["data"][3] == pytest.approx(-320 * 0.063)
    assert right["camera_matrix"]["data"] == [320, 0, 319.5, 0, 320, 239.5, 0, 0, 1]


def test_exporting_a_workspace_without_trajectories_says_what_to_run(tmp_path):
    with pytest.raises(ExportError, match="no trajectories .* run `stereourban odometry"):
        export(Workspace(tmp_path / "empty"), "kitti", tmp_path / "out")
