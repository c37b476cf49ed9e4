"""Decoding helpers (PyAV): zero-copy planes, keyframe-only reads, and a pass that says where
undecodable data is."""

from __future__ import annotations

from typing import Iterator

import numpy as np


class UndecodableData(Exception):
    """Corrupt data mid-stream; the message says near which time and the last good frame."""


def plane(frame, i: int) -> np.ndarray:
    """Zero-copy view of plane i of a decoded frame (its rows may be padded)."""
    p = frame.planes[i]
    return np.frombuffer(p, np.uint8).reshape(p.height, p.line_size)[:, : p.width]


def as_yuv420p(frame):
    """The frame in 8-bit 4:2:0 (10-bit, 4:2:2 or 4:4:4 sources are converted)."""
    if frame.format.name not in ("yuv420p", "yuvj420p"):
        frame = frame.reformat(format="yuv420p")
    return frame


def gray_eyes(frame, rects) -> tuple[np.ndarray, np.ndarray]:
    """The two eyes' luma, cut from the frame at ``rects`` ((x, y, w, h) of left and right)."""
    y = plane(as_yuv420p(frame), 0)
    (lx, ly, lw, lh), (rx, ry, rw, rh) = rects
    return np.ascontiguousarray(y[ly:ly + lh, lx:lx + lw]), np.ascontiguousarray(y[ry:ry + rh, rx:rx + rw])


def spread_keyframes(path: str, start_s: float, end_s: float, want: int, minimum: int, step_s: float = 0.25) -> Iterator:
    """Up to ``want`` keyframes spread over [start_s, end_s), each decoded alone (a demux pass
    finds them, so no other frame is decoded). When there are fewer than ``minimum``, frames
    ``step_s`` apart just after each keyframe top them up: decoding forward from a keyframe a few
    frames costs little, where a seek to an arbitrary time decodes a whole group of pictures (5 s
    of a YouTube AV1 stream). A generator: the caller can work on one frame while the next
    decodes. An undecodable stretch is skipped (a full pass reports it)."""
    import av

    with av.open(path) as c:
        s = c.streams.video[0]
        c.seek(int(start_s / s.time_base), stream=s, backward=True)
        keys = []
        for pkt in c.demux(s):
            if pkt.pts is None:
                continue
            t = float(pkt.pts * s.time_base)
            if t >= end_s:
                break
            if pkt.is_keyframe and t >= start_s - 1e-6:
                keys.append(t)
    if len(keys) > want:
        keys = [keys[int(i)] for i in np.linspace(0, len(keys) - 1, want)]
    starts = keys or [start_s]  # no keyframe inside: decode forward from the clip's start
    per_key = max(1, -(-minimum // len(starts)))  # frames taken at (and after) each start
    with av.open(path) as c:
        s = c.streams.video[0]
        for k in starts:
            times = [k + j * step_s for j in range(per_key) if k + j * step_s < end_s]
            c.seek(int(k / s.time_base), stream=s, backward=True)
            try:
                for f in c.decode(s):
                    if f.time is None or f.time < times[0] - 1e-3:
                        continue
                    yield f
                    times = [t for t in times if t > f.time + 1e-3]
                    if not times:
                        break
            except av.error.FFmpegError:
                continue


def frames_reporting_errors(c, s) -> Iterator:
    """The stream's frames from where ``c`` was sought to, packet by packet, so that a decode
    error (``UndecodableData``) names where the undecodable data is: near the packet being sent
    when it surfaced (frame threads and B-frame reordering report it a few frames late), after
    the last frame decoded."""
    import av

    last = None
    for pkt in c.demux(s):
        try:
            frames = s.decode(pkt)
        except av.error.FFmpegError as e:
            at = f"{float(pkt.pts * s.time_base):.2f} s" if pkt.pts is not None else "an unknown time"
            before = f"the last frame decoded before it is at {last:.2f} s" if last is not None else "no frame decoded before it"
            raise UndecodableData(f"undecodable data near {at} ({e.strerror or e}); {before}") from None
        for f in frames:
            if f.time is not None:
                last = f.time
            yield f
