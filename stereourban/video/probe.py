"""Probe a media file: container facts, VR180 layout and projection, and a content check.

The layout comes from (in order) the manifest's ``layout``, the spherical metadata (MP4
st3d/sv3d boxes, Matroska StereoMode/Projection elements, or FFmpeg's frame side data), or the
content itself. The projection comes from the manifest's ``projection`` (with ``fov_deg`` for a
fisheye), the metadata (equirect with its crop bounds, or a mesh: ``video/mesh.py``), or is
assumed equirect 180 x 180. Whatever decides them, the content must agree: the two eyes of a
stereo frame are two views of one scene (one picture twice, or two unrelated pictures, are
refused), and an eye that is an image circle on black is a fisheye, never an equirect eye
(and the other way round): what cannot be placed is refused, never guessed.
"""

from __future__ import annotations

import math
import struct
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import mesh as meshmod
from . import stereo_modes
from .content import NoLayout, detect_layout, image_circles, split_eyes, stereo_evidence
from .eyes import eye_rects, mesh_eyes, read_metadata
from .matroska import MatroskaError

__all__ = ["Broken", "ProbeResult", "Refused", "eye_rects", "probe", "summarise"]


class Refused(Exception):
    """Valid media that is not usable VR180 stereo (mono, flat, unsupported projection)."""


class Broken(Exception):
    """A file that cannot be read as media (empty, truncated, corrupt)."""


@dataclass
class ProbeResult:
    container: str
    codec: str
    width: int
    height: int
    fps: float
    duration_s: float
    frames: int
    bytes: int
    has_audio: bool
    layout: str  # sbs, rl, tb, custom (a mesh per eye)
    layout_source: str  # manifest, metadata, content
    projection: str  # equirect, fisheye, mesh
    projection_source: str  # metadata (mp4 boxes / webm elements), manifest, assumed
    eye_width: int
    eye_height: int
    eye_hfov_deg: float
    eye_vfov_deg: float
    pix_fmt: str = ""
    bit_depth: int = 8
    stereo_mode: str | None = None  # as the metadata says (st3d / StereoMode), None without
    fisheye_fov_deg: float | None = None
    mesh: dict[str, Any] | None = None  # kind (equirect-lattice, fisheye, mesh), coverage, size, digest
    pose_ypr_deg: list[float] | None = None  # the projection's pose (prhd / ProjectionPose*)
    eye_offset_deg: list[float] | None = None  # equirect: the crop centre's yaw (right) and pitch (up)
    eye_rects: list[list[int]] = field(default_factory=list)  # (x, y, w, h) of the left and right eye
    metadata: dict[str, Any] = field(default_factory=dict)
    content: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _side_data_metadata(frame) -> dict[str, Any]:
    """Stereo/spherical info from FFmpeg frame side data (AVStereo3D / AVSphericalMapping)."""
    out: dict[str, Any] = {}
    for key, value in frame.side_data.items():
        name = str(key).split(".")[-1]
        raw = bytes(value)
        if name == "STEREO3D" and len(raw) >= 8:
            typ, flags = struct.unpack("<ii", raw[:8])
            mode = stereo_modes.AVSTEREO3D.get(typ)
            if mode == "sbs" and flags & 1:
                mode = "rl"
            out["stereo"] = mode or f"unsupported(type {typ})"
        elif name == "SPHERICAL" and len(raw) >= 32:
            proj = struct.unpack("<I", raw[:4])[0]
            out["projection"] = {0: "equirect", 1: "cubemap", 2: "equirect", 5: "fisheye"}.get(proj, f"other({proj})")
            left, top, right, bottom = (v / 2**32 for v in struct.unpack("<IIII", raw[16:32]))
            if proj == 2:
                out["bounds"] = (top, bottom, left, right)
    return out


