"""Typed pipeline configuration: dataclasses loaded from TOML and saved next to outputs.

A pipeline file (``pipelines/*.toml``) has one table per stage. Every key is checked:
an unknown key or a value of the wrong type is an error naming the key, never ignored.
"""

from __future__ import annotations

import dataclasses
import difflib
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w


class ConfigError(ValueError):
    """A pipeline config that cannot be used; the message names the file and key."""


@dataclass
class RayResources:
    """What one task of a stage asks Ray for (`--executor ray`)."""

    num_cpus: float = 1.0
    num_gpus: float = 0.0
    memory_gb: float = 0.0  # 0: no memory reservation
    max_retries: int = 1  # re-runs of a task whose worker died (an exception is never retried)


@dataclass
class RayConfig:
    """The Ray executor: cluster address and per-stage resources (README "Run on a cluster")."""

    address: str = ""  # "" starts a local Ray; "auto" joins the running cluster; "ray://host:10001"
    actors: int = 2  # actor pool size for the model-backed stages (weights load once per actor)
    default: RayResources = field(default_factory=RayResources)  # stages without a table of their own
    download: RayResources = field(default_factory=RayResources)
    probe: RayResources = field(default_factory=RayResources)
    rectify: RayResources = field(default_factory=RayResources)
    filter: RayResources = field(default_factory=RayResources)  # give it num_gpus = 1 for the Qwen2-VL scorer
    odometry: RayResources = field(default_factory=RayResources)
    shard: RayResources = field(default_factory=RayResources)


@dataclass
class ExecutorConfig:
    """How per-item stage work is run."""

    jobs: int = 1  # worker processes of the local executor; 1 runs in-process
    progress: bool = True  # progress bars on stderr
    kind: str = "local"  # local or ray (--executor overrides)
    ray: RayConfig = field(default_factory=RayConfig)


@dataclass
class DownloadConfig:
    """yt-dlp options for fetching sources (used as a library, never as a shell command)."""

    max_height: int = 2160  # resolution cap for the video stream
    audio: bool = False  # video only unless asked: the pipeline never uses sound
    player_clients: list[str] = field(default_factory=lambda: ["android_vr"])  # YouTube: stereo VR180 formats
    format: str = ""  # a full yt-dlp format spec overrides the default selection
    rate_limit: str = ""  # e.g. "5M" (bytes/s); empty = unlimited
    cookies_file: str = ""
    proxy: str = ""
    retries: int = 3  # attempts for transient errors (network, 5xx)
    backoff_s: float = 2.0  # first retry delay, doubled each time
    socket_timeout_s: float = 30.0
    link_local: bool = True  # hard-link local files when possible, else copy; never move


@dataclass
class ProbeConfig:
    """Layout detection and the stereo content check."""

    check_frames: int = 4  # frames sampled across the file for the content check
    min_eye_px: int = 256  # smaller eyes are refused
    mono_max_parallax: float = 1.2  # |L-R| relative to the image's 1-px texture; below: one picture twice
    min_match_ratio: float = 0.15  # fraction of left features matched in the right half with a stereo-like shift


@dataclass
class RectifyConfig:
    """Clips and rectified pinhole views (see stages/rectify.py)."""

    clip_s: float = 60.0  # clip length
    min_clip_s: float = 10.0  # a shorter remainder joins the previous clip; a shorter video is dropped
    rate_hz: float = 10.0  # frames sampled per second for odometry (source frames nearest these times)
    width: int = 640
    height: int = 480
    hfov_deg: float = 90.0  # horizontal field of view of the pinhole views; square pixels, centred
    codec: str = "h264"  # rectified pairs: h264 (x264, rectified.mp4) or ffvhuff (lossless, fastest, rectified.avi)
    crf: int = 12  # h264 only: x264 quality (lower = better; 12 is near-lossless luma: PSNR ~50 dB)
    preset: str = "ultrafast"  # h264 only: x264 preset (encoding must not slow the stage below the decode floor)
    estimate_misalignment: bool = True  # fit the right lens's rotation per clip (else assume none)
    estimate_frames: int = 8  # at most this many keyframes feed the fit (2 already give ~0.005 deg)
    estimate_points: int = 600  # features matched per estimation frame
    min_estimate_frames: int = 6  # seek-decode more frames when the clip has fewer keyframes
    residual_frames: int = 10  # rectified pairs checked for residual vertical disparity
    max_residual_dy_px: float = 1.0  # p90 of |dy| above this fails the clip
    max_missing_frac: float = 0.1  # more sampled frames missing than this (gaps, early end) fails the clip
    preview: bool = False  # write preview.png (epipolar lines) and anaglyph.png per clip


