"""Real VR180 sources: mesh projections in MP4 and WebM, untagged dual fisheye with the manifest's
override, 10-bit HEVC; refusals that name the reason; whole pipelines against ground truth."""

from __future__ import annotations

import shutil

import av
import numpy as np
import pytest

from stereourban.clips import RectifiedClip
from stereourban.runner.executor import StageContext, run_stage
from stereourban.ledger import Ledger
from stereourban.manifest import Source
from stereourban.odometry.evaluate import evaluate_tum
from stereourban.runner.pipeline import GRAPH, PipelineConfig
from stereourban.stages.rectify import RectifyConfig, plan_clips, rectify_clip
from stereourban.synth import webm as webmmux
from stereourban.synth.encode import reencode
from stereourban.video import matroska, mesh, spherical
from stereourban.video.probe import Refused, probe
from stereourban.workspace import Workspace

SMALL = dict(min_eye_px=64)


def test_untagged_dual_fisheye_is_refused_until_the_manifest_places_it(render):
    fish = render("rs-fish", projection="fisheye", meta="none")
    with pytest.raises(Refused, match="each eye is an image circle on black .*set projection=fisheye and fov_deg"):
        probe(fish, **SMALL)
    p = probe(fish, projection_override="fisheye", fov_deg=190.0, **SMALL)
    assert (p.projection, p.projection_source, p.fisheye_fov_deg) == ("fisheye", "manifest", 190.0)
    assert p.content["image_circles"] is True
    with pytest.raises(Refused, match="projection=fisheye needs fov_deg"):
        probe(fish, projection_override="fisheye", **SMALL)
    equi = render("rs-equi")
    with pytest.raises(Refused, match="the manifest says fisheye, but the eyes are no image circles"):
        probe(equi, projection_override="fisheye", fov_deg=190.0, **SMALL)
    # a dark corner alone is no image circle: the equirect eye keeps its picture to the edge
    assert probe(equi, **SMALL).content["image_circles"] is False


def test_mesh_webm_and_10_bit_sources_probe_with_what_they_are(render):
    m = probe(render("rs-eqmesh", meta="mesh"), **SMALL)
    assert (m.projection, m.mesh["kind"], m.mesh["meshes"], m.stereo_mode) == ("mesh", "equirect-lattice", 1, "sbs")
    assert m.mesh["yaw_deg"] == [-90.0, 90.0] and len(m.mesh["digest"]) == 64 and m.mesh["encoding"] == "dfl8"
    f = probe(render("rs-fishmesh", projection="fisheye", meta="mesh"), **SMALL)
    assert (f.projection, f.mesh["kind"], f.eye_hfov_deg) == ("mesh", "fisheye", pytest.approx(190.0))
    w = probe(render("rs-webm", container="webm", codec="vp9", meta="mesh"), **SMALL)
    assert w.container.endswith("webm") and w.codec == "vp9" and w.projection == "mesh"
    assert w.projection_source == "metadata" and w.metadata["source"] == "webm elements"
    we = probe(render("rs-webm-equi", container="webm", codec="vp9"), **SMALL)
    assert (we.projection, we.eye_hfov_deg, we.stereo_mode) == ("equirect", 180.0, "sbs")
    h = probe(render("rs-hevc10", codec="hevc", pix_fmt="yuv420p10le"), **SMALL)
    assert (h.codec, h.bit_depth, h.pix_fmt) == ("hevc", 10, "yuv420p10le")
    a = probe(render("rs-av1", codec="av1"), **SMALL)
    assert a.codec in ("libdav1d", "av1") and a.projection == "equirect"
    tp = matroska.read_projection(render("rs-webm", container="webm", codec="vp9", meta="mesh"))
    assert tp.projection == "mesh" and mesh.parse_mshp(tp.private)[0].triangles().shape[1] == 3


def test_corrupt_and_unsupported_projections_are_refused_by_name(render, tmp_path):
    src = render("rs-eqmesh", meta="mesh")
    bad = tmp_path / "bad.mp4"
    data = bytearray(src.read_bytes())
    at = data.find(b"mshp") + 40  # inside the compressed mesh, after the CRC
    data[at] ^= 0xFF
    bad.write_bytes(bytes(data))
    with pytest.raises(Refused, match="mesh projection: mshp CRC mismatch"):
        probe(bad, **SMALL)
    webm = tmp_path / "cube.webm"
    reencode(render("rs-equi"), webm, "webm", "vp9", "sbs", webmmux.projection_element(2, b"\0" * 12))
    with pytest.raises(Refused, match="cubemap projection not supported"):
        probe(webm, **SMALL)
    flat = tmp_path / "flat.webm"
    reencode(render("rs-equi"), flat, "webm", "vp9", "sbs", webmmux.projection_element(0))
    with pytest.raises(Refused, match="a flat 3D video"):
        probe(flat, **SMALL)


