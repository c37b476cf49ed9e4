"""Download through the real yt-dlp against a local HTTP server (generic extractor), offline."""

import json
import os
import shutil

import pytest

from httpserver import MediaServer
from stereourban.runner.pipeline import PipelineConfig
from stereourban.runner.executor import StageContext, run_stage
from stereourban.ledger import Ledger
from stereourban.manifest import Source
from stereourban.stages import download
from stereourban.workspace import Workspace


@pytest.fixture
def served(tmp_path, render):
    root = tmp_path / "www"
    root.mkdir()
    shutil.copyfile(render("sbs"), root / "walk.mp4")
    shutil.copyfile(render("sbs"), root / "flaky.mp4")
    with MediaServer(root) as srv:
        yield srv, root


def ctx(tmp_path, **download_opts):
    cfg = PipelineConfig()
    cfg.executor.progress = False
    cfg.download.backoff_s = 0.05
    for k, v in download_opts.items():
        setattr(cfg.download, k, v)
    return StageContext(Workspace(tmp_path / "ws"), cfg)


def ledger_of(c):
    with Ledger(c.workspace.ledger_path) as led:
        return {e.item: e for e in led.entries("download")}


def test_download_success_skip_and_404_isolated(tmp_path, served):
    srv, root = served
    c = ctx(tmp_path)
    src = [Source("walk", f"{srv.url}/walk.mp4", title="A walk", caption="Main St"),
           Source("gone", f"{srv.url}/deleted.mp4")]
    s = run_stage(download.STAGE, src, c, progress=False)
    assert (s.done, s.failed) == (1, 1)
    led = ledger_of(c)
    assert led["walk"].status == "done" and led["walk"].figures["bytes"] == (root / "walk.mp4").stat().st_size
    assert led["gone"].status == "failed" and "HTTP Error 404" in led["gone"].reason
    ws = c.workspace
    assert ws.media_path("walk").read_bytes() == (root / "walk.mp4").read_bytes()
    info = json.loads(ws.info_path("walk").read_text())
    assert info["extractor"] == "generic" and info["stereourban"]["manifest"]["caption"] == "Main St"
    assert not (ws.video_dir("walk") / "partial").exists()
    n = len(srv.requests)
    s = run_stage(download.STAGE, src, c, progress=False)
    assert s.skipped == 1 and s.failed == 1
    assert all("walk" not in path for _, path, _ in srv.requests[n:])  # the finished one was not fetched again
    assert len(ledger_of(c)["gone"].reason) < 300


