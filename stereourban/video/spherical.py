"""Google's spherical video metadata (v2) in MP4 files: read and write ``st3d`` / ``sv3d``.

The boxes live inside the video track's sample entry (``moov/trak/mdia/minf/stbl/stsd/avc1``),
as Google's spatial-media injector writes them:

- ``st3d``: full box + 1 byte stereo mode (0 mono, 1 top-bottom, 2 left-right, 4 right-left);
- ``sv3d`` > ``svhd`` (source name) + ``proj`` > ``prhd`` (yaw, pitch, roll, 16.16 degrees) and one of
  ``equi`` (bounds top, bottom, left, right as 0.32 fractions of the frame cropped away),
  ``cbmp`` (cube map) or ``mshp`` (mesh, e.g. YouTube's VR180 fisheye).

FFmpeg's mov muxer drops them on re-encode unless run at ``-strict unofficial``; PyAV cannot
set stream side data, so ``inject`` rewrites the box tree of a finished file instead.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

from ..workspace import atomic_write_bytes

CONTAINERS = {b"moov", b"trak", b"mdia", b"minf", b"stbl", b"sv3d", b"proj", b"edts", b"udta", b"dinf"}
VISUAL_ENTRIES = {b"avc1", b"avc3", b"hvc1", b"hev1", b"vp09", b"av01", b"mp4v"}
STEREO_MODES = {0: "mono", 1: "tb", 2: "sbs", 3: "custom", 4: "rl"}


@dataclass(frozen=True)
class SphericalInfo:
    stereo: str | None  # 'mono', 'tb', 'sbs', 'rl', or None when there is no st3d box
    projection: str | None  # 'equirect', 'cubemap', 'mesh', or None when there is no sv3d box
    bounds: tuple[float, float, float, float] | None  # equirect crop (top, bottom, left, right), fractions
    yaw_pitch_roll: tuple[float, float, float] | None = None
    private: bytes = b""  # the projection box's payload (for a mesh: the mshp bytes, see video/mesh.py)

    @property
    def hfov_deg(self) -> float | None:
        """Horizontal field of view of the full frame's projection, from the equirect bounds."""
        if self.bounds is None:
            return None
        return 360.0 * (1.0 - self.bounds[2] - self.bounds[3])

    @property
    def vfov_deg(self) -> float | None:
        if self.bounds is None:
            return None
        return 180.0 * (1.0 - self.bounds[0] - self.bounds[1])


def _boxes(buf: bytes, off: int, end: int):
    """Yield (type, start, header_size, size) of the boxes in buf[off:end]."""
    while off + 8 <= end:
        size, typ = struct.unpack(">I4s", buf[off:off + 8])
        hdr = 8
        if size == 1:
            if off + 16 > end:
                return
            size = struct.unpack(">Q", buf[off + 8:off + 16])[0]
            hdr = 16
        elif size == 0:
            size = end - off
        if size < hdr or off + size > end:
            return  # truncated or corrupt: stop, never read past the end
        yield typ, off, hdr, size
        off += size


def _children_start(typ: bytes, off: int, hdr: int) -> int | None:
    if typ in CONTAINERS:
        return off + hdr
    if typ == b"stsd":
        return off + hdr + 8  # version/flags + entry count
    if typ in VISUAL_ENTRIES:
        return off + hdr + 78  # VisualSampleEntry fields
    return None


def _find_video_entry(buf: bytes) -> list[tuple[bytes, int, int, int]] | None:
    """Path of boxes from the top level down to the first video sample entry."""
    def walk(off: int, end: int, path: list) -> list | None:
        for typ, start, hdr, size in _boxes(buf, off, end):
            here = path + [(typ, start, hdr, size)]
            if typ == b"hdlr" and buf[start + hdr + 8:start + hdr + 12] != b"vide":
                return None  # not a video track
            if typ in VISUAL_ENTRIES:
                return here
            child = _children_start(typ, start, hdr)
            if child is not None:
                found = walk(child, start + size, here)
                if found:
                    return found
        return None
    # look into each trak separately so an audio track's handler does not stop the search
    for typ, start, hdr, size in _boxes(buf, 0, len(buf)):
        if typ == b"moov":
            for t2, s2, h2, z2 in _boxes(buf, start + hdr, start + size):
                if t2 == b"trak":
                    found = walk(s2 + h2, s2 + z2, [(typ, start, hdr, size), (t2, s2, h2, z2)])
                    if found:
                        return found
    return None


def _moov_bytes(path: Path) -> bytes:
    """The top-level moov box alone, found by seeking (media files can be many GB)."""
    with open(path, "rb") as f:
        f.seek(0, 2)
        end = f.tell()
        off = 0
        while off + 8 <= end:
            f.seek(off)
            head = f.read(16)
            size, typ = struct.unpack(">I4s", head[:8])
            if size == 1 and len(head) == 16:
                size = struct.unpack(">Q", head[8:16])[0]
            elif size == 0:
                size = end - off
            if size < 8 or off + size > end:
                return b""
            if typ == b"moov":
                f.seek(off)
                return f.read(size)
            off += size
    return b""


