"""Rectifier benchmarks: ours vs py360convert.e2p and FFmpeg's v360 on the same eye and view;
the whole rectify stage vs a decode-only pass of the same clip; memory vs clip length."""

from __future__ import annotations

import time
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np


def _eye_image(size: int) -> np.ndarray:
    from stereourban.geometry.camera import Equirect
    from stereourban.synth.render import Renderer
    from stereourban.synth.video import SynthConfig, make_scene, trajectory

    cfg = SynthConfig(seconds=1.0)
    scene, _ = make_scene(cfg)
    _, left, _ = trajectory(cfg)
    small = Renderer(scene).render(Equirect(960, 960), left[0], 0.0)[0]
    img = (np.clip(small, 0, 1) * 255).astype(np.uint8)
    return cv2.resize(img, (size, size), interpolation=cv2.INTER_CUBIC) if size != 960 else img


def _timeit(fn, reps: int, warm_s: float = 0.3) -> float:
    """ms per call, after ``warm_s`` of warm-up calls (thread pools wake, caches fill: the first
    hundred OpenCV remaps here run 40 % slower than the rest)."""
    t0 = time.perf_counter()
    fn()
    while time.perf_counter() - t0 < warm_s:
        fn()
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t0) / reps * 1000


def _v360(frame, hfov: float, vfov: float, out_w: int, out_h: int):
    """FFmpeg's v360 (half equirect -> flat, bilinear) on ``frame``'s size and pixel format: a
    callable that pushes the frame and pulls the view."""
    import av

    graph = av.filter.Graph()
    src = graph.add_buffer(width=frame.width, height=frame.height, format=frame.format.name, time_base=Fraction(1, 30))
    v360 = graph.add("v360", f"input=hequirect:output=flat:h_fov={hfov}:v_fov={vfov:.4f}:w={out_w}:h={out_h}:interp=linear")
    sink = graph.add("buffersink")
    src.link_to(v360)
    v360.link_to(sink)
    graph.configure()

    def run():
        graph.push(frame)
        return graph.pull()

    return run


