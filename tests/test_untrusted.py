"""Input from strangers: files other tools wrote (Google's injector, androidx/media's Matroska
assets, ExoPlayer's projection test data), every metadata dialect, and hostile headers and meshes."""

from __future__ import annotations

import shutil
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from stereourban.clips import RectifiedClip
from stereourban.stages.rectify import RectifyConfig, plan_clips, rectify_clip
from stereourban.synth.webm import el, uint_el
from stereourban.video import matroska, mesh, spherical
from stereourban.video.eyes import eye_models
from stereourban.video.probe import Refused, probe, summarise

FIX = Path(__file__).parent / "fixtures" / "third_party"
SMALL = dict(min_eye_px=64)


# ---------------------------------------------------------------- Google's injector (V1 and V2)
def test_every_injector_dialect_is_read_as_the_injector_meant_it():
    crop = probe(FIX / "injector_v1_crop.mp4", **SMALL)  # V1 with --crop of a 180 x 180 eye
    assert (crop.layout, crop.projection, crop.eye_hfov_deg, crop.eye_vfov_deg) == ("sbs", "equirect", 180.0, 180.0)
    assert crop.metadata["source"] == "mp4 boxes (V1)" and crop.eye_offset_deg is None
    plain = probe(FIX / "injector_v1.mp4", **SMALL)  # V1 without a crop: the RFC's default, the full panorama
    assert (plain.eye_hfov_deg, plain.eye_vfov_deg) == (360.0, 180.0)
    v2 = probe(FIX / "injector_v2.mp4", **SMALL)
    assert (v2.layout, v2.eye_hfov_deg, v2.metadata["source"]) == ("sbs", 180.0, "mp4 boxes (V2)")
    both = probe(FIX / "injector_v1_v2.mp4", **SMALL)  # V2 says left-right, V1 top-bottom: V2 wins, said
    assert (both.layout, both.eye_hfov_deg, both.metadata["source"]) == ("sbs", 180.0, "mp4 boxes (V1+V2)")
    assert "stereo tb (V1) vs sbs (V2)" in summarise(both)["metadata_conflict"]
    with pytest.raises(Refused, match="Spherical=false: a flat .*film, not VR180"):
        probe(FIX / "injector_v1_flat.mp4", **SMALL)


def test_v1_crops_that_do_not_fit_and_xml_bombs_are_refused_by_name(tmp_path):
    xml = (FIX / "injector_v1_crop.mp4").read_bytes()
    at = xml.find(b"<GSpherical:CroppedAreaLeftPixels>160<")
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(xml[:at] + xml[at:].replace(b">160<", b">480<", 1))  # 320 wide at 480 of a 640 panorama
    with pytest.raises(Refused, match=r"V1 crop 320x320 at \(480, 0\) does not fit its 640x320 panorama"):
        probe(bad, **SMALL)
    bomb = b'<?xml version="1.0"?><!DOCTYPE x [<!ENTITY a "aaaa">]><x>&a;</x>'
    assert "DOCTYPE/ENTITY" in spherical.parse_v1_xml(bomb)["error"]


# ---------------------------------------------------------------- projections: ytmp, unknown, crops, custom
def _tag(src: Path, dst: Path, proj_children: bytes, stereo: int = 2) -> Path:
    shutil.copyfile(src, dst)
    st3d = spherical._full_box(b"st3d", bytes([stereo]))
    svhd = spherical._full_box(b"svhd", b"test\0")
    spherical.inject_boxes(dst, st3d + spherical._box(b"sv3d", svhd + proj_children))
    return dst


def test_exoplayers_ytmp_cube_is_a_mesh_whose_coverage_is_measured(render, tmp_path):
    proj = (FIX / "exoplayer_proj.bin").read_bytes()  # a whole 'proj' box holding 'ytmp'
    assert proj[4:8] == b"proj" and proj[12:16] == b"ytmp"
    src = render("u-plain", meta="none")
    p = probe(_tag(src, tmp_path / "cube.mp4", proj), **SMALL)
    # a cube round the viewer: the whole sphere (its vertex extremes would say 270 x 70.5)
    assert (p.projection, p.mesh["kind"], p.eye_hfov_deg, p.eye_vfov_deg) == ("mesh", "mesh", 360.0, 180.0)
    (cube,) = mesh.parse_mshp(proj[16:])
    assert len(cube.triangles()) == 12  # ExoPlayer's test: 36 vertices, i.e. 12 triangles
    unknown = spherical._box(b"proj", spherical._full_box(b"prhd", b"\0" * 12) + spherical._box(b"abcd", b"\0" * 8))
    with pytest.raises(Refused, match="unknown projection in the mp4 boxes .*'abcd'"):
        probe(_tag(src, tmp_path / "abcd.mp4", unknown), **SMALL)