def read(path: str | Path) -> SphericalInfo:
    """Spherical metadata of an MP4/MOV file (all None for other files or none present)."""
    data = _moov_bytes(Path(path))
    entry = _find_video_entry(data)
    stereo = projection = None
    bounds = ypr = None
    private = b""
    if entry:
        typ, start, hdr, size = entry[-1]
        for t, s, h, z in _boxes(data, start + hdr + 78, start + size):
            if t == b"st3d" and z >= h + 5:
                stereo = STEREO_MODES.get(data[s + h + 4], f"unknown({data[s + h + 4]})")
            elif t == b"sv3d":
                for t2, s2, h2, z2 in _boxes(data, s + h, s + z):
                    if t2 != b"proj":
                        continue
                    for t3, s3, h3, z3 in _boxes(data, s2 + h2, s2 + z2):
                        body = data[s3 + h3 + 4:s3 + z3]
                        if t3 == b"prhd" and len(body) >= 12:
                            ypr = tuple(v / 65536.0 for v in struct.unpack(">iii", body[:12]))
                        elif t3 == b"equi" and len(body) >= 16:
                            projection = "equirect"
                            bounds = tuple(v / 2**32 for v in struct.unpack(">IIII", body[:16]))
                        elif t3 == b"cbmp":
                            projection = "cubemap"
                        elif t3 == b"mshp":
                            projection = "mesh"
                            private = bytes(data[s3 + h3:s3 + z3])
    return SphericalInfo(stereo, projection, bounds, ypr, private)


def _full_box(typ: bytes, body: bytes) -> bytes:
    return struct.pack(">I4s", 8 + 4 + len(body), typ) + b"\0\0\0\0" + body


def _box(typ: bytes, body: bytes) -> bytes:
    return struct.pack(">I4s", 8 + len(body), typ) + body


def equi_payload(bounds: tuple[float, float, float, float]) -> bytes:
    """An ``equi`` box's payload (FullBox version/flags and the 0.32 crop bounds)."""
    return b"\0\0\0\0" + struct.pack(">IIII", *(min(int(round(b * 2**32)), 2**32 - 1) for b in bounds))


def build_boxes(stereo: str, bounds: tuple[float, float, float, float] | None = None, mesh: bytes = b"",
                yaw_pitch_roll: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> bytes:
    """st3d + sv3d boxes as Google's injector writes them: an ``equi`` projection with ``bounds``,
    or an ``mshp`` one with the payload ``mesh`` (video/mesh.py ``encode_mshp``)."""
    mode = {v: k for k, v in STEREO_MODES.items()}[stereo]
    st3d = _full_box(b"st3d", bytes([mode]))
    svhd = _full_box(b"svhd", b"StereoUrban synthetic renderer\0")
    prhd = _full_box(b"prhd", struct.pack(">iii", *(int(round(v * 65536)) for v in yaw_pitch_roll)))
    data = _box(b"mshp", mesh) if mesh else _box(b"equi", equi_payload(bounds or (0.0, 0.0, 0.0, 0.0)))
    return st3d + _box(b"sv3d", svhd + _box(b"proj", prhd + data))


def inject(path: str | Path, stereo: str, bounds: tuple[float, float, float, float] | None = None,
           mesh: bytes = b"", yaw_pitch_roll: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
    """Add st3d/sv3d (see ``build_boxes``) to the video sample entry of an MP4 in place (atomically).

    Box sizes on the path up are grown; chunk offsets (stco/co64) are shifted when moov
    precedes mdat.
    """
    path = Path(path)
    data = bytearray(path.read_bytes())
    entry = _find_video_entry(bytes(data))
    if entry is None:
        raise ValueError(f"{path}: no video sample entry to carry spherical metadata")
    extra = build_boxes(stereo, bounds, mesh, yaw_pitch_roll)
    typ, start, hdr, size = entry[-1]
    insert_at = start + size
    for _, s, h, z in entry:
        if h != 8:
            raise ValueError(f"{path}: 64-bit box sizes on the metadata path are not supported")
        struct.pack_into(">I", data, s, z + len(extra))
    moov_start = entry[0][1]
    data[insert_at:insert_at] = extra
    # if media data follows the moov box, every chunk offset moved by len(extra)
    mdat_after = any(t == b"mdat" and s > moov_start for t, s, h, z in _boxes(bytes(data), 0, len(data)))
    if mdat_after:
        _shift_chunk_offsets(data, moov_start, len(extra))
    atomic_write_bytes(path, bytes(data))


def _shift_chunk_offsets(data: bytearray, moov_start: int, delta: int) -> None:
    buf = bytes(data)

    def walk(off: int, end: int) -> None:
        for typ, s, h, z in _boxes(buf, off, end):
            if typ == b"stco":
                n = struct.unpack(">I", buf[s + h + 4:s + h + 8])[0]
                for i in range(n):
                    p = s + h + 8 + 4 * i
                    struct.pack_into(">I", data, p, struct.unpack(">I", buf[p:p + 4])[0] + delta)
            elif typ == b"co64":
                n = struct.unpack(">I", buf[s + h + 4:s + h + 8])[0]
                for i in range(n):
                    p = s + h + 8 + 8 * i
                    struct.pack_into(">Q", data, p, struct.unpack(">Q", buf[p:p + 8])[0] + delta)
            elif typ in CONTAINERS:
                walk(s + h, s + z)

    for typ, s, h, z in _boxes(buf, 0, len(buf)):
        if typ == b"moov" and s == moov_start:
            walk(s + h, s + z)