def decode_at(container, stream, t: float, tolerance_s: float) -> np.ndarray | None:
    """The frame shown at ``t`` seconds (RGB), or None if none decodes within ``tolerance_s``
    (a truncated file seeks back to the last frames it still has)."""
    import av

    shown = None
    try:
        container.seek(int(max(t, 0) / stream.time_base), stream=stream, backward=True, any_frame=False)
        for frame in container.decode(stream):
            if frame.time is not None and frame.time > t + 1e-6 and shown is not None:
                break
            shown = frame
    except (av.error.FFmpegError, OSError, ValueError):
        pass
    if shown is None or (shown.time is not None and shown.time < t - tolerance_s):
        return None
    return shown.to_ndarray(format="rgb24")


def _open(path: Path):
    """The opened container, its video stream and first decoded frame; Broken/Refused with the reason."""
    import av

    if path.stat().st_size == 0:
        raise Broken("empty file (0 bytes)")
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError, ValueError) as e:
        _refuse_bad_bounds(path)  # FFmpeg refuses such a file without saying why
        raise Broken(f"not a readable media file ({type(e).__name__}: {e})") from None
    try:
        if not container.streams.video:
            kinds = sorted({s.type for s in container.streams}) or ["none"]
            raise Refused(f"no video stream (streams: {', '.join(kinds)}): audio-only or not a video")
        vs = container.streams.video[0]
        vs.thread_type = "AUTO"
        first = None
        try:
            for frame in container.decode(vs):
                first = frame
                break
        except (av.error.FFmpegError, ValueError) as e:
            raise Broken(f"the first frame does not decode ({type(e).__name__}: {e})") from None
        if first is None:
            raise Broken("no frame decodes: truncated or corrupt")
    except BaseException:
        container.close()
        raise
    return container, vs, first


def _refuse_bad_bounds(path: Path) -> None:
    """Refused with the reason when an MP4's equirect bounds leave no field of view."""
    from .spherical import read

    try:
        info = read(path)
    except (OSError, ValueError):
        return
    if info.projection == "equirect" and info.bounds:
        _equirect(info.bounds, "metadata")


def _timing(container, vs) -> tuple[int, int, float, float]:
    """(width, height, fps, duration_s) of the video stream."""
    cc = vs.codec_context
    rate = vs.average_rate or vs.guessed_rate or vs.base_rate
    fps = float(rate) if rate else 0.0
    if vs.duration is not None and vs.time_base is not None:
        duration = float(vs.duration * vs.time_base)
    elif container.duration is not None:
        duration = container.duration / 1e6
    else:
        duration = 0.0
    if cc.width <= 0 or cc.height <= 0 or fps <= 0:
        raise Broken(f"video stream without a usable size or frame rate ({cc.width}x{cc.height} at {fps} fps)")
    return cc.width, cc.height, fps, duration


def _metadata(path: Path, container, first) -> dict[str, Any]:
    """The container's spherical metadata, else FFmpeg's frame side data."""
    try:
        meta = read_metadata(path, container.format.name)
    except MatroskaError as e:
        raise Refused(f"malformed Matroska header: {e}") from None
    if meta["source"] == "none":
        sd = _side_data_metadata(first)
        if sd:
            meta.update(st3d=sd.get("stereo"), sv3d=sd.get("projection"), bounds=sd.get("bounds"), source="frame side data")
    return meta


def _layout(layout_override: str | None, meta: dict[str, Any]) -> tuple[str, str]:
    """(layout, where it came from); "" when the content must decide."""
    if layout_override:
        if layout_override == "mono":
            raise Refused("mono: the manifest says layout=mono; StereoUrban needs stereo")
        return layout_override, "manifest"
    if meta["st3d"] == "mono":
        raise Refused("mono: st3d metadata says monoscopic")
    if meta["st3d"] in ("sbs", "rl", "tb"):
        return meta["st3d"], "metadata"
    if meta["st3d"] == "custom" and meta["sv3d"] == "mesh":
        return "custom", "metadata"  # stereo-custom: two meshes say where each eye is
    if meta["st3d"] == "custom":
        raise Refused("stereo-custom without a mesh projection: nothing says where each eye is")
    if meta["st3d"]:
        raise Refused(f"stereo mode {meta['st3d']} not supported")
    return "", "content"


@dataclass
class _Projection:
    kind: str  # equirect, fisheye, mesh
    source: str
    hfov: float
    vfov: float
    fisheye_fov: float | None = None
    mesh: dict[str, Any] | None = None
    rects: list | None = None  # for a mesh: from its uv
    offset: list[float] | None = None  # equirect: (yaw right, pitch up) of the crop's centre, degrees


