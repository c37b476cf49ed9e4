"""Matroska / WebM: read a video track's ``StereoMode`` and ``Projection``, and write small WebM files.

FFmpeg reads a Matroska equirect ``Projection`` into side data but not a mesh, so the project
reads the EBML itself: the EBML header, the ``Segment``, its ``Tracks`` and the first video
``TrackEntry``'s ``Video`` element with ``StereoMode`` (0 mono, 1 left-right, 2 bottom-top,
3 top-bottom, 11 right-left, 15 stereo-custom) and ``Projection`` (``ProjectionType`` 0-3,
``ProjectionPrivate``: the bytes of the MP4 box after its size and fourcc, ``ProjectionPose*``).

``write_webm`` muxes already-encoded VP9 packets with those elements (the synthetic source's
WebM: FFmpeg's muxer cannot write a mesh), with a SeekHead and Cues so that players and FFmpeg
seek as in any WebM.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

EBML, SEGMENT, SEEKHEAD, SEEK, SEEKID, SEEKPOS = 0x1A45DFA3, 0x18538067, 0x114D9B74, 0x4DBB, 0x53AB, 0x53AC
INFO, TIMESCALE, DURATION, MUXAPP, WRITEAPP = 0x1549A966, 0x2AD7B1, 0x4489, 0x4D80, 0x5741
TRACKS, TRACKENTRY, TRACKNUMBER, TRACKUID, TRACKTYPE, CODECID = 0x1654AE6B, 0xAE, 0xD7, 0x73C5, 0x83, 0x86
VIDEO, PIXELWIDTH, PIXELHEIGHT, STEREOMODE = 0xE0, 0xB0, 0xBA, 0x53B8
PROJECTION, PROJ_TYPE, PROJ_PRIVATE, PROJ_YAW, PROJ_PITCH, PROJ_ROLL = 0x7670, 0x7671, 0x7672, 0x7673, 0x7674, 0x7675
CLUSTER, TIMESTAMP, SIMPLEBLOCK, CUES, CUEPOINT, CUETIME, CUETRACKPOS, CUETRACK, CUECLUSTERPOS = (
    0x1F43B675, 0xE7, 0xA3, 0x1C53BB6B, 0xBB, 0xB3, 0xB7, 0xF7, 0xF1)
DOCTYPE = 0x4282

STEREO_MODES = {0: "mono", 1: "sbs", 2: "bt", 3: "tb", 11: "rl", 15: "custom"}
PROJECTION_TYPES = {0: "rectangular", 1: "equirect", 2: "cubemap", 3: "mesh"}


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


UNKNOWN = -1


def elements(buf: bytes, off: int, end: int):
    """Yield (id, data start, data size) of the elements in buf[off:end] (size -1: unknown)."""
    while off < end:
        eid, n = _vint(buf, off, True)
        size, m = _vint(buf, off + n, False)
        start = off + n + m
        if size == (1 << (7 * m)) - 1:
            yield eid, start, UNKNOWN
            return  # an unknown-size element runs to its parent's end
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


def read_projection(path: str | Path, max_header: int = 16 << 20) -> TrackProjection:
    """StereoMode and Projection of the first video track (the header is read, never the clusters)."""
    with open(path, "rb") as f:
        buf = f.read(max_header)
    try:
        eid, start, size = next(elements(buf, 0, len(buf)))
    except StopIteration:
        raise MatroskaError("empty file") from None
    if eid != EBML:
        raise MatroskaError("not an EBML file")
    doctype = next((buf[s:s + z].decode("ascii", "replace") for i, s, z in elements(buf, start, start + size)
                    if i == DOCTYPE), "matroska")
    off = start + size
    for eid, s, z in elements(buf, off, len(buf)):
        if eid != SEGMENT:
            continue
        seg_end = len(buf) if z == UNKNOWN else min(len(buf), s + z)
        for eid2, s2, z2 in _level1(buf, s, seg_end):
            if eid2 == TRACKS:
                return _tracks(buf, s2, s2 + z2, doctype)
            if eid2 == CLUSTER:
                break
        break
    raise MatroskaError("no Tracks element before the first cluster")


def _level1(buf: bytes, off: int, end: int):
    """Level-1 elements; stops quietly at the first one that does not fit in what was read."""
    while off < end:
        try:
            eid, n = _vint(buf, off, True)
            size, m = _vint(buf, off + n, False)
        except MatroskaError:
            return
        start = off + n + m
        if size == (1 << (7 * m)) - 1 or start + size > end:
            yield eid, start, max(0, min(end, len(buf)) - start)
            return
        yield eid, start, size
        off = start + size


def _tracks(buf: bytes, off: int, end: int, doctype: str) -> TrackProjection:
    for eid, s, z in elements(buf, off, end):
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


# ---------------------------------------------------------------- writing
def _size(n: int, width: int | None = None) -> bytes:
    width = width or next(w for w in range(1, 9) if n < (1 << (7 * w)) - 1)
    return ((1 << (7 * width)) | n).to_bytes(width, "big")


def el(eid: int, data: bytes, size_width: int | None = None) -> bytes:
    return eid.to_bytes((eid.bit_length() + 7) // 8, "big") + _size(len(data), size_width) + data


def uint_el(eid: int, v: int, width: int | None = None) -> bytes:
    width = width or max(1, (v.bit_length() + 7) // 8)
    return el(eid, v.to_bytes(width, "big"))


def float_el(eid: int, v: float) -> bytes:
    return el(eid, struct.pack(">d", v))


def projection_element(projection_type: int, private: bytes = b"", yaw_pitch_roll=(0.0, 0.0, 0.0)) -> bytes:
    body = uint_el(PROJ_TYPE, projection_type) + (el(PROJ_PRIVATE, private) if private else b"")
    body += b"".join(float_el(i, v) for i, v in zip((PROJ_YAW, PROJ_PITCH, PROJ_ROLL), yaw_pitch_roll) if v)
    return el(PROJECTION, body)


def write_webm(path: str | Path, packets: list[tuple[int, bool, bytes]], width: int, height: int, fps: float,
               stereo_mode: int | None = None, projection: bytes = b"", codec_id: str = "V_VP9") -> None:
    """A WebM of one video track from (pts in frames, keyframe, data) packets in decode order;
    ``stereo_mode`` (Matroska's numbering) and ``projection`` (a ``projection_element``) go into
    the track's Video element. A cluster starts at every keyframe; Cues list them."""
    ms = 1000.0 / fps
    header = el(EBML, uint_el(0x4286, 1) + uint_el(0x42F7, 1) + uint_el(0x42F2, 4) + uint_el(0x42F3, 8)
                + el(DOCTYPE, b"webm") + uint_el(0x4287, 4) + uint_el(0x4285, 2))
    info = el(INFO, uint_el(TIMESCALE, 1_000_000) + float_el(DURATION, len(packets) * ms)
              + el(MUXAPP, b"stereourban") + el(WRITEAPP, b"stereourban"))
    video = uint_el(PIXELWIDTH, width) + uint_el(PIXELHEIGHT, height)
    if stereo_mode is not None:
        video += uint_el(STEREOMODE, stereo_mode)
    video += projection
    tracks = el(TRACKS, el(TRACKENTRY, uint_el(TRACKNUMBER, 1) + uint_el(TRACKUID, 1) + uint_el(TRACKTYPE, 1)
                                       + el(CODECID, codec_id.encode()) + el(VIDEO, video)))
    clusters, cues, pos = [], [], 0
    seekhead_len = len(_seekhead(0, 0, 0))  # fixed-width positions: its length does not depend on them
    base = seekhead_len + len(info) + len(tracks)
    current: list[bytes] = []
    start_ms = 0

    def close() -> None:
        nonlocal pos
        if current:
            clusters.append(el(CLUSTER, uint_el(TIMESTAMP, start_ms) + b"".join(current)))
            pos += len(clusters[-1])

    for pts, key, data in packets:
        t = int(round(pts * ms))
        if key or not current or t - start_ms > 30000:
            close()
            if key:
                cues.append((t, base + pos))
            current, start_ms = [], t
        block = b"\x81" + struct.pack(">h", t - start_ms) + (b"\x80" if key else b"\x00") + data
        current.append(el(SIMPLEBLOCK, block))
    close()
    cues_el = el(CUES, b"".join(el(CUEPOINT, uint_el(CUETIME, t) + el(CUETRACKPOS, uint_el(CUETRACK, 1)
                                                                         + uint_el(CUECLUSTERPOS, p, 8)))
                                for t, p in cues))
    seekhead = _seekhead(seekhead_len, seekhead_len + len(info), base + pos)
    body = seekhead + info + tracks + b"".join(clusters) + cues_el
    Path(path).write_bytes(header + el(SEGMENT, body, 8))


def _seekhead(info_pos: int, tracks_pos: int, cues_pos: int) -> bytes:
    def seek(eid: int, p: int) -> bytes:
        return el(SEEK, el(SEEKID, eid.to_bytes(4, "big")) + uint_el(SEEKPOS, p, 8))

    return el(SEEKHEAD, seek(INFO, info_pos) + seek(TRACKS, tracks_pos) + seek(CUES, cues_pos))
