"""The synthetic source's settings (``SynthConfig``): the walk, the eyes, the file and a real
camera's nuisances, each checked; what ``synth/video.py`` renders."""

from __future__ import annotations

from dataclasses import dataclass, field

from ..config import ConfigError

LAYOUTS = ("sbs", "rl", "tb", "mono", "dup")
PROJECTIONS = ("equirect", "fisheye")
METAS = ("equi", "mesh", "none")
CONTAINERS = ("mp4", "webm")
PIX_FMTS = ("yuv420p", "yuv420p10le")
RENDERER_VERSION = 2  # bump when the same config renders differently (2: jointed pedestrians, plain clothes)
PRESETS = ("walk", "crowd", "stand", "straight")


@dataclass
class SynthConfig:
    """Everything that decides a synthetic video; the same config renders the same file."""

    preset: str = "walk"  # walk (straight + right turn), crowd, stand (looking around), straight
    seconds: float = 10.0
    fps: float = 30.0
    eye_width: int = 960
    eye_height: int = 960
    layout: str = "sbs"  # sbs, rl, tb; mono (one eye) and dup (left eye twice) for refusal tests
    baseline_m: float = 0.063
    misalignment_deg: list[float] = field(default_factory=lambda: [0.25, -0.35, 0.2])  # right eye, XYZ Euler
    seed: int = 0
    speed_mps: float = 1.3
    camera_height_m: float = 1.6
    pedestrians: int = -1  # -1: the preset's default
    crf: int = 20
    gop_s: float = 2.0  # keyframe interval, like typical uploads (x264's default would be 250 frames)
    noise_sigma: float = 1.5  # sensor noise, 8-bit levels
    # rays per pixel side: n x n rays averaged over the pixel's area, as a sensor pixel integrates
    # its light (1: one ray at the centre, which aliases fine texture differently in the two eyes)
    pixel_samples: int = 1
    depth_every_s: float = 1.0  # ground-truth range maps every this many seconds (0: none)
    projection: str = "equirect"  # equirect (180 x 180 half-equirect eyes) or fisheye (equidistant, fov_deg)
    fov_deg: float = 190.0  # fisheye field of view
    meta: str = "equi"  # spherical metadata: equi (the projection's own box: an equirect crop), mesh, none
    container: str = "mp4"  # mp4 or webm (VP9 / AV1 with Matroska StereoMode and Projection)
    codec: str = "h264"  # h264, hevc, av1, vp9
    pix_fmt: str = "yuv420p"  # or yuv420p10le
    bitrate_kbps: int = 0  # a target bitrate instead of crf (a streaming re-encode's), 0: crf
    # the walk's layout (the training corpus varies these; the defaults are the sample's street)
    street_half_m: float = 8.0  # facade to centre of the main street; its road is half as wide
    turn_deg: float = 90.0  # walk / crowd: the turn into the side street, 0 = straight over its crossing
    first_straight_m: float = 0.0  # walk / crowd: metres before the side street (0: 35 % of the walk, 4-12 m)
    mirror: bool = False  # the world mirrored east-west: the side street on the left, a left turn
    detours: list[list[float]] = field(default_factory=list)  # [metres along, offset m to the right]: an obstacle on the walker's line
    pauses: list[list[float]] = field(default_factory=list)  # [start s, duration s]: the walker stops (a kerb, a light)
    # the camera's nuisances (all off by default; rig.json and exposure.csv record them)
    rolling_shutter_ms: float = 0.0  # readout: row v of each eye exposed at t + ((v + 1/2)/H - 1/2) R, both eyes together
    exposure_ms: float = 0.0  # motion blur: the mean of sub-frame renders spread over the exposure
    exposure_samples: int = 0  # sub-frame renders per frame for the blur (0: one per 2 ms, odd, at least 3)
    exposure_steps: int = 0  # auto-exposure hunting: this many gain steps of 10-30 % over the walk, each eased over 0.3 s
    white_balance_steps: int = 0  # white-balance steps: per-channel gains of up to +-6 %, eased the same way
    eye_colour: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0])  # the right eye's fixed RGB gain (beside the 3.5 % exposure gap)
    stream_mbps_4k: float = 0.0  # > 0: re-encoded as a streaming service serves it, this bitrate at 3840x2160 30 fps (scaled by pixel rate)
    stream_codec: str = "vp9"  # the re-encode's codec: vp9 or av1 (the master is ``codec`` at ``crf``)

    def validate(self) -> None:
        if self.preset not in PRESETS:
            raise ConfigError(f"unknown preset {self.preset!r} (choose from {', '.join(PRESETS)})")
        if self.layout not in LAYOUTS:
            raise ConfigError(f"unknown layout {self.layout!r} (choose from {', '.join(LAYOUTS)})")
        if self.seconds <= 0 or self.fps <= 0:
            raise ConfigError("seconds and fps must be positive")
        if not 1 <= self.pixel_samples <= 4:
            raise ConfigError(f"pixel_samples {self.pixel_samples} is outside 1-4 (rays per pixel side)")
        if self.eye_width < 16 or self.eye_height < 16 or self.eye_width % 2 or self.eye_height % 2:
            raise ConfigError("eye sizes must be even and at least 16 px (H.264 needs even sizes)")
        if len(self.misalignment_deg) != 3:
            raise ConfigError("misalignment_deg needs three angles (X, Y, Z, degrees)")
        for key, allowed in (("projection", PROJECTIONS), ("meta", METAS), ("container", CONTAINERS),
                             ("codec", ("h264", "hevc", "av1", "vp9")), ("pix_fmt", PIX_FMTS)):
            if getattr(self, key) not in allowed:
                raise ConfigError(f"unknown {key} {getattr(self, key)!r} (choose from {', '.join(allowed)})")
        if self.stream_codec not in ("vp9", "av1"):
            raise ConfigError(f"unknown stream_codec {self.stream_codec!r} (choose from vp9, av1)")
        if min(self.rolling_shutter_ms, self.exposure_ms, self.stream_mbps_4k, self.exposure_samples,
               self.exposure_steps, self.white_balance_steps) < 0:
            raise ConfigError("the nuisances (rolling_shutter_ms, exposure_ms, stream_mbps_4k, steps) cannot be negative")
        if self.exposure_ms >= 1000.0 / self.fps or self.rolling_shutter_ms >= 1000.0 / self.fps:
            raise ConfigError(f"exposure_ms and rolling_shutter_ms must be shorter than a frame ({1000.0 / self.fps:.1f} ms)")
        if len(self.eye_colour) != 3 or not all(0.5 <= g <= 2.0 for g in self.eye_colour):
            raise ConfigError("eye_colour needs three gains (R, G, B) of 0.5-2")
        if self.container == "webm" and self.codec not in ("vp9", "av1") and not self.stream_mbps_4k:
            raise ConfigError(f"a WebM holds VP9 or AV1, not {self.codec}")
        if self.projection == "fisheye" and self.meta == "equi":
            raise ConfigError("fisheye eyes have no equi box: use meta mesh (a fisheye mesh) or none")
        if self.projection == "fisheye" and not 120 <= self.fov_deg <= 250:
            raise ConfigError(f"fov_deg {self.fov_deg} is outside 120-250 degrees")
        if self.turn_deg not in (0.0, 90.0):
            raise ConfigError(f"turn_deg {self.turn_deg}: the street has a side street at 90 degrees (90) or a crossing (0)")
        if not 5.0 <= self.street_half_m <= 14.0:
            raise ConfigError(f"street_half_m {self.street_half_m} is outside 5-14 m")
        for key, pairs in (("detours", self.detours), ("pauses", self.pauses)):
            if any(len(p) != 2 for p in pairs):
                raise ConfigError(f"{key}: each entry is a pair of numbers")
        if any(not 0.3 <= abs(off) <= 1.2 for _, off in self.detours):
            raise ConfigError("detours: an offset of 0.3-1.2 m each (the walker stays on the sidewalk)")

    @property
    def sub_frame(self) -> bool:
        """Whether frames are rendered from sub-frame poses (a rolling shutter, an exposure)."""
        return self.rolling_shutter_ms > 0 or self.exposure_ms > 0

    @property
    def blur_samples(self) -> int:
        if self.exposure_ms <= 0:
            return 1
        return self.exposure_samples or max(3, int(round(self.exposure_ms / 2)) | 1)

    @property
    def stream_kbps(self) -> int:
        """The re-encode's bitrate: ``stream_mbps_4k`` per 3840 x 2160 x 30 pixels a second."""
        w, h = self.frame_size
        return int(round(self.stream_mbps_4k * 1000 * (w * h * self.fps) / (3840 * 2160 * 30)))

    @property
    def n_frames(self) -> int:
        return int(round(self.seconds * self.fps))

    @property
    def frame_size(self) -> tuple[int, int]:
        """(width, height) of the encoded frame."""
        w, h = self.eye_width, self.eye_height
        if self.layout in ("sbs", "rl", "dup"):
            return 2 * w, h
        if self.layout == "tb":
            return w, 2 * h
        return w, h


def preset_defaults(preset: str) -> dict:
    return {"crowd": {"pedestrians": 28}, "stand": {"pedestrians": 6}}.get(preset, {"pedestrians": 6})