def _equirect(b: tuple[float, float, float, float], source: str) -> _Projection:
    """An equirect eye from its crop bounds (top, bottom, left, right); asymmetric bounds move the
    eye's centre (carried as an offset), bounds that leave no field of view are refused."""
    if not all(0.0 <= v < 1.0 for v in b) or b[0] + b[1] >= 1.0 or b[2] + b[3] >= 1.0:
        raise Refused(f"equirect crop bounds (top, bottom, left, right) {tuple(round(v, 4) for v in b)} leave no "
                      "field of view: each must be in [0, 1) and top + bottom, left + right below 1; fix the "
                      "file's metadata or set projection=equirect in the manifest")
    yaw, pitch = 180.0 * (b[2] - b[3]), 90.0 * (b[1] - b[0])
    offset = [round(yaw, 6), round(pitch, 6)] if max(abs(yaw), abs(pitch)) > 1e-6 else None
    return _Projection("equirect", source, 360.0 * (1 - b[2] - b[3]), 180.0 * (1 - b[0] - b[1]), offset=offset)


def _mesh_fov(eye) -> tuple[float, float]:
    """(horizontal, vertical) degrees a mesh eye covers along the horizon and the forward meridian."""
    a = np.radians(np.arange(-180.0, 180.0, 0.25))
    horizon = np.stack([np.sin(a), np.zeros_like(a), np.cos(a)], 1)  # OpenCV axes: z forward, y down
    e = a[np.abs(a) <= np.pi / 2]
    meridian = np.stack([np.zeros_like(e), -np.sin(e), np.cos(e)], 1)
    return 0.25 * float(eye.covers(horizon).sum()), min(180.0, 0.25 * float(eye.covers(meridian).sum()))


def _projection(meta: dict[str, Any], layout: str, layout_source: str, override: str | None, fov_deg: float | None,
                width: int, height: int) -> _Projection:
    """How each eye's pixels map to directions; Refused when it is unsupported or malformed."""
    if override == "fisheye":
        if not fov_deg:
            raise Refused("projection=fisheye needs fov_deg in the manifest (the lens's field of view, e.g. 190)")
        return _Projection("fisheye", "manifest", fov_deg, fov_deg, fisheye_fov=fov_deg)
    if override == "equirect":
        b = meta["bounds"] if meta["sv3d"] == "equirect" and meta["bounds"] else (0.0, 0.0, 0.25, 0.25)
        return _equirect(b, "manifest")
    where = "metadata"  # which container structure said it: metadata["source"]
    if meta.get("error"):
        raise Refused(f"{meta['source']}: {meta['error']}")
    if meta["sv3d"] == "flat":
        raise Refused("V1 spherical metadata says Spherical=false: a flat (3D) film, not VR180; set layout and "
                      "projection=equirect in the manifest only if it really is 180-degree footage")
    if meta["sv3d"] == "mesh":
        try:
            eyes, meshes = mesh_eyes(meta["private"], meta["st3d"] or layout, width, height)
        except meshmod.MeshError as e:
            raise Refused(f"mesh projection: {e}") from None
        info = meshmod.describe(meshes[0])
        info.update(meshes=len(meshes), digest=meshmod.digest(meta["private"]), bytes=len(meta["private"]),
                    encoding=meta["private"][8:12].decode("ascii", "replace").strip())
        if info["kind"] == "fisheye":
            hfov = vfov = info["fov_deg"]
        else:
            hfov, vfov = _mesh_fov(eyes[0][0])  # measured: a mesh's vertex extremes say little of its coverage
            info.update(hfov_deg=hfov, vfov_deg=vfov)
        return _Projection("mesh", where, hfov, vfov, fisheye_fov=info.get("fov_deg"), mesh=info,
                           rects=[list(r) for _, r in eyes])
    if meta["sv3d"] and meta["sv3d"].startswith("unknown("):
        raise Refused(f"unknown projection in the {meta['source']}: {meta['sv3d'][8:-1]} (StereoUrban reads equi, "
                      "mshp/ytmp meshes and fisheye via the manifest)")
    if meta["sv3d"] in ("cubemap", "fisheye") or (meta["sv3d"] and meta["sv3d"] != "equirect"):
        raise Refused(f"{meta['sv3d']} projection not supported")
    if meta["sv3d"] == "equirect":
        return _equirect(meta["bounds"] or (0.0, 0.0, 0.0, 0.0), where)
    if layout_source == "manifest":
        return _Projection("equirect", "assumed (manifest layout, no sv3d)", 180.0, 180.0)
    if meta["st3d"]:
        raise Refused("stereo metadata but no projection (sv3d): a flat 3D video, not VR180; "
                      "set layout in the manifest to treat it as 180-degree equirect")
    return _Projection("equirect", "assumed (no metadata)", 180.0, 180.0)