def test_an_mkv_written_by_ffmpeg_says_its_stereo_mode(render, tmp_path):
    """FFmpeg's Matroska muxer writes StereoMode from stream metadata (and no mesh): our reader
    finds it; stereo without a projection is a flat 3D film, refused."""
    mkv = tmp_path / "flat3d.mkv"
    with av.open(str(render("rs-equi")), "r") as i, av.open(str(mkv), "w", format="matroska") as o:
        ist = i.streams.video[0]
        ost = o.add_stream("libx264", rate=10)
        ost.width, ost.height, ost.pix_fmt = ist.codec_context.width, ist.codec_context.height, "yuv420p"
        ost.metadata["stereo_mode"] = "left_right"
        for f in i.decode(ist):
            f.pts = None
            for pkt in ost.encode(f):
                o.mux(pkt)
        for pkt in ost.encode():
            o.mux(pkt)
    tp = matroska.read_projection(mkv)
    assert (tp.doctype, tp.stereo, tp.projection) == ("matroska", "sbs", None)
    with pytest.raises(Refused, match="a flat 3D video"):
        probe(mkv, **SMALL)


def test_an_equirect_lattice_mesh_rectifies_like_its_equi_twin(render, tmp_path):
    plain = render("rs-eqnone", meta="none")
    equi, lattice = tmp_path / "equi.mp4", tmp_path / "mesh.mp4"
    shutil.copyfile(plain, equi)
    shutil.copyfile(plain, lattice)
    spherical.inject(equi, "sbs", (0.0, 0.0, 0.25, 0.25))
    spherical.inject(lattice, "sbs", None, mesh.encode_mshp([mesh.equirect_lattice(180.0, 180.0)]))
    # lossless output: what is compared is the remap itself, not x264's noise
    cfg = RectifyConfig(width=320, height=240, estimate_misalignment=False, max_residual_dy_px=10.0, codec="ffvhuff")
    frames = []
    for path in (equi, lattice):
        p = probe(path, **SMALL).to_dict()
        plans, _ = plan_clips("v", p["duration_s"], p["fps"], 60.0, 0.5, 10.0)
        out = tmp_path / path.stem
        out.mkdir()
        rectify_clip(str(path), p, plans[0], cfg, out, 0.063, False)
        frames.append(np.stack([left for _, _, left, _ in RectifiedClip(out).pairs(gray=True)]).astype(int))
    diff = np.abs(frames[0] - frames[1])
    assert frames[0].shape == frames[1].shape and diff.mean() < 0.05 and np.percentile(diff, 99.9) <= 2


def test_a_mesh_that_does_not_cover_the_view_is_refused_with_its_coverage(render, tmp_path):
    narrow = tmp_path / "narrow.mp4"
    shutil.copyfile(render("rs-eqnone", meta="none"), narrow)
    spherical.inject(narrow, "sbs", None, mesh.encode_mshp([mesh.equirect_lattice(70.0, 70.0, 2.0)]))
    p = probe(narrow, **SMALL).to_dict()
    plans, _ = plan_clips("v", p["duration_s"], p["fps"], 60.0, 0.5, 10.0)
    with pytest.raises(Exception, match=r"a 90 deg view .* does not fit in the eye's mesh \(yaw -35..35"):
        rectify_clip(str(narrow), p, plans[0], RectifyConfig(), tmp_path / "out", 0.063, False)


