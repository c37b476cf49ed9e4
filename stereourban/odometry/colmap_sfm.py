"""The `colmap` odometry method: pycolmap structure from motion on the clip's rectified pairs,
with the two eyes as a rig of fixed, known relative pose, so the reconstruction is metric.

Frames of the kept spans are taken at ``colmap.rate_hz`` (5 Hz by default: at 2 Hz, frames
inside a turn share too little for SIFT and get mis-registered), both eyes are written as
PNG, SIFT features are extracted (CPU; SIFT only and no loop detection: other features and
vocabulary trees would need downloads), matched sequentially with the rig's pairs expanded,
and mapped incrementally with the intrinsics and the rig held fixed (``ba_refine_*`` off):
the right camera sits at (B, 0, 0) in the left's frame with no rotation, exactly as rectify
made it. The left cameras' poses become the trajectory, re-anchored so its first frame is
the world frame (as the stereo VO's). A frame left unregistered, or a jump faster than
``max_speed_mps`` (a mis-registration), ends the segment there.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..clips import RectifiedClip
from ..config import setting
from ..geometry.poses import invert_pose


@dataclass
class ColmapSettings:
    """The pycolmap method (``[odometry.colmap]``)."""

    rate_hz: float = setting(5.0, above=0)  # frames per second it reconstructs
    max_features: int = setting(2048, at_least=64)  # SIFT features per image
    overlap: int = setting(10, at_least=1)  # sequential matching: each frame with the next 10 (and their rig partners)
    min_inliers: int = setting(60, at_least=15)  # to register a frame (COLMAP's default 30 lets turns mis-register)
    max_speed_mps: float = setting(4.0, above=0)  # faster than this between frames is a mis-registration
    threads: int = setting(2, at_least=1)  # pycolmap's worker threads


def _pick(times: np.ndarray, spans: list[list[float]], rate: float) -> list[int]:
    """Indices of frames ~1 / rate apart inside the spans."""
    out, last = [], -np.inf
    for i, t in enumerate(times):
        if any(a - 1e-6 <= t < b for a, b in spans) and t >= last + 1.0 / rate - 1e-6:
            out.append(i)
            last = t
    return out


def reconstruct(clip: RectifiedClip, spans: list[list[float]], s: ColmapSettings, work: Path | None = None
                ) -> tuple[list[dict], dict]:
    """Segments [{"t", "poses", "end"}] (camera-to-world of the left eye, first = identity) and
    figures (frames used, registered, reprojection error, seconds per step)."""
    import pycolmap

    pycolmap.logging.minloglevel = 1  # warnings and errors only: COLMAP's per-image INFO lines drown the bars
    cal, fr = clip.calib, clip.frames
    times = np.asarray(fr["timestamp_s"], float)
    picked = _pick(times, spans, s.rate_hz)
    if len(picked) < 3:
        return [], {"frames": len(picked), "registered": 0}
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-colmap-", dir=work)) if work else Path(tempfile.mkdtemp())
    figures: dict = {"frames": len(picked)}
    try:
        images = tmp / "images"
        (images / "left").mkdir(parents=True)
        (images / "right").mkdir(parents=True)
        want = set(picked)
        t0 = time.perf_counter()
        for i, (_, _, left, right) in enumerate(clip.pairs(gray=True)):
            if i > picked[-1]:
                break
            if i in want:
                cv2.imwrite(str(images / "left" / f"{i:06d}.png"), left)
                cv2.imwrite(str(images / "right" / f"{i:06d}.png"), right)
        figures["decode_s"] = round(time.perf_counter() - t0, 2)
        db = tmp / "database.db"
        fx, fy, cx, cy = cal["K"]
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "PINHOLE"
        reader.camera_params = f"{fx},{fy},{cx},{cy}"
        ext = pycolmap.FeatureExtractionOptions()
        ext.use_gpu = False
        ext.num_threads = s.threads
        ext.sift.max_num_features = s.max_features
        t0 = time.perf_counter()
        pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.PER_FOLDER, reader_options=reader,
                                  extraction_options=ext, device=pycolmap.Device.cpu)
        figures["extract_s"] = round(time.perf_counter() - t0, 2)
        rig = pycolmap.RigConfig()
        ref, other = pycolmap.RigConfigCamera(), pycolmap.RigConfigCamera()
        ref.ref_sensor, ref.image_prefix = True, "left/"
        other.image_prefix = "right/"
        other.cam_from_rig = pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), np.array([-cal["baseline_m"], 0.0, 0.0]))
        rig.cameras = [ref, other]
        database = pycolmap.Database.open(str(db))
        try:
            pycolmap.apply_rig_config([rig], database)
        finally:
            database.close()
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = s.overlap
        pairing.loop_detection = False
        pairing.expand_rig_images = True
        matching = pycolmap.FeatureMatchingOptions()
        matching.use_gpu = False
        matching.num_threads = s.threads
        t0 = time.perf_counter()
        pycolmap.match_sequential(db, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu)
        figures["match_s"] = round(time.perf_counter() - t0, 2)
        opts = pycolmap.IncrementalPipelineOptions()
        opts.ba_refine_focal_length = opts.ba_refine_principal_point = opts.ba_refine_extra_params = False
        opts.ba_refine_sensor_from_rig = False
        opts.multiple_models = False
        opts.num_threads = s.threads
        opts.random_seed = 0
        opts.mapper.abs_pose_min_num_inliers = s.min_inliers
        # a walk moves forward: COLMAP's defaults refuse forward-moving initial pairs and want 16
        # degrees of triangulation angle, which a street seen 1 s apart never gives
        opts.mapper.init_max_forward_motion = 1.0
        opts.mapper.init_min_tri_angle = 2.0
        (tmp / "sparse").mkdir()
        t0 = time.perf_counter()
        recs = pycolmap.incremental_mapping(db, images, tmp / "sparse", options=opts)
        figures["map_s"] = round(time.perf_counter() - t0, 2)
        if not recs:
            figures["registered"] = 0
            return [], figures
        rec = max(recs.values(), key=lambda r: r.num_reg_images())
        figures["reprojection_px"] = round(float(rec.compute_mean_reprojection_error()), 3)
        poses = {}
        for img in rec.images.values():
            if img.name.startswith("left/") and img.has_pose:
                T = np.eye(4)
                T[:3, :] = img.cam_from_world().matrix()
                poses[int(Path(img.name).stem)] = invert_pose(T)
        figures["registered"] = len(poses)
        return _segments(times, picked, poses, s.max_speed_mps), figures
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _segments(times: np.ndarray, picked: list[int], poses: dict[int, np.ndarray], max_speed: float) -> list[dict]:
    segs: list[dict] = []
    cur_t: list[float] = []
    cur_p: list[np.ndarray] = []

    def close(why: str) -> None:
        if len(cur_t) >= 2:
            P = np.stack(cur_p)
            P = np.einsum("ij,njk->nik", invert_pose(P[0]), P)  # the first frame is the world frame
            segs.append({"t": np.array(cur_t), "poses": P, "end": why})
        cur_t.clear()
        cur_p.clear()

    for i in picked:
        t = float(times[i])
        if i not in poses:
            close(f"frame at {t:.2f} s not registered")
            continue
        if cur_t:
            v = np.linalg.norm(poses[i][:3, 3] - cur_p[-1][:3, 3]) / max(t - cur_t[-1], 1e-6)
            if v > max_speed:
                close(f"pose jump of {v:.1f} m/s at {t:.2f} s (mis-registration)")
        cur_t.append(t)
        cur_p.append(poses[i])
    close("end of clip")
    return segs