def _check_circles(frames: list[np.ndarray], rects, proj: _Projection) -> dict[str, Any]:
    """Equirect eyes fill their rectangle; fisheye eyes are image circles on black. A source whose
    eyes contradict its projection is refused (a mesh says itself where its image is)."""
    circles, ev = image_circles(frames, rects)
    if proj.kind == "equirect" and circles:
        said = "the metadata says equirect" if proj.source.startswith("metadata") else (
            "the manifest says equirect" if proj.source == "manifest" else "there is no projection metadata")
        raise Refused(f"{said}, but each eye is an image circle on black (corners p90 {ev['corner_p90']:.0f}, "
                      f"inside the circle {ev['ring_mean']:.0f}): a dual-fisheye file; set projection=fisheye and "
                      "fov_deg in the manifest")
    if proj.kind == "fisheye" and not circles:
        raise Refused(f"the manifest says fisheye, but the eyes are no image circles (their corners hold picture: "
                      f"p90 {ev['corner_p90']:.0f}): an equirect file? drop the projection override")
    return {"image_circles": circles, **{f"circle_{k}": v for k, v in ev.items()}}


def _frames_across(container, vs, first, duration: float, fps: float, n: int) -> list[np.ndarray]:
    """RGB frames spread over the file (the first included); Broken if the file is truncated."""
    times = [duration * (i + 0.5) / n for i in range(n)] if duration > 0 else [0.0]
    frames = [first.to_ndarray(format="rgb24")]
    tol = max(2.5 / fps, 0.5)
    for t in times[1:]:
        img = decode_at(container, vs, t, tol)
        if img is None:
            raise Broken(f"truncated or corrupt: no frame decodes at {t:.1f} s of {duration:.1f} s")
        frames.append(img)
    last_t = max(0.0, duration - 1.0 / fps * 2)
    if duration > 0 and decode_at(container, vs, last_t, tol) is None:
        raise Broken(f"truncated: no frame decodes near the end ({last_t:.1f} s of {duration:.1f} s)")
    return frames


def _check_content(frames: list[np.ndarray], rects, layout: str, said: str, mono_max_parallax: float,
                   min_match_ratio: float) -> dict[str, Any]:
    """The stereo evidence of the halves (medians over the frames); Refused when they are one
    picture twice, unrelated pictures, or not two views of one scene."""
    ev = [stereo_evidence(*split_eyes(f, rects)) for f in frames]
    content = {k: float(np.median([e[k] for e in ev])) for k in ev[0]}
    content["frames_checked"] = len(frames)
    if content["parallax_ratio"] < mono_max_parallax:
        raise Refused(f"mono: both halves identical (parallax ratio {content['parallax_ratio']:.2f} < "
                      f"{mono_max_parallax:g}, p90 |dx| {content['dx_p90_px']:.2f} px): "
                      "a monoscopic video in a stereo frame")
    if content["hist_corr"] < 0.5:
        raise Refused(f"{said}the {layout} halves are two unrelated pictures: their colours differ "
                      f"(histogram correlation {content['hist_corr']:.2f})")
    if content["features"] >= 30 and content["stereo_match_ratio"] < min_match_ratio:
        raise Refused(f"{said}the {layout} halves are not two views of one scene: only "
                      f"{100 * content['stereo_match_ratio']:.0f}% of features match with a stereo shift "
                      f"(need {100 * min_match_ratio:.0f}%)")
    return content