def per_eye_yuv(eye_px: int, out_w: int, out_h: int, hfov: float = 90.0) -> dict:
    """The same comparison in the decoder's own format, yuv420p, which is what the stage remaps
    (and what v360 filters when FFmpeg runs it on a decoded video): luma at full size, chroma at
    half size, for ours (two maps), v360 (one yuv420p frame) and e2p (one call per plane)."""
    import av
    import py360convert

    from stereourban.geometry.camera import Equirect, Pinhole
    from stereourban.geometry.rectify import build_map

    i420 = cv2.cvtColor(_eye_image(eye_px), cv2.COLOR_RGB2YUV_I420)  # (1.5 eye, eye): Y, U rows, V rows
    y = i420[:eye_px]
    u = i420[eye_px:eye_px + eye_px // 4].reshape(eye_px // 2, eye_px // 2)
    v = i420[eye_px + eye_px // 4:].reshape(eye_px // 2, eye_px // 2)
    pin = Pinhole.from_hfov(out_w, out_h, hfov)
    vfov = float(np.degrees(2 * np.arctan((out_h / 2) / pin.fy)))
    eye = Equirect(eye_px, eye_px)
    my, mc = build_map(eye, pin, np.eye(3)), build_map(eye, pin, np.eye(3), scale=2)
    oy, ou, ov = np.empty((out_h, out_w), np.uint8), *(np.empty((out_h // 2, out_w // 2), np.uint8) for _ in "uv")
    ours_ms = _timeit(lambda: (my.apply(y, oy), mc.apply(u, ou), mc.apply(v, ov)), 50)
    run_v360 = _v360(av.VideoFrame.from_ndarray(i420, format="yuv420p"), hfov, vfov, out_w, out_h)
    v360_ms = _timeit(run_v360, 20)

    def pano(plane):  # e2p wants a full 360 panorama
        h = plane.shape[0]
        out = np.zeros((h, 2 * h), np.uint8)
        out[:, h // 2: h // 2 + h] = plane
        return out

    py, pu, pv = pano(y), pano(u), pano(v)
    e2p = lambda p, hw: py360convert.e2p(p, fov_deg=(hfov, vfov), u_deg=0, v_deg=0, out_hw=hw, mode="bilinear")
    e2p_ms = _timeit(lambda: (e2p(py, (out_h, out_w)), e2p(pu, (out_h // 2, out_w // 2)), e2p(pv, (out_h // 2, out_w // 2))), 3)
    return {"eye": f"{eye_px}x{eye_px} yuv420p", "view": f"{out_w}x{out_h} {hfov:g} deg", "ours_ms": round(ours_ms, 3),
            "v360_ms": round(v360_ms, 3), "py360convert_ms": round(e2p_ms, 2),
            "speedup_vs_v360": round(v360_ms / ours_ms, 1), "speedup_vs_py360convert": round(e2p_ms / ours_ms, 1)}


def per_eye(eye_px: int, out_w: int, out_h: int, hfov: float = 90.0) -> dict:
    import av
    import py360convert

    from stereourban.geometry.camera import Equirect, Pinhole
    from stereourban.geometry.rectify import build_map

    img = _eye_image(eye_px)
    pin = Pinhole.from_hfov(out_w, out_h, hfov)
    vfov = float(np.degrees(2 * np.arctan((out_h / 2) / pin.fy)))
    t0 = time.perf_counter()
    m = build_map(Equirect(eye_px, eye_px), pin, np.eye(3))
    build_ms = (time.perf_counter() - t0) * 1000
    ours = np.empty((out_h, out_w, 3), np.uint8)  # written in place, as the stage does
    ours_ms = _timeit(lambda: m.apply(img, ours), 50)

    frame = av.VideoFrame.from_ndarray(img, format="rgb24")
    run_v360 = _v360(frame, hfov, vfov, out_w, out_h)
    v360_ms = _timeit(run_v360, 20)
    ff = run_v360().to_ndarray(format="rgb24")

    pano = np.zeros((eye_px, 2 * eye_px, 3), np.uint8)  # e2p wants a full 360 panorama
    pano[:, eye_px // 2: eye_px // 2 + eye_px] = img
    e2p = lambda: py360convert.e2p(pano, fov_deg=(hfov, vfov), u_deg=0, v_deg=0, out_hw=(out_h, out_w), mode="bilinear")
    e2p_ms = _timeit(e2p, 3)
    ref = e2p()
    # where e2p's time goes: with OpenCV installed (1.0.x) it caches its maps and calls cv2.remap
    # once per channel on a padded copy of the whole panorama, so its floor is OpenCV's remap
    from py360convert.utils import EquirecSampler, mode_to_order

    smp = EquirecSampler.from_perspective(np.deg2rad(hfov), np.deg2rad(vfov), 0.0, 0.0, 0.0, eye_px, 2 * eye_px,
                                          out_h, out_w, mode_to_order("bilinear"))
    ch = [np.ascontiguousarray(pano[..., i]) for i in range(3)]
    pad_ms = _timeit(lambda: [smp._pad(c) for c in ch], 5)
    padded = [smp._pad(c) for c in ch]
    remap_ms = _timeit(lambda: [cv2.remap(c, smp._coor_x, smp._coor_y, cv2.INTER_LINEAR) for c in padded], 20)

    def agree(a: np.ndarray, b: np.ndarray) -> dict:
        ga, gb = (cv2.cvtColor(x.astype(np.uint8), cv2.COLOR_RGB2GRAY).astype(np.float32) for x in (a, b))
        (dx, dy), _ = cv2.phaseCorrelate(ga, gb, cv2.createHanningWindow((out_w, out_h), cv2.CV_32F))
        return {"shift_px": [round(dx, 3), round(dy, 3)], "mean_abs_diff": round(float(np.mean(np.abs(ga - gb))), 2)}

    return {"eye": f"{eye_px}x{eye_px}", "view": f"{out_w}x{out_h} {hfov:g} deg", "ours_ms": round(ours_ms, 3),
            "ours_map_build_ms_once_per_clip": round(build_ms, 1), "v360_ms": round(v360_ms, 3),
            "py360convert_ms": round(e2p_ms, 2), "speedup_vs_v360": round(v360_ms / ours_ms, 1),
            "speedup_vs_py360convert": round(e2p_ms / ours_ms, 1),
            "py360convert_parts_ms": {"pad_3_channels": round(pad_ms, 2), "cv2_remap_3_channels": round(remap_ms, 2)},
            "agreement_vs_v360": agree(ours, ff),
            "agreement_vs_py360convert": agree(ours, ref)}


def _decode_only(media: str, start: float, end: float) -> float:
    import av

    t0 = time.perf_counter()
    with av.open(media) as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        c.seek(int(start / s.time_base), stream=s, backward=True)
        for f in c.decode(s):
            if f.time is not None and f.time >= end:
                break
    return time.perf_counter() - t0


def first_clip(media: str, clip_s: float | None = None):
    """The probe record and the plan of a video's first clip (``clip_s`` long, else the whole video)."""
    from stereourban.stages.rectify import plan_clips
    from stereourban.video.probe import probe

    p = probe(media).to_dict()
    plans, _ = plan_clips("bench", p["duration_s"], p["fps"], clip_s or p["duration_s"], 1.0, 10.0)
    return p, plans[0]


def rectified_bed(cfg, out_dir: Path, name: str, rectify_cfg=None) -> Path:
    """A synthetic source rendered to ``out_dir/name`` and its first clip rectified by the stage's
    own function into ``out_dir/clips/name``, each only when missing; the clip's folder."""
    from stereourban.clips import RectifiedClip
    from stereourban.stages.rectify import RectifyConfig, rectify_clip
    from stereourban.synth.video import render_video
    from stereourban.workspace import atomic_dir

    media = out_dir / f"{name}.{cfg.container}"
    if not media.is_file():
        render_video(cfg, out_dir, name, jobs=2, progress=False)
    clip_dir = out_dir / "clips" / name
    if not RectifiedClip(clip_dir).exists():
        p, plan = first_clip(str(media), 60.0)
        with atomic_dir(clip_dir) as tmp:
            rectify_clip(str(media), p, plan, rectify_cfg or RectifyConfig(), tmp, cfg.baseline_m, False)
    return clip_dir


def rectify_first_clip(media: str, out_dir: Path, clip_s: float | None = None, codec: str = "h264",
                       probed=None) -> dict:
    """The rectify stage's own function on that clip, with the default config (but ``codec``);
    its figures. ``probed``: (probe record, plan) from ``first_clip``, when it was made already
    (the stage reads probe.json: probing is never part of its time)."""
    from stereourban.stages.rectify import RectifyConfig
    from stereourban.stages.rectify import rectify_clip

    p, plan = probed or first_clip(media, clip_s)
    return rectify_clip(media, p, plan, RectifyConfig(codec=codec), Path(out_dir), 0.063, False)


_TIMED = """
import json, sys, tempfile, time
from pathlib import Path
from benchmarks import peak_rss_mb
from benchmarks.rectify import _decode_only, first_clip, rectify_first_clip
import stereourban.stages.rectify  # imported before the clock starts, like the probe below
media, clip_s, what = sys.argv[1], float(sys.argv[2]) or None, sys.argv[3]
p, plan = first_clip(media, clip_s)
figs = None
with tempfile.TemporaryDirectory() as d:
    t0 = time.perf_counter()
    if what == "decode":
        _decode_only(media, plan.start_s, plan.end_s)
    else:  # the probe record made above: the stage reads probe.json, it never probes
        figs = rectify_first_clip(media, Path(d), clip_s, what, (p, plan))
    wall = time.perf_counter() - t0
print(json.dumps({"s": wall, "figures": figs, "peak_rss_mb": peak_rss_mb()}))
"""


def _timed(media: str, clip_s: float | None, what: str) -> dict:
    """One decode-only pass or one stage run (``what`` = a codec) in a fresh process, as a stage
    worker runs it: its wall time ``s``, the stage's ``figures`` and the process's peak memory."""
    from benchmarks import in_child

    return in_child(_TIMED, media, str(clip_s or 0), what)


def stage_vs_decode(media: str, clip_s: float | None = None, reps: int = 3, codecs=("h264", "ffvhuff")) -> dict:
    """The stage's wall time over a decode-only pass, for each output codec. Each of ``reps``
    rounds decodes, then runs the stage with each codec right after, so a ratio compares runs
    made in the same state of this shared machine (whose speed drifts 10-20 % from minute to
    minute); the ratio is the median over the rounds. The top-level figures are the default
    codec's (the first)."""
    p, plan = first_clip(media, clip_s)
    decodes, walls = [], {c: [] for c in codecs}
    for _ in range(reps):
        decodes.append(_timed(media, clip_s, "decode")["s"])
        for codec in codecs:
            run = _timed(media, clip_s, codec)
            walls[codec].append(run["s"])
            figs = run["figures"]
    by = {c: {"rectify_s": round(float(np.median(w)), 2),
              "ratio": round(float(np.median(np.array(w) / np.array(decodes))), 2), "runs_s": [round(x, 2) for x in w]}
          for c, w in walls.items()}
    return {"source": f"{p['width']}x{p['height']} {p['codec']} @ {p['fps']:g} fps", "clip_s": round(plan.end_s - plan.start_s, 2),
            "frames_out": figs["frames"], "decode_only_s": round(float(np.median(decodes)), 2),
            "decode_only_runs_s": [round(x, 2) for x in decodes], **by[codecs[0]], "by_codec": by,
            "estimate_s": figs["estimate_seconds"], "misalignment_deg": figs["misalignment"]["euler_xyz_deg"]}


def loop_source(src: Path, out: Path, times: int, mesh: bytes = b"") -> Path:
    """``src`` played ``times`` times in a row, by remuxing its packets with shifted timestamps
    (no re-encode: the decode cost per frame is the source's); tagged equi, or with ``mesh`` (an
    mshp payload) its mesh twin: the same pixels, other metadata."""
    import av

    from stereourban.video import spherical
    from stereourban.workspace import atomic_path

    if out.is_file():
        return out
    with av.open(str(src)) as i, atomic_path(out) as tmp:
        ist = i.streams.video[0]
        span = None
        with av.open(str(tmp), "w", format="mp4") as o:
            ost = o.add_stream_from_template(ist, opaque=True)  # a remux: no encoder needed
            for k in range(times):
                i.seek(0, stream=ist)
                last = 0
                for pkt in i.demux(ist):
                    if pkt.dts is None:
                        continue
                    if span is None and k == 0:
                        last = max(last, pkt.pts + (pkt.duration or 0))
                    shift = 0 if k == 0 else k * span
                    pkt.pts += shift
                    pkt.dts += shift
                    pkt.stream = ost
                    o.mux(pkt)
                if k == 0:
                    span = last
        spherical.inject(tmp, "sbs", None if mesh else (0.0, 0.0, 0.25, 0.25), mesh)
    return out


def _upscaled_source(src: Path, out: Path, size: tuple[int, int], seconds: float, codec: str, options: dict,
                     bit_rate: int = 0, pix_fmt: str = "yuv420p") -> Path:
    """``src``'s first ``seconds`` resized to ``size`` (w, h), encoded with ``codec``, tagged as
    side-by-side VR180 (cached: made once)."""
    import av

    from stereourban.video import spherical
    from stereourban.workspace import atomic_path

    if out.is_file():
        return out
    with av.open(str(src)) as c, atomic_path(out) as tmp:
        s = c.streams.video[0]
        fps = Fraction(s.average_rate).limit_denominator(1001)
        with av.open(str(tmp), "w", format="mp4") as o:
            st = o.add_stream(codec, rate=fps)
            st.width, st.height, st.pix_fmt = size[0], size[1], pix_fmt
            if bit_rate:
                st.bit_rate = bit_rate
            st.options = {k: (v(fps) if callable(v) else str(v)) for k, v in options.items()}
            for i, f in enumerate(c.decode(s)):
                if f.time >= seconds:
                    break
                frame = av.VideoFrame.from_ndarray(
                    cv2.resize(f.to_ndarray(format="rgb24"), size, interpolation=cv2.INTER_LINEAR), format="rgb24")
                frame.pts, frame.time_base = i, 1 / fps
                for pkt in st.encode(frame):
                    o.mux(pkt)
            for pkt in st.encode():
                o.mux(pkt)
        spherical.inject(tmp, "sbs", (0.0, 0.0, 0.25, 0.25))
    return out


def make_uhd_source(src: Path, out: Path, seconds: float = 12.0) -> Path:
    """YouTube-like 3840x2160 side-by-side (1920x2160 eyes) from a 960x1080-eye sample video:
    H.264 (x264 ultrafast, CRF 18, a keyframe every 2 s)."""
    return _upscaled_source(src, out, (3840, 2160), seconds, "libx264",
                            {"crf": 18, "preset": "ultrafast", "g": lambda fps: str(int(2 * fps))})


def make_av1_source(src: Path, out: Path, seconds: float = 12.0, kbps: int = 12000) -> Path:
    """A source like the 4K VR180 stream yt-dlp fetches from YouTube by default: AV1 (SVT-AV1,
    random access, ~12 Mb/s, keyframes every 5 s), 3840x1920 side by side (1920 px eyes),
    decoded by libdav1d. ``src``'s 960 px eyes upscaled 2x."""
    return _upscaled_source(src, out, (3840, 1920), seconds, "libsvtav1",
                            {"preset": 9, "svtav1-params": lambda fps: f"keyint={int(5 * fps)}"}, kbps * 1000)


def make_hevc_source(src: Path, out: Path, size: tuple[int, int] = (5760, 2880), seconds: float = 12.0,
                     kbps: int = 50000, pix_fmt: str = "yuv420p") -> Path:
    """A VR180 camera original: HEVC (x265 ultrafast, ~50 Mb/s at 5.7K, keyframes every second),
    side by side at camera size (5760x2880: 2880 px eyes; 7680x3840 for 8K), 8- or 10-bit."""
    return _upscaled_source(src, out, size, seconds, "libx265",
                            {"preset": "ultrafast", "x265-params": lambda fps: f"keyint={int(fps)}:log-level=error"},
                            kbps * 1000, pix_fmt)


def per_eye_mesh(eye_px: int, out_w: int, out_h: int, hfov: float = 90.0) -> dict:
    """A mesh-tagged eye (an equirect lattice, as YouTube's 'mesh' streams hold): the map is built
    once a clip from the mesh, then the per-frame remap is the equirect one. The build's time, the
    map's largest difference from the closed-form equirect map, and the per-frame remap against
    v360 and py360convert on the equivalent equirect eye (the same output)."""
    from stereourban.geometry.camera import Equirect, Pinhole
    from stereourban.geometry.mesh_eye import MeshEye
    from stereourban.geometry.rectify import build_map, source_coords
    from stereourban.video import mesh as M

    pin = Pinhole.from_hfov(out_w, out_h, hfov)
    payload = M.encode_mshp([M.equirect_lattice(180.0, 180.0)])
    t0 = time.perf_counter()
    (m,) = M.parse_mshp(payload)
    eye, _ = MeshEye.from_mesh(m.xyz, m.uv, m.triangles(), eye_px, eye_px)
    maps = build_map(eye, pin, np.eye(3)), build_map(eye, pin, np.eye(3), scale=2)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    build_map(Equirect(eye_px, eye_px), pin, np.eye(3)), build_map(Equirect(eye_px, eye_px), pin, np.eye(3), scale=2)
    equi_build_s = time.perf_counter() - t0
    a, b = source_coords(eye, pin, np.eye(3)), source_coords(Equirect(eye_px, eye_px), pin, np.eye(3))
    img = _eye_image(eye_px)
    out = np.empty((out_h, out_w, 3), np.uint8)
    ours_ms = _timeit(lambda: maps[0].apply(img, out), 50)
    ref = per_eye(eye_px, out_w, out_h, hfov)
    return {"eye": f"{eye_px}x{eye_px} mesh (1-degree equirect lattice, {len(payload)} B dfl8)",
            "view": f"{out_w}x{out_h} {hfov:g} deg", "map_build_s": round(build_s, 3),
            "equirect_map_build_s": round(equi_build_s, 3),
            "max_map_difference_px": round(float(max(np.abs(a[0] - b[0]).max(), np.abs(a[1] - b[1]).max())), 4),
            "ours_ms": round(ours_ms, 3), "v360_ms": ref["v360_ms"], "py360convert_ms": ref["py360convert_ms"],
            "speedup_vs_v360": round(ref["v360_ms"] / ours_ms, 1),
            "speedup_vs_py360convert": round(ref["py360convert_ms"] / ours_ms, 1)}


def memory_vs_length(media: str, lengths=(3.0, 12.0)) -> dict:
    out = {f"peak_rss_mb_{L:g}s": round(_timed(media, L, "h264")["peak_rss_mb"], 1) for L in lengths}
    vals = list(out.values())
    out["ratio_long_over_short"] = round(vals[-1] / vals[0], 3)
    return out
