"""Probe: layout and projection from metadata, a content check that agrees, clear refusals."""

import shutil

import av
import numpy as np
import pytest

from stereourban.geometry.camera import Pinhole
from stereourban.synth.render import Renderer
from stereourban.synth.video import make_scene, trajectory
from stereourban.video import spherical
from stereourban.video.io import H264Writer
from stereourban.video.probe import Broken, Refused, probe

from conftest import small


def test_side_by_side_with_metadata(render):
    r = probe(render("sbs"))
    assert (r.layout, r.layout_source, r.projection_source) == ("sbs", "metadata", "metadata")
    assert (r.eye_width, r.eye_height, r.eye_hfov_deg, r.eye_vfov_deg) == (320, 320, 180.0, 180.0)
    assert (r.fps, r.frames, r.codec, r.container.startswith("mov")) == (10.0, 10, "h264", True)
    assert r.duration_s == pytest.approx(1.0, abs=0.01)
    assert r.content["stereo_match_ratio"] > 0.3 and r.content["hist_corr"] > 0.9


@pytest.mark.parametrize("layout", ["tb", "rl"])
def test_top_bottom_and_right_left(render, layout):
    r = probe(render(layout, layout=layout))
    assert r.layout == layout and r.layout_source == "metadata"
    assert (r.eye_width, r.eye_height) == (320, 320)


def test_layout_from_content_when_there_is_no_metadata(render):
    r = probe(render("sbs-nometa", meta="none"))
    assert (r.layout, r.layout_source) == ("sbs", "content")
    assert r.projection_source.startswith("assumed")
    r = probe(render("tb-nometa", layout="tb", meta="none"))
    assert (r.layout, r.layout_source) == ("tb", "content")


def test_non_square_eyes_are_normal_input(render):
    r = probe(render("wide", eye_width=320, eye_height=360))
    assert (r.width, r.height, r.eye_width, r.eye_height) == (640, 360, 320, 360)


def test_manifest_layout_overrides_detection(render):
    r = probe(render("sbs-nometa", meta="none"), layout_override="sbs")
    assert r.layout_source == "manifest" and r.projection_source.startswith("assumed (manifest")
    with pytest.raises(Refused, match="not two views of one scene|unrelated"):
        probe(render("sbs"), layout_override="tb")  # a wrong override is caught by the content check
    with pytest.raises(Refused, match="mono: the manifest says"):
        probe(render("sbs"), layout_override="mono")


def test_mono_uploads_are_refused(render):
    with pytest.raises(Refused, match="mono: both halves identical"):
        probe(render("dup", layout="dup"))
    # compression at 30 fps jitters the duplicated halves; still one picture twice
    with pytest.raises(Refused, match="mono: both halves identical"):
        probe(render("dup480", layout="dup", eye_width=480, eye_height=480, fps=30.0, seconds=1.0))
    with pytest.raises(Refused, match="mono: st3d metadata says monoscopic"):
        probe(render("mono", layout="mono"))


def test_two_unrelated_pictures_are_refused(tmp_path, render):
    a = small(seed=1)
    b = small(seed=2, preset="stand")
    (sa, _), (sb, _) = make_scene(a), make_scene(b)
    ta, la, _ = trajectory(a)
    tb, lb, _ = trajectory(b)
    from stereourban.geometry.camera import Equirect

    eye = Equirect(320, 320)
    p = tmp_path / "unrelated.mp4"
    with H264Writer(p, 640, 320, 10) as w:
        for i in range(6):
            left, _ = Renderer(sa).render(eye, la[i], float(ta[i]))
            other, _ = Renderer(sb).render(eye, lb[i] @ np.diag([-1.0, 1, -1, 1]), float(tb[i]))  # looking back
            w.write((np.concatenate([left, other], axis=1) * 255).astype(np.uint8))
    spherical.inject(p, "sbs", (0.0, 0.0, 0.25, 0.25))
    with pytest.raises(Refused, match="not two views of one scene|unrelated"):
        probe(p)


def test_the_reference_fixture_metadata_is_read_and_its_test_pattern_refused(spatialmedia_mp4):
    # Google's injector tagged an ffmpeg test pattern: two different colour patterns, no scene
    with pytest.raises(Refused) as e:
        probe(spatialmedia_mp4)
    assert "metadata says sbs equirect 180x180 deg" in str(e.value)
    assert "unrelated pictures" in str(e.value)


def test_plain_16x9_video_is_refused(tmp_path):
    cfg = small()
    scene, _ = make_scene(cfg)
    t, left, _ = trajectory(cfg)
    cam = Pinhole.from_hfov(640, 360, 75)
    p = tmp_path / "flat.mp4"
    with H264Writer(p, 640, 360, 10) as w:
        for i in range(6):
            w.write((Renderer(scene).render(cam, left[i], float(t[i]))[0] * 255).astype(np.uint8))
    with pytest.raises(Refused, match="no stereo layout found"):
        probe(p)


def test_broken_files(tmp_path, render):
    z = tmp_path / "zero.mp4"
    z.write_bytes(b"")
    with pytest.raises(Broken, match=r"empty file \(0 bytes\)"):
        probe(z)
    g = tmp_path / "garbage.mp4"
    g.write_bytes(np.random.default_rng(0).integers(0, 255, 50_000, dtype=np.uint8).tobytes())
    with pytest.raises(Broken, match="not a readable media file"):
        probe(g)
    src = render("sbs")
    data = src.read_bytes()
    cut = tmp_path / "cut.mp4"  # moov at the end: cutting the file loses the index
    cut.write_bytes(data[: len(data) * 6 // 10])
    with pytest.raises(Broken):
        probe(cut)


def test_truncated_media_data_with_index_first(tmp_path, render):
    src = render("long-fast", seconds=4.0, fps=10.0)
    fast = tmp_path / "fast.mp4"
    with av.open(str(src)) as c, H264Writer(fast, 640, 320, 10, faststart=True) as w:
        for f in c.decode(video=0):
            w.write(f.to_ndarray(format="rgb24"))
    spherical.inject(fast, "sbs", (0.0, 0.0, 0.25, 0.25))
    data = fast.read_bytes()
    cut = tmp_path / "fast-cut.mp4"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(Broken, match="truncated"):
        probe(cut)
    assert probe(fast).layout == "sbs"


def test_audio_only_file_is_refused(tmp_path):
    p = tmp_path / "sound.m4a"
    with av.open(str(p), "w", format="mp4") as c:
        s = c.add_stream("aac", rate=16000)
        s.layout = "mono"
        for i in range(20):
            fr = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp", layout="mono")
            fr.sample_rate = 16000
            fr.pts = i * 1024
            for pkt in s.encode(fr):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)
    with pytest.raises(Refused, match=r"no video stream \(streams: audio\)"):
        probe(p)


def test_wrong_extension_is_probed_by_content(tmp_path, render):
    p = tmp_path / "video.txt"
    shutil.copyfile(render("sbs"), p)
    assert probe(p).layout == "sbs"


def test_too_small_eyes_are_refused(render):
    with pytest.raises(Refused, match="eye too small: 320x320"):
        probe(render("sbs"), min_eye_px=400)
