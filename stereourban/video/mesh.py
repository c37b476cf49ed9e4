"""Spherical Video V2 mesh projection (``mshp``): parse and build the payload, and describe a mesh.

Payload (the bytes of an MP4 ``mshp`` box after its size and fourcc, which is also what a
Matroska ``ProjectionPrivate`` holds): FullBox version and flags, the CRC32 of every byte after
the CRC, the encoding fourcc (``raw `` or ``dfl8``: raw deflate without zlib header), then one or
two ``mesh`` boxes (two: the left eye's, then the right's) and any boxes a parser ignores.

A ``mesh`` box is bit-packed, most significant bit first: a 31-bit coordinate count and that
many float32; a 31-bit vertex count and per vertex five zig-zag deltas (x, y, z, u, v indices
into the coordinates, ``ceil(log2(2 * coordinate_count))`` bits each); byte padding; a 31-bit
list count and per list an 8-bit texture id, an 8-bit type (0 triangles, 1 strip, 2 fan), a
31-bit index count and zig-zag index deltas (``ceil(log2(2 * vertex_count))`` bits), padding.
Positions are OpenGL axes (-Z forward, +X right, +Y up); uv have their origin bottom-left.
"""

from __future__ import annotations

import hashlib
import math
import struct
import zlib
from dataclasses import dataclass

import numpy as np


class MeshError(ValueError):
    """A malformed, truncated or corrupt mesh projection; the message says which."""


TRIANGLES, STRIP, FAN = 0, 1, 2
# ExoPlayer's ProjectionDecoder limits (a mesh past them plays as a plain sphere there), and ours
MAX_COORDINATES, MAX_VERTICES, MAX_INDICES = 10_000, 32_000, 128_000  # per mesh, per mesh, per list
MAX_LISTS = 64  # vertex lists per mesh
MAX_INFLATED = 4 << 20  # bytes a dfl8 payload may inflate to (a mesh at every cap needs < 1 MiB)
LATTICE_STEP_DEG, FISHEYE_STEP_DEG = 1.5, 2.0  # the project's meshes, within the caps (1 degree is past them)


@dataclass
class Mesh:
    """One mesh: unique vertices (positions and texture coordinates) and vertex lists."""

    xyz: np.ndarray  # (V, 3) float64, OpenGL axes
    uv: np.ndarray  # (V, 2) float64, origin bottom-left, 0..1 over the texture
    lists: list[tuple[int, int, np.ndarray]]  # (texture id, type, vertex indices)

    def triangles(self) -> np.ndarray:
        """(T, 3) vertex indices of every triangle of texture 0 (strips and fans expanded;
        degenerate triangles dropped)."""
        out = []
        for tex, kind, idx in self.lists:
            if tex != 0 or len(idx) < 3:
                continue
            if kind == TRIANGLES:
                n = len(idx) // 3 * 3
                out.append(idx[:n].reshape(-1, 3))
            elif kind == STRIP:
                k = np.arange(len(idx) - 2)
                a, b, c = idx[k], idx[k + 1], idx[k + 2]
                odd = k % 2 == 1  # every other triangle of a strip winds the other way
                out.append(np.stack([np.where(odd, b, a), np.where(odd, a, b), c], axis=1))
            elif kind == FAN:
                k = np.arange(1, len(idx) - 1)
                out.append(np.stack([np.full(len(k), idx[0]), idx[k], idx[k + 1]], axis=1))
            else:
                raise MeshError(f"mesh vertex list of unknown type {kind} (0 triangles, 1 strip, 2 fan)")
        if not out:
            raise MeshError("mesh has no triangles for the video texture (texture id 0)")
        tri = np.concatenate(out).astype(np.int64)
        ok = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])
        if not ok.any():
            raise MeshError("mesh has only degenerate triangles for the video texture")
        return tri[ok]