# ---------------------------------------------------------------- whole pipelines
def _pipeline(root, sources):
    cfg = PipelineConfig()
    cfg.executor.progress = False
    cfg.rectify = RectifyConfig(min_clip_s=1.0)
    cfg.filter.window_s, cfg.filter.min_span_s = 2.0, 2.0
    cfg.odometry.min_segment_s = 2.0
    # labels a 4 s clip can hold: 2 Hz, 3 context frames, 2 waypoints, sub-goals 1-3 steps ahead
    s = cfg.shard
    s.rate_hz, s.context, s.horizon, s.arrival, s.target_steps, s.arrive_within = 2.0, 3, 2, "distance", [1, 3], 2
    ctx = StageContext(Workspace(root), cfg)
    for st in GRAPH.stages:  # every stage, download to shard
        run_stage(st, sources, ctx, progress=False)
    with Ledger(ctx.workspace.ledger_path) as led:
        return ctx, {(e.stage, e.item): e for e in led.entries()}


@pytest.fixture(scope="module")
def fisheye_walk(render, tmp_path_factory):
    """One 190-degree dual-fisheye walk, three ways: untagged, mesh-tagged, and as a VP9 WebM."""
    plain = render("rs-fish-walk", projection="fisheye", meta="none", eye_width=960, eye_height=960, seconds=4.0,
                   fps=10.0, gop_s=1.0)
    d = tmp_path_factory.mktemp("fish")
    tagged = d / "tagged.mp4"
    shutil.copyfile(plain, tagged)
    payload = mesh.encode_mshp([mesh.fisheye_mesh(190.0, width=960, height=960)])
    spherical.inject(tagged, "sbs", None, payload)
    webm = d / "walk.webm"
    reencode(plain, webm, "webm", "vp9", "sbs", webmmux.projection_element(3, payload), crf=20, gop=10)
    _pad_segment(webm, 17 << 20)  # a real stream's size: its Segment is past 16 MiB
    return plain, tagged, webm, d


def _pad_segment(path, extra: int) -> None:
    """Grow a WebM's Segment by a Void element of ``extra`` bytes at its end (what muxers reserve)."""
    data = bytearray(path.read_bytes())
    at = data.find(bytes.fromhex("18538067"))
    assert data[at + 4] == 0x01  # write_webm's 8-byte Segment size
    size = int.from_bytes(data[at + 5:at + 12], "big")
    void = bytes([0xEC, 0x01]) + (extra - 9).to_bytes(7, "big") + bytes(extra - 9)
    data[at + 5:at + 12] = (size + len(void)).to_bytes(7, "big")
    path.write_bytes(bytes(data) + void)


@pytest.mark.parametrize("kind", ["untagged", "mesh", "webm"])
def test_a_fisheye_walk_runs_through_every_stage_with_metric_labels(fisheye_walk, kind):
    plain, tagged, webm, d = fisheye_walk
    src = {"untagged": Source("f", str(plain), projection="fisheye", fov_deg=190.0),
           "mesh": Source("f", str(tagged)), "webm": Source("f", str(webm))}[kind]
    assert kind != "webm" or webm.stat().st_size > 16 << 20
    ctx, led = _pipeline(d / kind, [src])
    assert led[("probe", "f")].figures["projection"] == ("fisheye" if kind == "untagged" else "mesh:fisheye")
    assert led[("odometry", "f-c000")].status == "done", led[("odometry", "f-c000")].reason
    r = evaluate_tum(ctx.workspace.trajectory("f-c000"), plain.with_suffix(".gt") / "left.tum")
    # the equirect walks' bounds (tests/test_odometry.py): the labels are as metric through a fisheye
    assert r["ate_se3_pct_of_length"] < 0.75 and abs(r["scale_error_pct"]) < 2.0, r
    mis = led[("rectify", "f-c000")].figures["misalignment"]["euler_xyz_deg"]
    assert np.allclose(mis, [0.25, -0.35, 0.2], atol=0.05), mis
    assert led[("shard", "f-c000")].status == "done" and led[("shard", "f-c000")].figures["rows"] >= 3


def test_a_10_bit_hevc_source_decodes_and_rectifies(render, tmp_path):
    src = render("rs-hevc10", codec="hevc", pix_fmt="yuv420p10le")
    p = probe(src, **SMALL).to_dict()
    plans, _ = plan_clips("v", p["duration_s"], p["fps"], 60.0, 0.5, 10.0)
    cfg = RectifyConfig(width=320, height=240, max_residual_dy_px=10.0)
    figs = rectify_clip(str(src), p, plans[0], cfg, tmp_path, 0.063, False)
    assert figs["frames"] == 10 and figs["missing_frames"] == 0
    with av.open(str(tmp_path / "rectified.mp4")) as c:
        assert c.streams.video[0].codec_context.pix_fmt == "yuv420p"