def test_asymmetric_crop_bounds_move_the_eye_and_empty_bounds_are_refused(render, tmp_path):
    src = render("u-plain", meta="none")
    off = tmp_path / "off.mp4"
    shutil.copyfile(src, off)
    spherical.inject(off, "sbs", (0.0, 0.1, 0.3, 0.2))  # 180 x 162 degrees, centred 18 right and 9 up
    p = probe(off, **SMALL)
    assert [p.eye_hfov_deg, p.eye_vfov_deg, *p.eye_offset_deg] == pytest.approx([180.0, 162.0, 18.0, 9.0], abs=1e-6)
    (left, rect), _ = eye_models(p.to_dict(), off)
    centre = left.rays_at(np.array([[rect[2] / 2 - 0.5, rect[3] / 2 - 0.5]]))[0]
    assert np.degrees(np.arctan2(centre[0], centre[2])) == pytest.approx(18.0, abs=1e-6)  # right (OpenCV x)
    assert np.degrees(np.arcsin(-centre[1])) == pytest.approx(9.0, abs=1e-6)  # up (OpenCV -y)
    none = tmp_path / "none.mp4"
    shutil.copyfile(src, none)
    spherical.inject(none, "sbs", (0.0, 0.0, 0.5, 0.5))
    with pytest.raises(Refused, match=r"crop bounds .* leave no field of view"):
        probe(none, **SMALL)


def test_stereo_custom_with_a_mesh_per_eye_rectifies_like_the_one_mesh_file(render, tmp_path):
    plain = render("u-plain", meta="none")
    lattice = mesh.equirect_lattice(180.0, 180.0)
    left, right = (mesh.Mesh(lattice.xyz, lattice.uv * [0.5, 1.0] + [0.5 * k, 0.0], lattice.lists) for k in (0, 1))
    one = tmp_path / "one.mp4"
    shutil.copyfile(plain, one)
    spherical.inject(one, "sbs", None, mesh.encode_mshp([lattice]))
    custom = tmp_path / "custom.mp4"
    prhd = spherical._full_box(b"prhd", b"\0" * 12)
    _tag(plain, custom, spherical._box(b"proj", prhd + spherical._box(b"mshp", mesh.encode_mshp([left, right]))), 3)
    cfg = RectifyConfig(width=320, height=240, estimate_misalignment=False, max_residual_dy_px=10.0, codec="ffvhuff")
    frames = []
    for path in (one, custom):
        p = probe(path, **SMALL)
        assert p.projection == "mesh" and p.eye_rects == [[0, 0, 320, 320], [320, 0, 320, 320]]
        plans, _ = plan_clips("v", p.duration_s, p.fps, 60.0, 0.5, 10.0)
        out = tmp_path / path.stem
        out.mkdir()
        rectify_clip(str(path), p.to_dict(), plans[0], cfg, out, 0.063, False)
        frames.append(np.stack([r for _, _, _, r in RectifiedClip(out).pairs(gray=True)]).astype(int))
    diff = np.abs(frames[0] - frames[1])  # the same pictures up to the float32 rounding of the per-eye uv
    assert probe(custom, **SMALL).layout == "custom" and diff.mean() < 0.05 and np.percentile(diff, 99.9) <= 2


# ---------------------------------------------------------------- meshes that ask too much
def _mshp(body: bytes) -> bytes:
    rest = b"raw " + struct.pack(">I4s", 8 + len(body), b"mesh") + body
    return b"\0\0\0\0" + struct.pack(">I", zlib.crc32(rest)) + rest