def test_resume_after_an_interrupted_transfer(tmp_path, served):
    srv, root = served
    size = (root / "walk.mp4").stat().st_size
    srv.cut_after["walk.mp4"] = (1, size // 3)  # the download GET (after yt-dlp's sniffing GET) is cut
    c = ctx(tmp_path, retries=1)
    src = [Source("walk", f"{srv.url}/walk.mp4")]
    s = run_stage(download.STAGE, src, c, progress=False)
    assert s.failed == 1 and "expected" in ledger_of(c)["walk"].reason
    assert not c.workspace.media_path("walk").exists()  # a partial file is never put in place
    part = [p for p in (c.workspace.video_dir("walk") / "partial").iterdir() if p.name.endswith(".part")]
    have = part[0].stat().st_size
    assert 0 < have < size
    del srv.cut_after["walk.mp4"]  # the network is back
    s = run_stage(download.STAGE, src, c, progress=False)
    assert s.done == 1
    assert ("GET", "/walk.mp4", f"bytes={have}-") in srv.requests  # resumed, not restarted
    assert c.workspace.media_path("walk").read_bytes() == (root / "walk.mp4").read_bytes()


def test_transient_errors_are_retried_with_back_off(tmp_path, served):
    srv, _ = served
    srv.fail_times["flaky.mp4"] = 2
    c = ctx(tmp_path, retries=4)
    s = run_stage(download.STAGE, [Source("flaky", f"{srv.url}/flaky.mp4")], c, progress=False)
    assert s.done == 1 and ledger_of(c)["flaky"].figures["attempts"] == 3


def test_permanent_errors_are_not_retried(tmp_path, served):
    srv, _ = served
    c = ctx(tmp_path, retries=5)
    run_stage(download.STAGE, [Source("gone", f"{srv.url}/nothing.mp4")], c, progress=False)
    assert sum(1 for _, p, _ in srv.requests if p == "/nothing.mp4") == 1


def test_local_files_are_linked_or_copied_never_moved(tmp_path, render):
    src_file = tmp_path / "mine.mp4"
    shutil.copyfile(render("sbs"), src_file)
    c = ctx(tmp_path)
    rows = [Source("a", str(src_file)), Source("b", src_file.as_uri()), Source("c", str(tmp_path / "nope.mp4"))]
    s = run_stage(download.STAGE, rows, c, progress=False)
    assert (s.done, s.failed) == (2, 1)
    led = ledger_of(c)
    assert led["a"].figures["how"] == "hardlink" and led["b"].figures["how"] == "hardlink"
    assert os.path.samefile(src_file, c.workspace.media_path("a"))
    assert src_file.is_file() and "local file not found" in led["c"].reason
    c2 = ctx(tmp_path / "copy", link_local=False)
    run_stage(download.STAGE, rows[:1], c2, progress=False)
    assert ledger_of(c2)["a"].figures["how"] == "copy"
    assert not os.path.samefile(src_file, c2.workspace.media_path("a"))


def test_a_changed_local_file_is_taken_again(tmp_path, render):
    a = tmp_path / "a.mp4"
    shutil.copyfile(render("sbs"), a)
    c = ctx(tmp_path)
    run_stage(download.STAGE, [Source("v", str(a))], c, progress=False)
    assert run_stage(download.STAGE, [Source("v", str(a))], c, progress=False).skipped == 1
    tmp = tmp_path / "new.mp4"
    shutil.copyfile(render("dup", layout="dup"), tmp)
    os.replace(tmp, a)  # re-rendered in place: a new file at the same path
    s = run_stage(download.STAGE, [Source("v", str(a))], c, progress=False)
    assert s.done == 1 and c.workspace.media_path("v").read_bytes() == a.read_bytes()


def test_a_changed_url_is_fetched_again(tmp_path, render):
    a, b = tmp_path / "a.mp4", tmp_path / "b.mp4"
    shutil.copyfile(render("sbs"), a)
    shutil.copyfile(render("dup", layout="dup"), b)
    c = ctx(tmp_path)
    run_stage(download.STAGE, [Source("v", str(a))], c, progress=False)
    s = run_stage(download.STAGE, [Source("v", str(b))], c, progress=False)
    assert s.done == 1 and c.workspace.media_path("v").read_bytes() == b.read_bytes()


def fmt(fid, h, note="", vcodec="avc1", acodec="none", tbr=1000.0):
    return {"format_id": fid, "height": h, "width": h and h * 16 // 9, "format_note": note, "vcodec": vcodec,
            "acodec": acodec, "tbr": tbr, "ext": "mp4", "protocol": "https"}


def test_format_selector_prefers_stereo_then_resolution_under_the_cap():
    formats = [  # shaped like yt-dlp's YouTube VR180 format list
        fmt("137", 1080, "1080p"), fmt("401", 2160, "2160p", tbr=9000), fmt("571", 4320, "4320s, mesh", tbr=20000),
        fmt("315", 2160, "2160s, mesh", tbr=15000), fmt("303", 1080, "1080s, mesh"),
        fmt("140", None, "medium", vcodec="none", acodec="mp4a.40.2"),
    ]
    cfg = PipelineConfig().download
    (pick,) = list(download.format_selector(cfg)({"formats": formats}))
    assert pick["format_id"] == "315"  # stereo at 2160 beats mono 2160 and the 4320 over the cap
    cfg.max_height = 1080
    (pick,) = list(download.format_selector(cfg)({"formats": formats}))
    assert pick["format_id"] == "303"
    cfg.audio = True
    (pick,) = list(download.format_selector(cfg)({"formats": formats}))
    assert pick["format_id"] == "303+140"
    assert list(download.format_selector(cfg)({"formats": [formats[-1]]})) == []


def test_ydl_options_come_from_the_config(tmp_path):
    cfg = PipelineConfig().download
    cfg.rate_limit, cfg.proxy, cfg.cookies_file = "2M", "socks5://127.0.0.1:9", "/tmp/c.txt"
    opts = download.ydl_options(cfg, tmp_path, [])
    assert opts["ratelimit"] == 2 * 1024 * 1024 and opts["proxy"] == "socks5://127.0.0.1:9"
    assert opts["cookiefile"] == "/tmp/c.txt" and opts["extractor_args"]["youtube"]["player_client"] == ["android_vr"]
    assert opts["continuedl"] is True
