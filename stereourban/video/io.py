"""Video encoding with PyAV (libx264 from PyAV's bundled FFmpeg libraries)."""

from __future__ import annotations

import queue
import threading
from fractions import Fraction
from pathlib import Path

import numpy as np


class H264Writer:
    """Encode RGB frames to an MP4, frame i at time i / fps (a constant-rate source clock)."""

    def __init__(self, path: str | Path, width: int, height: int, fps: float, crf: int = 20,
                 preset: str = "veryfast", faststart: bool = False, gop: int = 0, threads: int = 0):
        import av

        self.rate = Fraction(fps).limit_denominator(1001)
        opts = {"movflags": "+faststart"} if faststart else {}
        self.container = av.open(str(path), mode="w", format="mp4", options=opts)
        self.stream = self.container.add_stream("libx264", rate=self.rate)
        self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, "yuv420p"
        self.stream.options = {"crf": str(crf), "preset": preset}
        if gop:
            self.stream.options["g"] = str(gop)  # keyframe interval (frames)
        if threads:
            self.stream.options["threads"] = str(threads)
        self.count = 0

    def write(self, rgb: np.ndarray) -> None:
        import av

        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame.pts = self.count
        frame.time_base = 1 / self.rate
        for packet in self.stream.encode(frame):
            self.container.mux(packet)
        self.count += 1

    def write_yuv420p(self, planes: np.ndarray) -> None:
        """A frame already in yuv420p layout: (H * 3 / 2, W) uint8, Y rows then U then V."""
        import av

        frame = av.VideoFrame.from_ndarray(planes, format="yuv420p")
        frame.pts = self.count
        frame.time_base = 1 / self.rate
        for packet in self.stream.encode(frame):
            self.container.mux(packet)
        self.count += 1

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()

    def __enter__(self) -> "H264Writer":
        return self

    def __exit__(self, exc_type, *rest) -> None:
        if exc_type is None:
            self.close()
        else:
            self.container.close()


class BackgroundWriter:
    """Encode on a thread of its own (PyAV releases the GIL while x264 works), so that
    decoding and remapping the next frame overlap with encoding this one. Bounded queue:
    memory stays flat; an encoder error is raised in the caller at the next call."""

    def __init__(self, writer: H264Writer, depth: int = 4):
        self.writer = writer
        self.q: queue.Queue = queue.Queue(maxsize=depth)
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while True:
            item = self.q.get()
            if item is None:
                return
            if self.error is None:
                try:
                    self.writer.write_yuv420p(item)
                except BaseException as e:  # noqa: BLE001 - handed to the caller
                    self.error = e

    def write_yuv420p(self, planes: np.ndarray) -> None:
        if self.error:
            raise self.error
        self.q.put(planes.copy())

    def close(self) -> None:
        self.q.put(None)
        self.thread.join()
        if self.error:
            raise self.error
        self.writer.close()

    def abort(self) -> None:
        self.q.put(None)
        self.thread.join()
        self.writer.container.close()

    def __enter__(self) -> "BackgroundWriter":
        return self

    def __exit__(self, exc_type, *rest) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