def test_mesh_counts_outside_exoplayers_caps_and_bombs_are_refused():
    with pytest.raises(mesh.MeshError, match="coordinate count 0 outside 1..10000"):
        mesh.parse_mshp(_mshp(b"\0\0\0\0" + b"\0" * 113))  # the 125-byte box that asked for 39.7 GiB
    proj = (FIX / "exoplayer_proj.bin").read_bytes()[16:]
    for at, value, what in ((36 - 16, 0xFFFFFFFF, "coordinate count"), (36 - 16, 0, "coordinate count"),
                            (64 - 16, 0xFFFFFFFF, "vertex count"), (108 - 16, 0, "vertex list count"),
                            (114 - 16, 0, "index count")):  # ExoPlayer's own invalid cases
        data = bytearray(proj)
        data[at:at + 4] = struct.pack(">I", value)
        data[4:8] = struct.pack(">I", zlib.crc32(bytes(data[8:])))
        with pytest.raises(mesh.MeshError, match=what):
            mesh.parse_mshp(bytes(data))
    nan = mesh.Mesh(np.array([[0.0, 0.0, -1.0], [1.0, 0.0, -1.0], [np.nan, 1.0, -1.0]]),
                    np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), [(0, 0, np.array([0, 1, 2]))])
    with pytest.raises(mesh.MeshError, match="NaN or infinite"):
        mesh.parse_mshp(mesh.encode_mshp([nan]))
    rest = b"dfl8" + zlib.compress(b"\0" * (64 << 20))[2:-4]  # 64 MiB of zeros in 64 KB
    with pytest.raises(mesh.MeshError, match="inflates past"):
        mesh.parse_mshp(b"\0\0\0\0" + struct.pack(">I", zlib.crc32(rest)) + rest)
    # the project's own meshes stay within the caps players hold to (1 degree does not)
    for m in (mesh.equirect_lattice(180.0, 180.0), mesh.fisheye_mesh(195.0, width=960, height=960)):
        assert len(mesh.parse_mshp(mesh.encode_mshp([m]))[0].xyz) <= mesh.MAX_VERTICES
    with pytest.raises(ValueError, match="past the caps"):
        mesh.encode_mshp([mesh.equirect_lattice(180.0, 180.0, 1.0)])


# ---------------------------------------------------------------- Matroska from elsewhere
def test_androidx_matroska_assets_are_read_wherever_their_tracks_are():
    for name in ("androidx_sample.mkv", "androidx_sample_last_cluster.mkv", "androidx_sample_av1.mkv"):
        tp = matroska.read_projection(FIX / name)  # last_cluster: Tracks after the clusters, via the SeekHead
        assert (tp.doctype, tp.stereo, tp.projection) == ("matroska", None, None), name


def _ebml() -> bytes:
    return el(matroska.EBML, el(matroska.DOCTYPE, b"webm"))


def _tracks(stereo: int) -> bytes:
    video = uint_el(matroska.PIXELWIDTH, 64) + uint_el(matroska.PIXELHEIGHT, 32) + uint_el(matroska.STEREOMODE, stereo)
    return el(matroska.TRACKS, el(matroska.TRACKENTRY, uint_el(matroska.TRACKNUMBER, 1) + uint_el(matroska.TRACKTYPE, 1)
                                  + el(matroska.VIDEO, video)))


def test_a_10_gb_matroska_costs_its_header_and_unknown_sizes_are_walked(tmp_path):
    # a SeekHead to Tracks placed after a 10 GB cluster (a sparse file: nothing of it is stored)
    big, gb10 = tmp_path / "big.webm", 10 << 30
    cluster_head = matroska.CLUSTER.to_bytes(4, "big") + ((1 << 56) | gb10).to_bytes(8, "big")
    seek = lambda pos: el(matroska.SEEKHEAD, el(matroska.SEEK, el(matroska.SEEKID, matroska.TRACKS.to_bytes(4, "big"))
                                                + uint_el(matroska.SEEKPOS, pos, 8)))
    head = seek(0)
    tracks_pos = len(head) + len(cluster_head) + gb10
    body_start = _ebml() + matroska.SEGMENT.to_bytes(4, "big") + b"\x01" + b"\xff" * 7  # unknown-size Segment
    with open(big, "wb") as f:
        f.write(body_start + seek(tracks_pos) + cluster_head)
        f.seek(len(body_start) + tracks_pos)
        f.write(_tracks(1))
    assert big.stat().st_size > gb10 and matroska.read_projection(big).stereo == "sbs"
    # a live stream: unknown-size clusters before Tracks end where an element that is no child begins
    live = tmp_path / "live.webm"
    cluster = matroska.CLUSTER.to_bytes(4, "big") + b"\x01" + b"\xff" * 7 + uint_el(matroska.TIMESTAMP, 0) + \
        el(matroska.SIMPLEBLOCK, b"\x81\0\0\x80" + b"x" * 100)
    live.write_bytes(body_start + cluster + cluster + _tracks(3))
    assert matroska.read_projection(live).stereo == "tb"
    with pytest.raises(matroska.MatroskaError, match="no Tracks element"):
        cut = tmp_path / "cut.webm"
        cut.write_bytes(body_start + cluster)
        matroska.read_projection(cut)