@dataclass
class MotionFilterConfig:
    """The cheap motion check (filters/motion.py). Changing only thresholds re-decides from cache."""

    rate_hz: float = 2.0  # frame pairs per second; a pair spans 1 / rate_hz seconds
    min_speed_mps: float = 0.5  # median walking speed of a window
    min_forward: float = 0.5  # median share of the motion along the view direction
    min_tracked: float = 0.5  # share of frame pairs that must track


@dataclass
class Qwen2VLFilterConfig:
    """The Qwen2-VL scorer (filters/qwen2vl.py); only runs when "qwen2vl" is in filter.scorers."""

    model: str = "Qwen/Qwen2-VL-2B-Instruct"  # hub id (from the local HF cache) or a local folder
    dtype: str = "auto"  # auto (bfloat16 on GPU, float32 on CPU), float32, bfloat16, float16
    device: str = "auto"  # auto, cpu, cuda, cuda:1, ...
    frames: int = 4  # frames per window, as separate images
    max_pixels: int = 200704  # per frame, after resizing (256 * 28 * 28)
    threshold: float = 0.5  # P(yes) to keep a window
    batch_size: int = 4  # windows per forward pass
    questions: list[str] = field(default_factory=lambda: ["crossing", "crowd"])  # scenario questions stored too


@dataclass
class FilterConfig:
    """Which clip windows are egocentric forward walking; the kept spans go on to odometry."""

    window_s: float = 10.0  # decision windows; a remainder under half a window joins the last one
    scorers: list[str] = field(default_factory=lambda: ["motion"])  # the cascade, in order: motion, qwen2vl
    min_span_s: float = 10.0  # kept spans shorter than this are dropped (the label horizon is 10 s)
    motion: MotionFilterConfig = field(default_factory=MotionFilterConfig)
    qwen2vl: Qwen2VLFilterConfig = field(default_factory=Qwen2VLFilterConfig)


@dataclass
class OdometryConfig:
    """Metric trajectories of the kept spans (stages/odometry.py, odometry/stereo_vo.py)."""

    method: str = "stereo-vo"  # stereo-vo (OpenCV) or colmap (pycolmap SfM with the stereo rig)
    fallback: str = "colmap"  # when stereo-vo keeps no segment of a clip: colmap, or none
    colmap_rate_hz: float = 5.0  # frames per second the colmap method reconstructs
    colmap_max_features: int = 2048  # SIFT features per image
    min_segment_s: float = 10.0  # shorter tracked segments are dropped (the label horizon)
    black_max_mean: float = 8.0  # a left view darker than this (mean, 8-bit) is no data: the segment ends
    frozen_max_diff: float = 0.3  # mean |difference| to the previous frame below this: frozen video, ends
    features: int = 800  # target number of tracked features, spread over an 8 x 6 grid
    min_disparity_px: float = 1.0  # stereo points nearer than f * B / this only
    pnp_reproj_px: float = 1.5  # RANSAC inlier threshold
    min_inliers: int = 30  # fewer PnP inliers: tracking lost, the segment ends
    min_inlier_ratio: float = 0.3
    keyframe_every: int = 3  # frames between keyframes (at most); each keyframe runs the BA
    keyframe_min_tracked: int = 250  # or when fewer tracks are left
    bundle_adjustment: bool = True  # windowed stereo BA of the recent keyframes (odometry/ba.py)
    ba_window: int = 6  # keyframes in the window (the oldest is held fixed)


@dataclass
class PeopleConfig:
    """The person detector behind the crowd and proximity tags (dataset/people.py)."""

    detector: str = "hog"  # hog (built into OpenCV), torchvision (needs torchvision and local weights)
    weights: str = ""  # torchvision: a local fasterrcnn_resnet50_fpn state dict; nothing is downloaded
    hit_threshold: float = 0.0  # HOG SVM margin; higher = fewer, surer detections
    win_stride: int = 4  # HOG window step, px
    scale: float = 1.05  # HOG image pyramid step
    min_score: float = 0.5  # torchvision detection score
    crowd_min: int = 6  # 'crowd' from this many people (the reference: more than 5)
    proximity_area_px: float = 40000.0  # 'proximity': a box larger than this at 640x360, scaled with the image


