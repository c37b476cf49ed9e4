import av
import numpy as np

from stereourban.video import spherical
from stereourban.video.io import H264Writer


def frames(n=6, w=128, h=64):
    rng = np.random.default_rng(0)
    return [rng.integers(0, 255, (h, w, 3), dtype=np.uint8) for _ in range(n)]


def test_reads_googles_reference_injector_output(spatialmedia_mp4):
    info = spherical.read(spatialmedia_mp4)
    assert info.stereo == "sbs" and info.projection == "equirect"
    assert info.bounds == (0.0, 0.0, 0.25, 0.25) and info.hfov_deg == 180.0 and info.vfov_deg == 180.0


def _side_data(path):
    with av.open(str(path)) as c:
        f = next(c.decode(video=0))
        return {str(k).split(".")[-1]: bytes(v) for k, v in f.side_data.items()}


def test_injected_boxes_equal_the_reference_and_ffmpeg_reads_them(tmp_path, spatialmedia_mp4):
    p = tmp_path / "a.mp4"
    with H264Writer(p, 128, 64, 10) as w:
        for f in frames():
            w.write(f)
    assert spherical.read(p).stereo is None
    spherical.inject(p, "tb", (0.0, 0.0, 0.25, 0.25))
    info = spherical.read(p)
    assert (info.stereo, info.projection, info.bounds) == ("tb", "equirect", (0.0, 0.0, 0.25, 0.25))
    # FFmpeg parses our boxes into the same SPHERICAL struct as the reference file's
    assert _side_data(p)["SPHERICAL"] == _side_data(spatialmedia_mp4)["SPHERICAL"]
    assert _side_data(p)["STEREO3D"][:4] == (2).to_bytes(4, "little")  # AV_STEREO3D_TOPBOTTOM


def test_inject_shifts_chunk_offsets_when_moov_comes_first(tmp_path):
    p = tmp_path / "fast.mp4"
    src = frames(12)
    with H264Writer(p, 128, 64, 10, faststart=True, crf=0, preset="ultrafast") as w:
        for f in src:
            w.write(f)
    with av.open(str(p)) as c:
        before = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    spherical.inject(p, "sbs", (0.0, 0.0, 0.25, 0.25))
    with av.open(str(p)) as c:
        after = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert spherical.read(p).stereo == "sbs"
    assert len(after) == 12 and all(np.array_equal(a, b) for a, b in zip(before, after))


def test_non_mp4_and_garbage_have_no_metadata(tmp_path):
    g = tmp_path / "g.bin"
    g.write_bytes(b"\x00\x00\x00\x10moov" + b"\xff" * 7)  # a box claiming more bytes than exist
    assert spherical.read(g) == spherical.SphericalInfo(None, None, None)


def test_one_stereo_mode_table_for_every_container(tmp_path):
    from stereourban.synth.webm import write_webm
    from stereourban.video import matroska, stereo_modes

    # the RFC's st3d numbers, Matroska's StereoMode, FFmpeg's AVStereo3DType
    assert stereo_modes.ST3D == {0: "mono", 1: "tb", 2: "sbs", 3: "custom", 4: "rl"}
    assert stereo_modes.MATROSKA == {0: "mono", 1: "sbs", 2: "bt", 3: "tb", 11: "rl", 15: "custom"}
    for layout, code in stereo_modes.MATROSKA_CODE.items():  # what the muxer writes, the reader reads back
        p = tmp_path / f"{layout}.webm"
        write_webm(p, [], 64, 32, 10.0, code)
        assert matroska.read_projection(p).stereo == layout
