"""Encoding the synthetic source as real footage arrives: MP4 (H.264, HEVC, AV1, VP9) or WebM
(VP9, AV1), 8- or 10-bit, with the spherical metadata of its kind (``equi``, a mesh, or none).

MP4s are written by FFmpeg's muxer (PyAV) and their ``st3d``/``sv3d`` boxes added afterwards
(``video/spherical.py``); WebMs are muxed by ``video/matroska.py`` from the encoder's packets,
since FFmpeg's muxer cannot write a mesh ``Projection``.
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import numpy as np

from ..video import stereo_modes

CODECS = {"h264": "libx264", "hevc": "libx265", "av1": "libsvtav1", "vp9": "libvpx-vp9"}
WEBM_CODEC_IDS = {"vp9": "V_VP9", "av1": "V_AV1"}


def codec_options(codec: str, crf: int, gop: int, bitrate_kbps: int = 0, stream: bool = False) -> dict[str, str]:
    """Encoder options: quality (or a bitrate), keyframes every ``gop`` frames, fast presets; or,
    ``stream``, the slower presets a streaming service spends on a file it serves many times
    (VP9 "good" at cpu-used 3, SVT-AV1 preset 6), so its artefacts are the bitrate's, not a
    realtime encoder's."""
    g = str(max(1, gop))
    if stream and codec == "vp9":
        return {"deadline": "good", "cpu-used": "3", "row-mt": "1", "g": g, "auto-alt-ref": "0", "lag-in-frames": "0",
                "b": f"{bitrate_kbps}k"}
    if stream and codec == "av1":
        return {"preset": "6", "g": g, "b": f"{bitrate_kbps}k"}
    if codec == "h264":
        return {"crf": str(crf), "preset": "veryfast", "g": g} if not bitrate_kbps else {
            "b": f"{bitrate_kbps}k", "preset": "veryfast", "g": g}
    if codec == "hevc":
        rc = f"crf={crf}" if not bitrate_kbps else f"bitrate={bitrate_kbps}"
        return {"preset": "ultrafast", "x265-params": f"{rc}:keyint={g}:min-keyint={g}:log-level=error"}
    if codec == "av1":
        opts = {"preset": "10", "g": g}
        opts.update({"crf": str(crf + 10)} if not bitrate_kbps else {"b": f"{bitrate_kbps}k"})
        return opts
    if codec == "vp9":  # no hidden alt-ref frames: every packet is one shown frame
        opts = {"deadline": "realtime", "cpu-used": "8", "row-mt": "1", "g": g, "auto-alt-ref": "0",
                "lag-in-frames": "0"}
        opts.update({"crf": str(crf + 10), "b": "0"} if not bitrate_kbps else {"b": f"{bitrate_kbps}k"})
        return opts
    raise ValueError(f"unknown codec {codec!r} (choose from {', '.join(CODECS)})")


class SourceWriter:
    """Frames (RGB uint8) in, a file out: ``container`` mp4 or webm, ``codec``, ``pix_fmt``."""

    def __init__(self, path: Path, width: int, height: int, fps: float, container: str = "mp4",
                 codec: str = "h264", pix_fmt: str = "yuv420p", crf: int = 20, gop: int = 60, bitrate_kbps: int = 0,
                 stream: bool = False):
        import av

        self.path, self.container, self.codec = Path(path), container, codec
        self.width, self.height, self.fps = width, height, fps
        opts = codec_options(codec, crf, gop, bitrate_kbps, stream)
        if container == "mp4":
            from ..video.io import VideoWriter

            self.writer = VideoWriter(path, width, height, fps, CODECS[codec], opts, "mp4", pix_fmt=pix_fmt)
            return
        self.writer = None
        rate = Fraction(fps).limit_denominator(1001)
        self.ctx = av.CodecContext.create(CODECS[codec], "w")
        self.ctx.width, self.ctx.height, self.ctx.pix_fmt = width, height, pix_fmt
        self.ctx.time_base, self.ctx.framerate = 1 / rate, rate
        self.ctx.options = opts
        self.packets: list[tuple[int, bool, bytes]] = []
        self.count = 0

    def write(self, rgb: np.ndarray) -> None:
        if self.writer is not None:
            self.writer.write(rgb)
            return
        import av

        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24").reformat(format=self.ctx.pix_fmt)
        frame.pts = self.count
        self.count += 1
        self._take(self.ctx.encode(frame))

    def _take(self, packets) -> None:
        for p in packets:
            self.packets.append((int(p.pts), bool(p.is_keyframe), bytes(p)))

    def close(self, stereo: str | None, projection: bytes = b"") -> None:
        """Finish the file; a WebM gets ``stereo`` as its StereoMode and the Projection element."""
        if self.writer is not None:
            self.writer.close()
            return
        from .webm import write_webm

        self._take(self.ctx.encode(None))
        self.packets.sort(key=lambda p: p[0])
        write_webm(self.path, self.packets, self.width, self.height, self.fps, stereo_modes.MATROSKA_CODE.get(stereo),
                   projection, WEBM_CODEC_IDS[self.codec])


def reencode(src: Path, dst: Path, container: str, codec: str, stereo: str | None, projection: bytes = b"",
             mshp: bytes = b"", bounds: tuple | None = None, crf: int = 20, gop: int = 60, bitrate_kbps: int = 0,
             pix_fmt: str = "yuv420p", stream: bool = False) -> Path:
    """Decode ``src`` and encode it again as ``container``/``codec`` (a streaming service's copy, or
    the same pictures with other metadata): a WebM gets ``stereo`` and the ``projection`` element,
    an MP4 the st3d/sv3d boxes of ``mshp`` or ``bounds``."""
    import av

    from ..video import spherical

    with av.open(str(src)) as c:
        s = c.streams.video[0]
        fps = float(s.average_rate)
        w = None
        for frame in c.decode(s):
            if w is None:
                w = SourceWriter(dst, frame.width, frame.height, fps, container, codec, pix_fmt, crf, gop, bitrate_kbps,
                                 stream)
            w.write(frame.to_ndarray(format="rgb24"))
    w.close(stereo, projection)
    if container == "mp4" and stereo and (mshp or bounds):
        spherical.inject(dst, stereo, bounds, mshp)
    return Path(dst)