def _bit_depth(vs) -> tuple[str, int]:
    fmt = vs.codec_context.pix_fmt or ""
    depth = 10 if "10" in fmt else 12 if "12" in fmt else 16 if "16" in fmt else 8
    return fmt, depth


def probe(path: str | Path, layout_override: str | None = None, check_frames: int = 4, min_eye_px: int = 256,
          mono_max_parallax: float = 1.2, min_match_ratio: float = 0.15, projection_override: str | None = None,
          fov_deg: float | None = None) -> ProbeResult:
    """Probe ``path``. Raises Broken (unreadable) or Refused (not usable VR180 stereo) with the reason."""
    path = Path(path)
    container, vs, first = _open(path)
    with container:
        width, height, fps, duration = _timing(container, vs)
        meta = _metadata(path, container, first)
        layout, layout_source = _layout(layout_override, meta)
        frames = _frames_across(container, vs, first, duration, fps, max(1, check_frames))
        if not layout and meta["sv3d"] == "mesh":
            layout, layout_source = "custom", "metadata"
        if not layout:
            try:
                layout = detect_layout(frames, width, height, mono_max_parallax, min_match_ratio)
            except NoLayout as e:
                raise Refused(str(e)) from None
        proj = _projection(meta, layout, layout_source, projection_override, fov_deg, width, height)
        rects = proj.rects or [list(r) for r in eye_rects(layout, width, height)]
        said = (f"metadata says {meta['st3d']} {meta['sv3d'] or 'no projection'} {proj.hfov:g}x{proj.vfov:g} deg, but "
                if meta["st3d"] else "")
        content = _check_content(frames, rects, layout, said, mono_max_parallax, min_match_ratio)
        if proj.kind != "mesh":
            content.update(_check_circles(frames, rects, proj))
        ew, eh = rects[0][2], rects[0][3]
        if min(ew, eh) < min_eye_px:
            raise Refused(f"eye too small: {ew}x{eh} px (minimum {min_eye_px})")
        frames_est = int(vs.frames) if vs.frames else int(round(duration * fps))
        pix_fmt, depth = _bit_depth(vs)
        return ProbeResult(
            container=container.format.name, codec=vs.codec_context.name, width=width, height=height, fps=fps,
            duration_s=duration, frames=frames_est, bytes=path.stat().st_size, has_audio=bool(container.streams.audio),
            layout=layout, layout_source=layout_source, projection=proj.kind, projection_source=proj.source,
            eye_width=ew, eye_height=eh, eye_hfov_deg=proj.hfov, eye_vfov_deg=proj.vfov, pix_fmt=pix_fmt,
            bit_depth=depth, stereo_mode=meta["st3d"], fisheye_fov_deg=proj.fisheye_fov, mesh=proj.mesh,
            pose_ypr_deg=list(meta["pose"]) if meta["pose"] else None, eye_offset_deg=proj.offset, eye_rects=rects,
            metadata={k: v for k, v in meta.items() if k != "private"}, content=content)


def summarise(p: ProbeResult) -> dict[str, Any]:
    """Key figures for the ledger."""
    kind = p.projection if p.projection != "mesh" else f"mesh:{(p.mesh or {}).get('kind', 'mesh')}"
    return {"layout": p.layout, "layout_source": p.layout_source, "eye": f"{p.eye_width}x{p.eye_height}",
            "fov_deg": f"{p.eye_hfov_deg:g}x{p.eye_vfov_deg:g}", "fps": round(p.fps, 3),
            "duration_s": round(p.duration_s, 3), "codec": p.codec, "size": f"{p.width}x{p.height}",
            "container": p.container.split(",")[0], "bit_depth": p.bit_depth, "projection": kind,
            "projection_source": p.projection_source, "stereo_mode": p.stereo_mode,
            "stereo_match_ratio": round(p.content.get("stereo_match_ratio", math.nan), 3),
            **({"metadata_conflict": p.metadata["conflict"]} if p.metadata.get("conflict") else {})}
