"""Write small WebM files (the synthetic source's): EBML elements, a ``Projection`` element, a muxer.

FFmpeg's Matroska muxer cannot write a mesh ``Projection``, so the synthetic source muxes the
encoder's VP9/AV1 packets itself, with a SeekHead and Cues so that players and FFmpeg seek as
in any WebM. The reader is ``video/matroska.py``; the element ids are its.
"""

from __future__ import annotations

import struct
from pathlib import Path

from ..video.matroska import (CLUSTER, CODECID, CUECLUSTERPOS, CUEPOINT, CUES, CUETIME, CUETRACK, CUETRACKPOS,
                              DOCTYPE, DURATION, EBML, INFO, MUXAPP, PIXELHEIGHT, PIXELWIDTH, PROJ_PITCH,
                              PROJ_PRIVATE, PROJ_ROLL, PROJ_TYPE, PROJ_YAW, PROJECTION, SEEK, SEEKHEAD, SEEKID,
                              SEEKPOS, SEGMENT, SIMPLEBLOCK, STEREOMODE, TIMESCALE, TIMESTAMP, TRACKENTRY,
                              TRACKNUMBER, TRACKS, TRACKTYPE, TRACKUID, VIDEO, WRITEAPP)
from ..workspace import atomic_write_bytes


def _size(n: int, width: int | None = None) -> bytes:
    width = width or next(w for w in range(1, 9) if n < (1 << (7 * w)) - 1)
    return ((1 << (7 * width)) | n).to_bytes(width, "big")


def el(eid: int, data: bytes, size_width: int | None = None) -> bytes:
    """One EBML element: its id, its size (as narrow as it fits unless ``size_width``), its data."""
    return eid.to_bytes((eid.bit_length() + 7) // 8, "big") + _size(len(data), size_width) + data


def uint_el(eid: int, v: int, width: int | None = None) -> bytes:
    width = width or max(1, (v.bit_length() + 7) // 8)
    return el(eid, v.to_bytes(width, "big"))


def float_el(eid: int, v: float) -> bytes:
    return el(eid, struct.pack(">d", v))


def projection_element(projection_type: int, private: bytes = b"", yaw_pitch_roll=(0.0, 0.0, 0.0)) -> bytes:
    """A track's ``Projection`` (type 0 rectangular, 1 equirect, 2 cubemap, 3 mesh) with its private data."""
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
    atomic_write_bytes(Path(path), header + el(SEGMENT, body, 8))


def _seekhead(info_pos: int, tracks_pos: int, cues_pos: int) -> bytes:
    def seek(eid: int, p: int) -> bytes:
        return el(SEEK, el(SEEKID, eid.to_bytes(4, "big")) + uint_el(SEEKPOS, p, 8))

    return el(SEEKHEAD, seek(INFO, info_pos) + seek(TRACKS, tracks_pos) + seek(CUES, cues_pos))
