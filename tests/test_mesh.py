"""Spherical Video V2 mesh projection against meshes built here bit by bit, and mesh eyes against
the closed-form equirect and fisheye models."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from stereourban.geometry.camera import Equirect, Fisheye, Pinhole, Posed, pose_rotation
from stereourban.geometry.mesh_eye import MeshEye
from stereourban.geometry.rectify import source_coords
from stereourban.video import mesh as M
from stereourban.video.eyes import mesh_eyes


def pack(fields) -> bytes:
    """Fields of (value, bits) MSB first; 'align' pads to the next byte: what the RFC lays out."""
    bits = ""
    for f in fields:
        if f == "align":
            bits += "0" * (-len(bits) % 8)
        else:
            value, n = f
            bits += format(value, f"0{n}b") if n else ""
    bits += "0" * (-len(bits) % 8)
    return int(bits, 2).to_bytes(len(bits) // 8, "big") if bits else b""


COORDS = [-1.0, 0.0, 0.5, 1.0]  # 4 coordinates: ccsb = ceil(log2(8)) = 3 bits
# vertices as (x, y, z, u, v) coordinate indices: ahead, right, up, left of the forward axis
VERTS = [(1, 1, 0, 2, 2), (3, 1, 0, 3, 2), (1, 3, 0, 2, 3), (0, 1, 0, 1, 2)]


def zz(d: int) -> int:
    return d * 2 if d >= 0 else -d * 2 - 1


def mesh_box(lists) -> bytes:
    """A mesh box with COORDS, VERTS and vertex ``lists`` [(texture, type, indices)], by hand."""
    fields = [(len(COORDS), 32)]
    head = pack(fields) + b"".join(struct.pack(">f", c) for c in COORDS)
    vf = [(len(VERTS), 32)]
    prev = [0] * 5
    for v in VERTS:
        for k in range(5):
            vf.append((zz(v[k] - prev[k]), 3))
            prev[k] = v[k]
    vf.append("align")
    vf.append((len(lists), 32))
    for tex, kind, idx in lists:
        vf += [(tex, 8), (kind, 8), (len(idx), 32)]
        p = 0
        for i in idx:  # vcsb = ceil(log2(2 * 4)) = 3 bits; each list starts from index 0
            vf.append((zz(i - p), 3))
            p = i
        vf.append("align")
    body = head + pack(vf)
    return struct.pack(">I4s", 8 + len(body), b"mesh") + body


def mshp(boxes: bytes, encoding: bytes = b"raw ") -> bytes:
    data = boxes
    if encoding == b"dfl8":  # raw deflate: no zlib header, no checksum
        c = zlib.compressobj(9, zlib.DEFLATED, -15)
        data = c.compress(boxes) + c.flush()
    rest = encoding + data
    return b"\0\0\0\0" + struct.pack(">I", zlib.crc32(rest)) + rest


@pytest.mark.parametrize("encoding", [b"raw ", b"dfl8"])
def test_an_rfc_mesh_built_by_hand_parses_with_strips_and_fans(encoding):
    box = mesh_box([(0, 1, [0, 1, 2, 3]), (0, 2, [0, 2, 3]), (1, 0, [0, 1, 2])])
    (m,) = M.parse_mshp(mshp(box, encoding))
    assert m.xyz.tolist() == [[0, 0, -1], [1, 0, -1], [0, 1, -1], [-1, 0, -1]]
    assert m.uv.tolist() == [[0.5, 0.5], [1, 0.5], [0.5, 1], [0, 0.5]]
    # the strip 0,1,2,3 is (0,1,2) and (2,1,3) (every other one turned); the fan 0,2,3 is (0,2,3);
    # the list on texture 1 (a static image) is not the video's
    assert m.triangles().tolist() == [[0, 1, 2], [2, 1, 3], [0, 2, 3]]


def test_two_meshes_are_the_eyes_of_stereo_custom():
    left, right = mesh_box([(0, 0, [0, 1, 2])]), mesh_box([(0, 0, [0, 2, 3])])
    eyes, meshes = mesh_eyes(mshp(left + right), "custom", 400, 200)
    assert len(meshes) == 2 and meshes[1].triangles().tolist() == [[0, 2, 3]]
    # one mesh with a left-right stereo mode: the RFC's u/2 and u/2 + 1/2
    (le, lrect), (re_, rrect) = mesh_eyes(mshp(left), "sbs", 400, 200)[0]
    assert lrect[0] < 200 <= rrect[0] and rrect[0] == lrect[0] + 200  # the same mesh, one half further
    # top-bottom: the left eye is the top half (v/2 + 1/2, v grows upwards)
    (_, trect), (_, brect) = mesh_eyes(mshp(left), "tb", 400, 200)[0]
    assert trect[1] < brect[1]
    with pytest.raises(M.MeshError, match="stereo-custom needs two meshes"):
        mesh_eyes(mshp(left), "custom", 400, 200)


def test_corrupt_truncated_and_unknown_meshes_are_refused_with_the_reason():
    good = mshp(mesh_box([(0, 0, [0, 1, 2])]))
    flipped = good[:-3] + bytes([good[-3] ^ 0x10]) + good[-2:]
    with pytest.raises(M.MeshError, match="CRC mismatch: stored [0-9a-f]{8}, computed [0-9a-f]{8}"):
        M.parse_mshp(flipped)
    with pytest.raises(M.MeshError, match="mshp payload truncated"):
        M.parse_mshp(good[:9])
    body = mesh_box([(0, 0, [0, 1, 2])])
    cut = body[:len(body) - 2]
    with pytest.raises(M.MeshError, match="runs past the end|truncated"):
        M.parse_mshp(mshp(struct.pack(">I4s", len(body), b"mesh") + cut[8:]))
    rest = b"lz4 " + body
    with pytest.raises(M.MeshError, match="encoding b'lz4 ' is not supported"):
        M.parse_mshp(b"\0\0\0\0" + struct.pack(">I", zlib.crc32(rest)) + rest)
    with pytest.raises(M.MeshError, match="holds no mesh box"):
        M.parse_mshp(mshp(struct.pack(">I4s", 12, b"free") + b"\0" * 4))


def test_our_encoder_round_trips_and_describes_its_meshes():
    lattice = M.equirect_lattice(180.0, 180.0, 2.0)
    (back,) = M.parse_mshp(M.encode_mshp([lattice], "dfl8"))
    assert np.allclose(back.xyz, lattice.xyz, atol=1e-6) and np.allclose(back.uv, lattice.uv, atol=1e-6)
    assert (back.triangles() == lattice.triangles()).all()
    d = M.describe(back)
    assert d["kind"] == "equirect-lattice" and d["yaw_deg"] == [-90.0, 90.0] and d["pitch_deg"] == [-90.0, 90.0]
    fish = M.describe(M.fisheye_mesh(190.0, 2.0, 64, 64))
    assert fish["kind"] == "fisheye" and fish["fov_deg"] == pytest.approx(190.0)


def test_an_equirect_lattice_mesh_maps_like_the_equirect_eye():
    W = 960
    m = M.equirect_lattice(180.0, 180.0)
    eye, rect = MeshEye.from_mesh(m.xyz, m.uv, m.triangles(), W, W)
    assert rect == (0, 0, W, W)
    pin = Pinhole.from_hfov(640, 480, 90.0)
    R = pose_rotation(0.4, -0.3, 0.2)  # a right lens's misalignment: the maps read off-axis too
    for scale in (1, 2):
        a = source_coords(eye, pin, R, (W, 0), scale)
        b = source_coords(Equirect(W, W), pin, R, (W, 0), scale)
        assert max(np.abs(a[0] - b[0]).max(), np.abs(a[1] - b[1]).max()) < 0.05
    uv = np.random.default_rng(0).uniform(5, W - 5, (500, 2))
    assert np.degrees(np.abs(eye.rays_at(uv) - Equirect(W, W).rays_at(uv)).max()) < 0.01


def test_a_fisheye_mesh_maps_like_the_fisheye_eye_and_the_pose_turns_it():
    W = 960
    m = M.fisheye_mesh(190.0, width=W, height=W)
    eye, _ = MeshEye.from_mesh(m.xyz, m.uv, m.triangles(), W, W)
    pin = Pinhole.from_hfov(640, 480, 100.0)
    a = source_coords(eye, pin, np.eye(3))
    b = source_coords(Fisheye(W, W, 190.0), pin, np.eye(3))
    assert max(np.abs(a[0] - b[0]).max(), np.abs(a[1] - b[1]).max()) < 0.05
    # a pose of yaw 10 degrees: the view straight ahead reads what the unposed mesh shows 10 degrees
    # to the right (counter-clockwise about up turns the projection to the left)
    posed = Posed(eye, pose_rotation(10.0, 0.0, 0.0))
    ahead = np.array([[0.0, 0.0, 1.0]])
    right10 = np.array([[np.sin(np.radians(10)), 0.0, np.cos(np.radians(10))]])
    assert np.allclose(posed.project(ahead), eye.project(right10), atol=1e-6)
    # outside the mesh: no image
    assert np.isnan(eye.project(np.array([[0.0, 0.0, -1.0]]))).all()
