"""Video encoding with PyAV's bundled FFmpeg libraries, and a bounded background worker."""

from __future__ import annotations

import queue
import threading
from fractions import Fraction
from pathlib import Path

import numpy as np


class VideoWriter:
    """Encode frames with one of PyAV's encoders, frame i at time i / fps (a constant-rate clock)."""

    def __init__(self, path: str | Path, width: int, height: int, fps: float, codec: str = "libx264",
                 options: dict[str, str] | None = None, format: str | None = None,
                 container_options: dict[str, str] | None = None, pix_fmt: str = "yuv420p"):
        import av

        self.rate = Fraction(fps).limit_denominator(1001)
        self.container = av.open(str(path), mode="w", format=format, options=container_options or {})
        self.stream = self.container.add_stream(codec, rate=self.rate)
        self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, pix_fmt
        self.stream.options = dict(options or {})
        self.count = 0

    def _encode(self, frame) -> None:
        frame.pts = self.count
        frame.time_base = 1 / self.rate
        for packet in self.stream.encode(frame):
            self.container.mux(packet)
        self.count += 1

    def write(self, rgb: np.ndarray) -> None:
        import av

        self._encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24"))

    def write_yuv420p(self, planes: np.ndarray) -> None:
        """A frame already in yuv420p layout: (H * 3 / 2, W) uint8, Y rows then U then V."""
        import av

        self._encode(av.VideoFrame.from_ndarray(planes, format="yuv420p"))

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()

    def __enter__(self) -> "VideoWriter":
        return self

    def __exit__(self, exc_type, *rest) -> None:
        if exc_type is None:
            self.close()
        else:
            self.container.close()


class H264Writer(VideoWriter):
    """x264 into an MP4."""

    def __init__(self, path: str | Path, width: int, height: int, fps: float, crf: int = 20,
                 preset: str = "veryfast", faststart: bool = False, gop: int = 0, threads: int = 0,
                 options: dict[str, str] | None = None):
        opts = {"crf": str(crf), "preset": preset, **(options or {})}
        if gop:
            opts["g"] = str(gop)  # keyframe interval (frames)
        if threads:
            opts["threads"] = str(threads)
        super().__init__(path, width, height, fps, "libx264", opts, "mp4",
                         {"movflags": "+faststart"} if faststart else None)


class Background:
    """Run ``fn(item)`` for each item put, in order, on a thread of its own: the caller (a
    decoder) keeps going while OpenCV and x264 work, both of which release the GIL. The queue is
    bounded, so memory stays flat; an error in ``fn`` is raised in the caller at its next call."""

    def __init__(self, fn, depth: int = 4):
        self.fn = fn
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
                    self.fn(item)
                except BaseException as e:  # noqa: BLE001 - handed to the caller
                    self.error = e

    def put(self, item) -> None:
        if self.error:
            raise self.error
        self.q.put(item)

    def _stop(self) -> None:
        self.q.put(None)  # after every item put so far
        self.thread.join()

    def close(self) -> None:
        """Wait for every item put so far; raise the first error."""
        self._stop()
        if self.error:
            raise self.error

    def __enter__(self) -> "Background":
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is None:
            self.close()
        else:  # the caller failed: finish quietly, its error is the one to see
            self._stop()