class _Bits:
    def __init__(self, data: bytes):
        self.data, self.pos = data, 0  # pos in bits

    def _need(self, end: int) -> None:
        if end > 8 * len(self.data):
            raise MeshError(f"mesh box truncated: needs {(end + 7) // 8} bytes, has {len(self.data)}")

    def read(self, n: int) -> int:
        if n == 0:
            return 0
        end = self.pos + n
        self._need(end)
        first, last = self.pos // 8, (end - 1) // 8
        chunk = int.from_bytes(self.data[first:last + 1], "big")
        chunk >>= (8 * (last + 1) - end)
        self.pos = end
        return chunk & ((1 << n) - 1)

    def read_many(self, n: int, count: int) -> np.ndarray:
        """``count`` fields of ``n`` bits each, vectorised; only the bytes they occupy are unpacked."""
        if count <= 0 or n == 0:
            return np.zeros(max(count, 0), np.int64)
        end = self.pos + n * count
        self._need(end)
        first = self.pos // 8
        raw = np.frombuffer(self.data, np.uint8, count=(end + 7) // 8 - first, offset=first)
        bits = np.unpackbits(raw)[self.pos - 8 * first:end - 8 * first]
        weights = (1 << np.arange(n - 1, -1, -1, dtype=np.int64))
        self.pos = end
        return bits.reshape(count, n).astype(np.int64) @ weights

    def align(self) -> None:
        self.pos = (self.pos + 7) // 8 * 8


class _BitWriter:
    def __init__(self):
        self.bits: list[np.ndarray] = []

    def write(self, value: int, n: int) -> None:
        self.write_many(np.array([value], np.int64), n)

    def write_many(self, values: np.ndarray, n: int) -> None:
        if n == 0 or len(values) == 0:
            return
        v = np.asarray(values, np.int64)[:, None]
        self.bits.append(((v >> np.arange(n - 1, -1, -1, dtype=np.int64)) & 1).astype(np.uint8).ravel())

    def align(self) -> None:
        n = sum(len(b) for b in self.bits)
        if n % 8:
            self.bits.append(np.zeros(8 - n % 8, np.uint8))

    def bytes(self) -> bytes:
        self.align()
        return np.packbits(np.concatenate(self.bits)).tobytes() if self.bits else b""


def _bits_for(count: int) -> int:
    return max(0, math.ceil(math.log2(count * 2))) if count > 0 else 0


def _unzigzag(z: np.ndarray) -> np.ndarray:
    return np.where(z % 2 == 0, z // 2, -(z + 1) // 2)


def _zigzag(d: np.ndarray) -> np.ndarray:
    return np.where(d >= 0, d * 2, -d * 2 - 1)


def _count(r: _Bits, what: str, cap: int) -> int:
    n = r.read(32)
    if n >> 31:
        raise MeshError(f"mesh box: {what} {n} has its reserved (sign) bit set")
    if n <= 0 or n > cap:
        raise MeshError(f"mesh box: {what} {n} outside 1..{cap}")
    return n


def parse_mesh(body: bytes) -> Mesh:
    """A ``mesh`` box's body (after its 8-byte header); MeshError for anything a player would refuse."""
    r = _Bits(body)
    n_coord = _count(r, "coordinate count", MAX_COORDINATES)
    r._need(32 + 32 * n_coord)
    with np.errstate(invalid="ignore"):  # NaN coordinates are refused below, by the vertices that use them
        coords = np.frombuffer(body, ">f4", count=n_coord, offset=4).astype(np.float64)
    r.pos = 32 + 32 * n_coord
    n_vert = _count(r, "vertex count", MAX_VERTICES)
    idx = np.cumsum(_unzigzag(r.read_many(_bits_for(n_coord), 5 * n_vert).reshape(n_vert, 5)), axis=0)
    if idx.min() < 0 or idx.max() >= n_coord:
        bad = int(idx.min()) if idx.min() < 0 else int(idx.max())
        raise MeshError(f"mesh box: a vertex refers to coordinate {bad} of {n_coord}")
    xyz, uv = coords[idx[:, :3]], coords[idx[:, 3:]]
    if not (np.isfinite(xyz).all() and np.isfinite(uv).all()):
        raise MeshError("mesh box: a vertex has a NaN or infinite coordinate")
    if (np.linalg.norm(xyz, axis=1) < 1e-6).any():
        raise MeshError("mesh box: a vertex sits at the sphere's centre (no direction)")
    if uv.min() < -1e-6 or uv.max() > 1 + 1e-6:
        raise MeshError(f"mesh box: texture coordinates {uv.min():.3g}..{uv.max():.3g} leave the frame (0..1)")
    r.align()
    n_lists = _count(r, "vertex list count", MAX_LISTS)
    vcsb = _bits_for(n_vert)
    lists = []
    for _ in range(n_lists):
        tex, kind = r.read(8), r.read(8)
        count = _count(r, "index count", MAX_INDICES)
        ind = np.cumsum(_unzigzag(r.read_many(vcsb, count)))
        if ind.min() < 0 or ind.max() >= n_vert:
            bad = int(ind.min()) if ind.min() < 0 else int(ind.max())
            raise MeshError(f"mesh box: a vertex list refers to vertex {bad} of {n_vert}")
        if kind not in (TRIANGLES, STRIP, FAN):
            raise MeshError(f"mesh vertex list of unknown type {kind} (0 triangles, 1 strip, 2 fan)")
        lists.append((tex, kind, ind.astype(np.int64)))
        r.align()
    return Mesh(np.clip(xyz, -1e6, 1e6), np.clip(uv, 0.0, 1.0), lists)


def encode_mesh(mesh: Mesh) -> bytes:
    """The ``mesh`` box (with its header) of ``mesh``: coordinates deduplicated, as the RFC packs them."""
    values = np.concatenate([mesh.xyz.ravel(), mesh.uv.ravel()]).astype(">f4")
    coords, inverse = np.unique(values, return_inverse=True)
    n_v = len(mesh.xyz)
    longest = max((len(ind) for _, _, ind in mesh.lists), default=0)
    if len(coords) > MAX_COORDINATES or n_v > MAX_VERTICES or longest > MAX_INDICES or len(mesh.lists) > MAX_LISTS:
        raise ValueError(f"mesh of {len(coords)} coordinates, {n_v} vertices, lists up to {longest} indices: past "
                         f"the caps ({MAX_COORDINATES}, {MAX_VERTICES}, {MAX_INDICES}) players hold to; use a coarser step")
    idx = np.concatenate([inverse[:3 * n_v].reshape(n_v, 3), inverse[3 * n_v:].reshape(n_v, 2)], axis=1)
    w = _BitWriter()
    w.write(len(coords), 32)
    w.bits.append(np.unpackbits(np.frombuffer(coords.astype(">f4").tobytes(), np.uint8)))
    w.write(n_v, 32)
    d = np.diff(np.concatenate([np.zeros((1, 5), np.int64), idx]), axis=0)
    w.write_many(_zigzag(d).ravel(), _bits_for(len(coords)))
    w.align()
    w.write(len(mesh.lists), 32)
    for tex, kind, ind in mesh.lists:
        w.write(tex, 8)
        w.write(kind, 8)
        w.write(len(ind), 32)
        w.write_many(_zigzag(np.diff(np.concatenate([[0], np.asarray(ind, np.int64)]))), _bits_for(n_v))
        w.align()
    body = w.bytes()
    return struct.pack(">I4s", 8 + len(body), b"mesh") + body


def parse_mshp(payload: bytes) -> list[Mesh]:
    """The meshes of an ``mshp`` payload (FullBox version/flags first); one or two."""
    if len(payload) < 12:
        raise MeshError(f"mshp payload truncated: {len(payload)} bytes (needs at least 12)")
    if payload[0] != 0:
        raise MeshError(f"mshp version {payload[0]} is not supported (0)")
    crc, fourcc = struct.unpack(">I4s", payload[4:12])
    actual = zlib.crc32(payload[8:]) & 0xFFFFFFFF
    if actual != crc:
        raise MeshError(f"mshp CRC mismatch: stored {crc:08x}, computed {actual:08x} (corrupt or truncated)")
    data = payload[12:]
    if fourcc == b"dfl8":
        inflate = zlib.decompressobj(-15)
        try:
            data = inflate.decompress(data, MAX_INFLATED)
        except zlib.error as e:
            raise MeshError(f"mshp dfl8 data does not inflate: {e}") from None
        if inflate.unconsumed_tail:
            raise MeshError(f"mshp dfl8 data inflates past {MAX_INFLATED} bytes (no mesh within the caps needs that)")
    elif fourcc != b"raw ":
        raise MeshError(f"mshp encoding {fourcc!r} is not supported (raw, dfl8)")
    meshes, off = [], 0
    while off + 8 <= len(data):
        size, typ = struct.unpack(">I4s", data[off:off + 8])
        if size < 8 or off + size > len(data):
            raise MeshError(f"mshp: box {typ!r} of {size} bytes runs past the end ({len(data) - off} left)")
        if typ == b"mesh":
            if len(meshes) == 2:
                raise MeshError("mshp holds more than two mesh boxes (the RFC allows one or two)")
            meshes.append(parse_mesh(data[off + 8:off + size]))
        off += size
    if not meshes:
        raise MeshError("mshp holds no mesh box")
    return meshes


def encode_mshp(meshes: list[Mesh], encoding: str = "dfl8") -> bytes:
    """An ``mshp`` payload (FullBox version/flags, CRC, encoding, meshes)."""
    body = b"".join(encode_mesh(m) for m in meshes)
    if encoding == "dfl8":
        c = zlib.compressobj(9, zlib.DEFLATED, -15)
        body, fourcc = c.compress(body) + c.flush(), b"dfl8"
    elif encoding == "raw":
        fourcc = b"raw "
    else:
        raise ValueError(f"unknown mshp encoding {encoding!r} (raw, dfl8)")
    rest = fourcc + body
    return b"\0\0\0\0" + struct.pack(">I", zlib.crc32(rest) & 0xFFFFFFFF) + rest


def digest(payload: bytes) -> str:
    return hashlib.sha256(payload).hexdigest()


# ---------------------------------------------------------------- meshes the project makes
def _lattice_triangles(rows: int, cols: int) -> np.ndarray:
    """Triangles of a (rows x cols) vertex lattice, counter-clockwise seen from the centre."""
    r, c = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
    a = (r * cols + c).ravel()
    b, d, e = a + 1, a + cols, a + cols + 1
    return np.concatenate([np.stack([a, d, b], 1), np.stack([b, d, e], 1)]).ravel()


def equirect_lattice(hfov_deg: float = 180.0, vfov_deg: float = 180.0, step_deg: float = LATTICE_STEP_DEG) -> Mesh:
    """A mesh for an equirect eye of ``hfov`` x ``vfov`` degrees: a lattice of directions whose
    uv are their longitude and latitude, linearly (what YouTube's VR180 'mesh' streams hold)."""
    lon = np.radians(np.linspace(-hfov_deg / 2, hfov_deg / 2, int(round(hfov_deg / step_deg)) + 1))
    lat = np.radians(np.linspace(vfov_deg / 2, -vfov_deg / 2, int(round(vfov_deg / step_deg)) + 1))
    LAT, LON = np.meshgrid(lat, lon, indexing="ij")
    xyz = np.stack([np.cos(LAT) * np.sin(LON), np.sin(LAT), -np.cos(LAT) * np.cos(LON)], -1).reshape(-1, 3)
    u = LON / np.radians(hfov_deg) + 0.5
    v = LAT / np.radians(vfov_deg) + 0.5  # bottom-left origin: up is v = 1
    uv = np.stack([u, v], -1).reshape(-1, 2)
    return Mesh(xyz, uv, [(0, TRIANGLES, _lattice_triangles(len(lat), len(lon)))])


def fisheye_mesh(fov_deg: float, step_deg: float = FISHEYE_STEP_DEG, width: int = 1, height: int = 1) -> Mesh:
    """An equidistant fisheye mesh (a VR180 camera's): rings of directions around the optical
    axis whose uv lie at radius proportional to their angle, the image circle inscribed in a
    ``width`` x ``height`` eye (diameter: the smaller side), as ``geometry.camera.Fisheye`` lays it out."""
    half = fov_deg / 2
    thetas = np.radians(np.linspace(0, half, int(round(half / step_deg)) + 1))
    n_phi = max(12, int(round(360 / step_deg)))
    phi = np.linspace(0, 2 * np.pi, n_phi, endpoint=False)
    TH, PH = np.meshgrid(thetas[1:], phi, indexing="ij")
    s = np.sin(TH)
    # PH is the angle in the image (x right, y down); GL axes have +y up
    dirs = np.stack([s * np.cos(PH), -s * np.sin(PH), -np.cos(TH)], -1).reshape(-1, 3)
    rad = (TH / np.radians(half)).reshape(-1) * min(width, height) / 2  # pixels from the centre
    u = 0.5 + rad * np.cos(PH).reshape(-1) / width
    v = 0.5 - rad * np.sin(PH).reshape(-1) / height  # image y down is texture v down
    xyz = np.concatenate([[[0.0, 0.0, -1.0]], dirs])
    uv = np.concatenate([[[0.5, 0.5]], np.stack([u, v], -1)])
    tris = []
    for k in range(n_phi):  # the centre fan
        tris.append([0, 1 + k, 1 + (k + 1) % n_phi])
    for i in range(len(thetas) - 2):
        for k in range(n_phi):
            a, b = 1 + i * n_phi + k, 1 + i * n_phi + (k + 1) % n_phi
            c, d = a + n_phi, b + n_phi
            tris += [[a, c, b], [b, c, d]]
    return Mesh(xyz, uv, [(0, TRIANGLES, np.asarray(tris, np.int64).ravel())])


def describe(mesh: Mesh) -> dict:
    """What kind of mesh this is: an equirect lattice (with its bounds), an equidistant fisheye
    (with its field of view), or some other mesh; with its size and angular coverage."""
    d = mesh.xyz / np.linalg.norm(mesh.xyz, axis=1, keepdims=True)
    lon = np.degrees(np.arctan2(d[:, 0], -d[:, 2]))
    lat = np.degrees(np.arcsin(np.clip(d[:, 1], -1, 1)))
    theta = np.degrees(np.arccos(np.clip(-d[:, 2], -1, 1)))
    out = {"vertices": int(len(mesh.xyz)), "triangles": int(len(mesh.triangles())),
           "yaw_deg": [round(float(lon.min()), 2), round(float(lon.max()), 2)],
           "pitch_deg": [round(float(lat.min()), 2), round(float(lat.max()), 2)],
           "max_off_axis_deg": round(float(theta.max()), 2)}
    A = np.stack([lon, np.ones_like(lon)], 1)
    res_u = np.linalg.lstsq(A, mesh.uv[:, 0], rcond=None)[1]
    B = np.stack([lat, np.ones_like(lat)], 1)
    res_v = np.linalg.lstsq(B, mesh.uv[:, 1], rcond=None)[1]
    if len(mesh.uv) > 3 and float(np.sqrt((res_u.sum() + res_v.sum()) / len(mesh.uv))) < 1e-4:
        out["kind"] = "equirect-lattice"
        return out
    centre = mesh.uv[np.argmin(theta)]
    radius = np.hypot(*(mesh.uv - centre).T)
    C = np.stack([theta, np.ones_like(theta)], 1)
    res_r = np.linalg.lstsq(C, radius, rcond=None)[1]
    if len(mesh.uv) > 3 and float(np.sqrt(res_r.sum() / len(mesh.uv))) < 1e-4:
        out["kind"] = "fisheye"
        out["fov_deg"] = round(2 * float(theta.max()), 2)
        return out
    out["kind"] = "mesh"
    return out
