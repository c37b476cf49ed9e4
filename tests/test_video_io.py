"""The bounded background worker the rectify stage encodes on, and the video writers."""

import threading
import time

import av
import numpy as np
import pytest

from stereourban.video.io import Background, VideoWriter


def test_background_runs_items_in_order_on_another_thread_with_a_bounded_queue():
    seen, threads = [], set()

    def slow(item):
        time.sleep(0.01)
        seen.append(item)
        threads.add(threading.get_ident())

    t0 = time.perf_counter()
    with Background(slow, depth=2) as bg:
        for i in range(6):
            bg.put(i)
        queued_in = time.perf_counter() - t0
    assert seen == list(range(6)) and threading.get_ident() not in threads
    assert queued_in > 0.02  # the caller waited: at most 2 items queued (+1 running), never all 6


def test_a_worker_error_reaches_the_caller_and_later_items_are_dropped():
    seen = []

    def fn(item):
        if item == 2:
            raise RuntimeError("encoder broke on item 2")
        seen.append(item)

    bg = Background(fn, depth=1)
    with pytest.raises(RuntimeError, match="encoder broke on item 2"):
        for i in range(50):
            bg.put(i)
            time.sleep(0.002)
        bg.close()
    assert seen == [0, 1]


def test_a_caller_error_leaves_no_thread_behind():
    bg = Background(lambda item: time.sleep(0.01), depth=2)
    with pytest.raises(ValueError):
        with bg:
            bg.put(1)
            raise ValueError("decode failed")
    assert not bg.thread.is_alive()


@pytest.mark.parametrize("codec, fmt", [("ffvhuff", "avi"), ("libx264", "mp4")])
def test_video_writer_frames_come_back_in_order(tmp_path, codec, fmt):
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (48, 64), np.uint8) for _ in range(5)]
    planes = [np.concatenate([f, np.full((24, 64), 128, np.uint8)]) for f in frames]  # Y, then flat U and V
    path = tmp_path / f"v.{fmt}"
    with VideoWriter(path, 64, 48, 10, codec, {"qp": "0"} if codec == "libx264" else {}, fmt) as w:
        for p in planes:
            w.write_yuv420p(p)
    with av.open(str(path)) as c:
        got = [np.frombuffer(f.planes[0], np.uint8).reshape(48, f.planes[0].line_size)[:, :64] for f in c.decode(video=0)]
    assert len(got) == 5 and all(np.array_equal(g, f) for g, f in zip(got, frames))  # both lossless here