@dataclass
class ShardConfig:
    """Labels and Parquet shards (stages/shard.py, dataset/)."""

    rate_hz: float = 1.0  # label rate: context frames and waypoints are 1 / rate_hz apart (the paper: 1 Hz)
    stride_s: float = 0.0  # time between rows; 0 = one label step
    context: int = 5  # N: context frames and positions (the current one last)
    horizon: int = 5  # H: future waypoints
    arrival: str = "time"  # time: the reference code's rule; distance: the paper's text (within r in K steps)
    arrived_prob: float = 0.3  # time rule: share of arrived targets
    arrived_steps: list[int] = field(default_factory=lambda: [6, 11])  # time rule: arrived target, steps ahead
    far_steps: list[int] = field(default_factory=lambda: [11, 50])  # time rule: not arrived, steps ahead (capped)
    arrive_radius_m: float = 5.0  # distance rule: r
    arrive_within: int = 5  # distance rule: K
    target_steps: list[int] = field(default_factory=lambda: [1, 50])  # distance rule: target steps ahead
    seed: int = 0  # targets and hash splits depend only on (seed, clip, frame) / (seed, video)
    up: str = "auto"  # gravity estimate: auto (camera down axis, walking direction removed), camera
    turn_deg: float = 20.0  # 'turn': the H-th waypoint this far off the heading
    detour_deg: float = 45.0  # 'detour': this much between the H-th waypoint and the target
    jpeg_quality: int = 90
    depth: bool = True  # stereo depth maps (SGBM) of the N context frames
    depth_width: int = 160  # stored depth width (height by aspect)
    depth_max_m: float = 60.0
    depth_min_disparity_px: float = 1.0  # smaller disparities are invalid (about 20 m at 6 cm and fx = 320)
    depth_disparities: int = 64  # SGBM search range, px (multiple of 16)
    tracks: bool = True  # point tracks over the context window
    track_grid: list[int] = field(default_factory=lambda: [16, 12])  # columns, rows of the query grid
    splits: list[float] = field(default_factory=lambda: [0.8, 0.1, 0.1])  # train, val, test by video (hashed)
    val_videos: list[str] = field(default_factory=list)  # named videos go to val / test whatever the hash says
    test_videos: list[str] = field(default_factory=list)
    target_mb: float = 256.0  # shard size
    row_group_rows: int = 16  # rows per Parquet row group: a random read decodes one group
    compression_level: int = 3  # zstd level
    people: PeopleConfig = field(default_factory=PeopleConfig)


@dataclass
class PipelineConfig:
    """All stages' settings. ``name`` is informational (shown by inspect)."""

    name: str = "default"
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)
    download: DownloadConfig = field(default_factory=DownloadConfig)
    probe: ProbeConfig = field(default_factory=ProbeConfig)
    rectify: RectifyConfig = field(default_factory=RectifyConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    shard: ShardConfig = field(default_factory=ShardConfig)


def _type_ok(value: Any, tp: Any) -> bool:
    origin = typing.get_origin(tp)
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if origin is list:
        (inner,) = typing.get_args(tp)
        return isinstance(value, list) and all(_type_ok(v, inner) for v in value)
    if origin in (typing.Union, types.UnionType):
        return any(_type_ok(value, a) for a in typing.get_args(tp))
    if tp is type(None):
        return value is None
    return isinstance(value, tp)


def from_dict(cls: type, data: dict[str, Any], where: str, prefix: str = "") -> Any:
    """Build dataclass ``cls`` from ``data``, rejecting unknown keys and wrong types."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: '{prefix.rstrip('.') or '<root>'}' must be a table")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in fields:
            close = difflib.get_close_matches(key, list(fields), n=1)
            hint = f" (did you mean '{prefix}{close[0]}'?)" if close else ""
            raise ConfigError(f"{where}: unknown config key '{prefix}{key}'{hint}")
        tp = hints[key]
        if dataclasses.is_dataclass(tp):
            kwargs[key] = from_dict(tp, value, where, f"{prefix}{key}.")
        elif not _type_ok(value, tp):
            name = getattr(tp, "__name__", str(tp))
            raise ConfigError(f"{where}: '{prefix}{key}' must be {name}, got {value!r}")
        else:
            kwargs[key] = float(value) if tp is float else value
    return cls(**kwargs)


def to_dict(cfg: Any) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def load_config(path: str | Path | None) -> PipelineConfig:
    """Load a pipeline TOML; ``None`` gives the defaults."""
    if path is None:
        return PipelineConfig()
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read config: {e.strerror}") from None
    return from_dict(PipelineConfig, raw, str(path))


def dump_config(cfg: Any) -> str:
    return tomli_w.dumps(to_dict(cfg))
