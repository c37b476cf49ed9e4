"""Matroska / WebM: read a video track's ``StereoMode`` and ``Projection`` from the file's header.

FFmpeg reads a Matroska equirect ``Projection`` into side data but not a mesh, so the project
reads the EBML itself: the EBML header, the ``Segment``, its ``Tracks`` and the first video
``TrackEntry``'s ``Video`` element with ``StereoMode`` (0 mono, 1 left-right, 2 bottom-top,
3 top-bottom, 11 right-left, 15 stereo-custom) and ``Projection`` (``ProjectionType`` 0-3,
``ProjectionPrivate``: the bytes of the MP4 box after its size and fourcc, ``ProjectionPose*``).

The file is walked, never loaded: level-1 elements are stepped over by their sizes (a few bytes
read each), ``Tracks`` is found directly where it comes before the clusters, through the
``SeekHead`` where it comes after them (FFmpeg and mkvmerge both accept that), and by walking
on otherwise. Unknown-size Segments run to the end of the file; unknown-size Clusters (live
streams) end at the first element that cannot be their child, as the specification says. So a
10 GB file costs what its header costs, and no element can ask for more than ``MAX_READ``.
The writer of the synthetic source's WebMs is ``synth/webm.py``.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

from . import stereo_modes

EBML, SEGMENT, SEEKHEAD, SEEK, SEEKID, SEEKPOS = 0x1A45DFA3, 0x18538067, 0x114D9B74, 0x4DBB, 0x53AB, 0x53AC
INFO, TIMESCALE, DURATION, MUXAPP, WRITEAPP = 0x1549A966, 0x2AD7B1, 0x4489, 0x4D80, 0x5741
TRACKS, TRACKENTRY, TRACKNUMBER, TRACKUID, TRACKTYPE, CODECID = 0x1654AE6B, 0xAE, 0xD7, 0x73C5, 0x83, 0x86
VIDEO, PIXELWIDTH, PIXELHEIGHT, STEREOMODE = 0xE0, 0xB0, 0xBA, 0x53B8
PROJECTION, PROJ_TYPE, PROJ_PRIVATE, PROJ_YAW, PROJ_PITCH, PROJ_ROLL = 0x7670, 0x7671, 0x7672, 0x7673, 0x7674, 0x7675
CLUSTER, TIMESTAMP, SIMPLEBLOCK, CUES, CUEPOINT, CUETIME, CUETRACKPOS, CUETRACK, CUECLUSTERPOS = (
    0x1F43B675, 0xE7, 0xA3, 0x1C53BB6B, 0xBB, 0xB3, 0xB7, 0xF7, 0xF1)
DOCTYPE, VOID, CRC32 = 0x4282, 0xEC, 0xBF
# what may sit inside a Cluster: Timestamp, SilentTracks, Position, PrevSize, SimpleBlock,
# BlockGroup, EncryptedBlock, Void, CRC-32; any other id ends an unknown-size Cluster
CLUSTER_CHILDREN = {TIMESTAMP, 0x5854, 0xA7, 0xAB, SIMPLEBLOCK, 0xA0, 0xAF, VOID, CRC32}

STEREO_MODES = stereo_modes.MATROSKA  # StereoMode -> layout
PROJECTION_TYPES = {0: "rectangular", 1: "equirect", 2: "cubemap", 3: "mesh"}
MAX_READ = 16 << 20  # the most one header element (Tracks, SeekHead) may make us read
MAX_STEPS = 200_000  # elements stepped over before giving up on finding Tracks
UNKNOWN = -1


class MatroskaError(ValueError):
    """A Matroska file whose header or tracks cannot be read; the message says where."""


@dataclass(frozen=True)
class TrackProjection:
    stereo: str | None  # 'mono', 'sbs', 'tb', 'rl', 'custom', ... or None without StereoMode
    projection: str | None  # 'rectangular', 'equirect', 'cubemap', 'mesh' or None without Projection
    private: bytes  # ProjectionPrivate
    yaw_pitch_roll: tuple[float, float, float]
    doctype: str


# ---------------------------------------------------------------- EBML primitives
def _vint(buf: bytes, off: int, keep_marker: bool) -> tuple[int, int]:
    if off >= len(buf):
        raise MatroskaError(f"truncated at byte {off}")
    first = buf[off]
    length = 1
    while length <= 8 and not first & (0x80 >> (length - 1)):
        length += 1
    if length > 8 or off + length > len(buf):
        raise MatroskaError(f"bad EBML variable-length number at byte {off}")
    value = first if keep_marker else first & (0xFF >> length)
    for b in buf[off + 1:off + length]:
        value = (value << 8) | b
    return value, length


def _head(buf: bytes, off: int) -> tuple[int, int, int]:
    """(id, header length, data size or UNKNOWN) of the element at buf[off]."""
    eid, n = _vint(buf, off, True)
    size, m = _vint(buf, off + n, False)
    return eid, n + m, UNKNOWN if size == (1 << (7 * m)) - 1 else size


def elements(buf: bytes, off: int, end: int):
    """Yield (id, data start, data size) of the elements in buf[off:end]; an unknown size is
    refused here (only Segments and Clusters may have one, and those are walked in the file)."""
    while off < end:
        eid, hdr, size = _head(buf, off)
        start = off + hdr
        if size == UNKNOWN:
            raise MatroskaError(f"element {eid:#x} at byte {off} has an unknown size where none is allowed")
        if start + size > end:
            raise MatroskaError(f"element {eid:#x} at byte {off} runs past its parent ({start + size} > {end})")
        yield eid, start, size
        off = start + size


def _uint(b: bytes) -> int:
    return int.from_bytes(b, "big") if b else 0


def _float(b: bytes) -> float:
    if len(b) == 4:
        return struct.unpack(">f", b)[0]
    if len(b) == 8:
        return struct.unpack(">d", b)[0]
    return 0.0


class _Reader:
    """Bounded reads of an open file: element heads at any offset, bodies up to ``MAX_READ``."""

    def __init__(self, f, size: int):
        self.f, self.size, self.steps = f, size, 0

    def head(self, off: int) -> tuple[int, int, int]:
        """(id, data start, data size or UNKNOWN) of the element at ``off``."""
        self.steps += 1
        if self.steps > MAX_STEPS:
            raise MatroskaError(f"no Tracks element within the first {MAX_STEPS} elements")
        self.f.seek(off)
        try:
            eid, hdr, size = _head(self.f.read(12), 0)
        except MatroskaError:
            raise MatroskaError(f"no valid element header at byte {off} of {self.size}") from None
        return eid, off + hdr, size

    def body(self, start: int, size: int, what: str) -> bytes:
        if size > MAX_READ:
            raise MatroskaError(f"{what} at byte {start} claims {size} bytes (more than {MAX_READ} is never read)")
        if start + size > self.size:
            raise MatroskaError(f"{what} at byte {start} runs past the end of the file ({start + size} > {self.size})")
        self.f.seek(start)
        return self.f.read(size)


def read_projection(path: str | Path) -> TrackProjection:
    """StereoMode and Projection of the first video track (the header is read, never the clusters)."""
    path = Path(path)
    with open(path, "rb") as f:
        f.seek(0, 2)
        r = _Reader(f, f.tell())
        if r.size == 0:
            raise MatroskaError("empty file")
        eid, start, size = r.head(0)
        if eid != EBML or size == UNKNOWN:
            raise MatroskaError("not an EBML file (no EBML header at byte 0)")
        header = r.body(start, size, "the EBML header")
        doctype = next((header[s:s + z].decode("ascii", "replace") for i, s, z in elements(header, 0, len(header))
                        if i == DOCTYPE), "matroska")
        off = start + size
        while off < r.size:
            eid, start, size = r.head(off)
            if eid == SEGMENT:
                end = r.size if size == UNKNOWN else min(r.size, start + size)  # a cut file still has its header
                return _tracks(r.body(*_find_tracks(r, start, end), "Tracks"), doctype)
            if size == UNKNOWN:
                break
            off = start + size
        raise MatroskaError("no Segment element after the EBML header")


def _find_tracks(r: _Reader, seg: int, end: int) -> tuple[int, int]:
    """(data start, size) of the Segment's Tracks: walked to, or reached through the SeekHead."""
    off = seg
    while off < end:
        try:
            eid, start, size = r.head(off)
        except MatroskaError as e:
            if r.steps > MAX_STEPS:
                raise
            raise MatroskaError(f"no Tracks element before byte {off} ({e})") from None
        if eid == TRACKS:
            if size == UNKNOWN:
                raise MatroskaError(f"Tracks at byte {off} has an unknown size")
            return start, size
        if eid == SEEKHEAD and size != UNKNOWN:
            for pos in _seeks(r.body(start, size, "SeekHead"), TRACKS):
                try:
                    eid2, start2, size2 = r.head(seg + pos)
                except MatroskaError:
                    continue
                if eid2 == TRACKS and size2 != UNKNOWN:
                    return start2, size2
        if size == UNKNOWN:
            if eid != CLUSTER:
                raise MatroskaError(f"element {eid:#x} at byte {off} has an unknown size (only a Cluster may)")
            off = _cluster_end(r, start, end)
        else:
            off = start + size
    raise MatroskaError("no Tracks element in the Segment")


