"""Mutated headers and meshes reach the parsers (CRCs recomputed) and only the project's own
errors come out: thousands of cases, each within a time and memory cap."""

from __future__ import annotations

import struct
import time
import tracemalloc
import zlib
from pathlib import Path

import numpy as np
from stereourban.video import matroska, mesh, spherical
from stereourban.video.eyes import read_metadata
from stereourban.video.probe import Refused, _layout, _projection

FIX = Path(__file__).parent / "fixtures" / "third_party"
MAX_CPU_S, MAX_BYTES = 0.1, 256 << 20
OURS = (matroska.MatroskaError, mesh.MeshError, Refused)
WORDS = [0, 1, 2, 8, 0x7F, 0xFF, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFF, 0xFFFFFFF0]


def mutate(buf: bytes, rng: np.random.Generator, lo: int = 0) -> bytes:
    """One of: bytes set at random, a 32-bit word set to an edge value, a cut, a repeated slice."""
    b = bytearray(buf)
    kind = rng.integers(4)
    at = int(rng.integers(lo, len(b)))
    if kind == 0:
        for _ in range(int(rng.integers(1, 5))):
            b[int(rng.integers(lo, len(b)))] = int(rng.integers(256))
    elif kind == 1 and at + 4 <= len(b):
        b[at:at + 4] = struct.pack(">I", WORDS[int(rng.integers(len(WORDS)))])
    elif kind == 2:
        del b[at:]
    else:
        n = int(rng.integers(1, 64))
        b[at:at] = b[at:at + n] * int(rng.integers(1, 4))
    return bytes(b)


def mp4_only_moov(path: Path) -> bytes:
    data = path.read_bytes()
    for typ, s, h, z in spherical._boxes(data, 0, len(data)):
        if typ == b"moov":
            return data[s:s + z]
    raise AssertionError("no moov")


def run_case(fn, data: bytes, traced: bool) -> float:
    """CPU seconds of one case (traced: its peak traced allocation in bytes instead)."""
    if traced:
        tracemalloc.reset_peak()
    t0 = time.process_time()
    try:
        fn(data)
    except OURS:
        pass
    return tracemalloc.get_traced_memory()[1] if traced else time.process_time() - t0


def mp4_case(tmp: Path):
    def case(data: bytes) -> None:
        tmp.write_bytes(data)
        meta = read_metadata(tmp, "mov,mp4,m4a,3gp,3g2,mj2")
        if meta["source"] != "none":
            layout, src = _layout(None, meta)
            _projection(meta, layout or "sbs", src or "content", None, None, 640, 320)
    return case


def mkv_case(tmp: Path):
    def case(data: bytes) -> None:
        tmp.write_bytes(data)
        read_metadata(tmp, "matroska,webm")
    return case


def mesh_case(encoding: bytes):
    def case(body: bytes) -> None:
        rest = encoding + (zlib.compress(body)[2:-4] if encoding == b"dfl8" else body)
        payload = b"\0\0\0\0" + struct.pack(">I", zlib.crc32(rest)) + rest
        meta = {"st3d": "sbs", "sv3d": "mesh", "private": payload, "source": "mp4 boxes (V2)", "bounds": None}
        _projection(meta, "sbs", "metadata", None, None, 640, 320)
    return case


def test_mutated_headers_and_meshes_raise_only_our_errors_within_the_caps(tmp_path):
    rng = np.random.default_rng(28)
    lattice = mesh.equirect_lattice(180.0, 180.0, 30.0)
    fish = mesh.fisheye_mesh(190.0, 30.0, 320, 320)
    meshes = [mesh.encode_mesh(lattice), mesh.encode_mesh(fish) + mesh.encode_mesh(fish)]
    moovs = [mp4_only_moov(FIX / "injector_v1_v2.mp4"), mp4_only_moov(FIX / "injector_v1_crop.mp4")]
    mkvs = [(FIX / "androidx_sample_last_cluster.mkv").read_bytes()[:6000],
            (FIX / "androidx_sample.mkv").read_bytes()[:6000], (FIX / "androidx_sample_av1.mkv").read_bytes()]
    plans = [(mp4_case(tmp_path / "m.mp4"), moovs, 900), (mkv_case(tmp_path / "m.mkv"), mkvs, 900),
             (mesh_case(b"raw "), meshes, 700), (mesh_case(b"dfl8"), meshes, 700)]
    cases = [(case, mutate(seeds[i % len(seeds)], rng, lo=8)) for case, seeds, n in plans for i in range(n)]
    cpu = np.array([run_case(case, data, False) for case, data in cases])
    tracemalloc.start()  # a second pass: tracing slows numpy's allocations several times over
    try:
        peak = np.array([run_case(case, data, True) for case, data in cases])
    finally:
        tracemalloc.stop()
    assert len(cases) == 3200
    assert cpu.max() < MAX_CPU_S, f"slowest case {cpu.max() * 1e3:.0f} ms"
    assert peak.max() < MAX_BYTES, f"largest case {peak.max() / 2**20:.0f} MiB"
