"""The HTML report of a built workspace: its pages, its incremental rebuild, and the site opened
in a real headless Chromium (Debian's package, driven by Playwright)."""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from stereourban.cli import app
from stereourban.report.site import build_report
from stereourban.workspace import Workspace

ARTIFACTS = Path(__file__).resolve().parents[1] / "build" / "test-artifacts"
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"


@pytest.fixture(scope="module")
def site(built, tmp_path_factory):
    """A copy of the built two-video workspace (the report test touches its files) and its report."""
    root = tmp_path_factory.mktemp("report") / "ws"
    shutil.copytree(built["ws"].root, root)
    ws = Workspace(root)
    res = CliRunner().invoke(app, ["report", "--workspace", str(root)])
    assert res.exit_code == 0, res.output
    return ws, root / "report"


def _files(d: Path) -> dict[str, int]:
    return {str(p.relative_to(d)): p.stat().st_mtime_ns for p in d.rglob("*") if p.is_file()}


def test_the_report_lists_every_video_and_clip_with_links_that_exist(site):
    ws, out = site
    index = (out / "index.html").read_text()
    for item in ("walk", "walk2", "walk-c000", "walk2-c000"):
        assert f">{item}<" in index
    assert index.count("class=done") >= 2 * 6  # every stage of both videos and clips is done
    for page in [out / "index.html", out / "shards.html", *out.glob("clips/*/index.html")]:
        for link in re.findall(r"(?:href|src)='([^']+)'", page.read_text()):
            assert (page.parent / link).exists(), f"{page}: {link}"
    clip = out / "clips" / "walk-c000"
    assert {"overlay.mp4", "trajectory.png", "filter.png", "rectify.png", "thumb.jpg"} <= {p.name for p in clip.iterdir()}


def test_the_overlay_runs_at_the_clips_rate_and_its_depth_panel_spans_the_metric_scale(site):
    import av
    import cv2
    import numpy as np

    from stereourban.clips import RectifiedClip
    from stereourban.report.site import DEPTH_RANGE_M, depth_colour

    ws, out = site
    with av.open(str(out / "clips" / "walk-c000" / "overlay.mp4")) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    n = len(RectifiedClip(ws.clip_dir("walk-c000")).frames["frame_index"])
    assert len(frames) == n > 30  # one per odometry frame, not one per label row
    w = frames[0].shape[1] - RectifiedClip(ws.clip_dir("walk-c000")).calib["width"]  # the depth panel's width
    panel = frames[n // 2][:-40, -w:].reshape(-1, 3).astype(float)  # above the legend
    hue = cv2.cvtColor(panel.astype(np.uint8)[None], cv2.COLOR_RGB2HSV)[0, :, 0]
    lit = panel.sum(1) > 60
    # near ground warm, far facades cold: the hues spread over the scale, not one flat colour
    assert np.percentile(hue[lit], 90) - np.percentile(hue[lit], 10) > 40
    lo, hi = DEPTH_RANGE_M
    warm, cold = depth_colour(np.array([[lo, hi]]))[0]
    assert warm[0] > warm[2] and cold[2] > cold[0]  # red at the near end, blue at the far end


def test_a_second_run_writes_nothing_and_a_changed_clip_rebuilds_only_its_page(site):
    ws, out = site
    before = _files(out)
    rep = build_report(ws)
    assert rep["clips_built"] == 0 and _files(out) == before
    f = ws.filter_result("walk2-c000")
    os.utime(f, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns + 10**9))  # the clip's input changed
    rep = build_report(ws)
    after = _files(out)
    assert rep["clips_built"] == 1
    changed = {k for k in after if after[k] != before.get(k)}
    assert changed and all(k.startswith("clips/walk2-c000/") or k == "_state.json" for k in changed), changed


@pytest.mark.skipif(not Path(CHROMIUM).is_file(), reason="Debian's chromium is not installed (make test installs it)")
def test_the_site_in_headless_chromium(site):
    pytest.importorskip("playwright")
    from playwright.sync_api import sync_playwright

    ws, out = site
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    errors: list[str] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=[
            "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
            "--disable-component-update", "--disable-sync"])
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto((out / "index.html").as_uri())
        assert page.locator("tr.video").count() == 2 and page.locator("tr.clip").count() == 2
        statuses = page.locator("tr.video").first.locator("td.done").count()
        assert statuses == 3  # the video stages (download, probe, rectify), all done
        page.select_option("#status", "failed")  # the filter hides every row: nothing failed
        assert page.locator("tr.video:visible").count() == 0
        page.select_option("#status", "")
        page.screenshot(path=str(ARTIFACTS / "report-index.png"), full_page=True)
        page.click("text=walk-c000")
        page.wait_for_function("document.getElementById('overlay').readyState >= 3", timeout=20_000)
        duration, expected = page.evaluate(
            "[document.getElementById('overlay').duration, parseFloat(document.getElementById('overlay').dataset.duration)]")
        assert abs(duration - expected) < 0.05, (duration, expected)
        page.screenshot(path=str(ARTIFACTS / "report-clip.png"), full_page=True)
        page.goto((out / "shards.html").as_uri())
        page.screenshot(path=str(ARTIFACTS / "report-shards.png"), full_page=True)
        browser.close()
    assert not errors, errors


def test_the_pages_escape_what_they_show():
    """A reason, a figure or a file name from a stranger's video is text, never markup."""
    from stereourban.report.site import _render

    evil = "<script>alert(1)</script>"
    page = _render("clip.html", 2, title=evil, clip_id=evil, stages=[("probe", {"status": "failed", "reason": evil})],
                   rotation=evil, dy_p90=evil, rig={"status": evil, "why": evil, "yaw_deg": evil, "yaw_sigma_deg": 1,
                                                      "scale_sigma_pct": 1}, overlay=None, pictures=[], preview=None,
                   recording={"href": None, "path": evil, "command": evil}, files=[("a'b.json", evil)])
    assert "<script>" not in page and page.count("&lt;script&gt;") >= 8 and "a&#39;b.json" in page


def test_a_clip_the_filter_refused_shows_its_later_stages_as_upstream(built, tmp_path):
    """Stages an item never reached (an earlier stage refused it) have a status and no reason:
    the pages say "upstream" for them (the sample's filtered clip once broke the report)."""
    from stereourban.ledger import Ledger

    root = tmp_path / "ws"
    shutil.copytree(built["ws"].root, root)
    with Ledger(root / "ledger.sqlite") as led:
        for stage in ("odometry", "shard"):
            led.forget(stage, "walk2-c000")
        led.record("filter", "walk2-c000", "walk2", "clip", "filtered", "not walking forward (speed 0.1 m/s)")
    res = CliRunner().invoke(app, ["report", "--workspace", str(root), "--quiet"])
    assert res.exit_code == 0, res.output
    page = (root / "report" / "clips" / "walk2-c000" / "index.html").read_text()
    assert page.count("class=upstream>upstream<") == 2 and "not walking forward" in page