def _seeks(body: bytes, wanted: int) -> list[int]:
    """Segment positions the SeekHead gives for element id ``wanted``."""
    out = []
    for eid, s, z in elements(body, 0, len(body)):
        if eid == SEEK:
            kids = {i: body[a:a + n] for i, a, n in elements(body, s, s + z)}
            if _uint(kids.get(SEEKID, b"")) == wanted and SEEKPOS in kids:
                out.append(_uint(kids[SEEKPOS]))
    return out


def _cluster_end(r: _Reader, off: int, end: int) -> int:
    """Where an unknown-size Cluster starting its children at ``off`` ends."""
    while off < end:
        eid, start, size = r.head(off)
        if eid not in CLUSTER_CHILDREN:
            return off
        if size == UNKNOWN:
            raise MatroskaError(f"element {eid:#x} at byte {off} inside a Cluster has an unknown size")
        off = start + size
    return end


def _tracks(buf: bytes, doctype: str) -> TrackProjection:
    for eid, s, z in elements(buf, 0, len(buf)):
        if eid != TRACKENTRY:
            continue
        kids = {i: (a, n) for i, a, n in elements(buf, s, s + z)}
        if TRACKTYPE not in kids or _uint(buf[kids[TRACKTYPE][0]:sum(kids[TRACKTYPE])]) != 1 or VIDEO not in kids:
            continue
        vs, vz = kids[VIDEO]
        stereo = projection = None
        private, ypr = b"", [0.0, 0.0, 0.0]
        for i, a, n in elements(buf, vs, vs + vz):
            if i == STEREOMODE:
                mode = _uint(buf[a:a + n])
                stereo = STEREO_MODES.get(mode, f"unknown({mode})")
            elif i == PROJECTION:
                projection = "rectangular"
                for j, b, m in elements(buf, a, a + n):
                    if j == PROJ_TYPE:
                        t = _uint(buf[b:b + m])
                        projection = PROJECTION_TYPES.get(t, f"unknown({t})")
                    elif j == PROJ_PRIVATE:
                        private = bytes(buf[b:b + m])
                    elif j in (PROJ_YAW, PROJ_PITCH, PROJ_ROLL):
                        ypr[j - PROJ_YAW] = _float(buf[b:b + m])
        return TrackProjection(stereo, projection, private, tuple(ypr), doctype)
    raise MatroskaError("no video track")
