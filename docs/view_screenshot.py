"""The picture of docs/report.md's "In 3D": a clip's Rerun recording in Rerun's own web viewer,
opened in Debian's Chromium (headless, software WebGL) and screenshotted.

    .venv/bin/python docs/view_screenshot.py W/view/CLIP.rrd [--out docs/img/view.jpg] [--wait 50]

The viewer is `rerun --serve-web` on 127.0.0.1 (free ports), with Rerun's analytics off
(``report.view.telemetry_off``); the software rasterizer needs about a minute on two cores."""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def screenshot(rrd: Path, out: Path, wait_s: float = 50.0, size=(1600, 900)) -> None:
    import cv2
    from playwright.sync_api import sync_playwright

    from stereourban.report.view import telemetry_off

    telemetry_off()
    web, grpc = free_port(), free_port()
    rerun = shutil.which("rerun", path=str(Path(sys.executable).parent)) or "rerun"
    srv = subprocess.Popen([rerun, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web),
                            "--port", str(grpc), str(rrd)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           start_new_session=True)  # its own group: the wrapper script starts the viewer binary
    try:
        for _ in range(100):  # until the web server answers
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", web)) == 0:
                    break
            time.sleep(0.1)
        url = f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy&renderer=webgl"
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=shutil.which("chromium") or "/usr/bin/chromium",
                                        args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader"])
            page = browser.new_page(viewport={"width": size[0], "height": size[1]})
            page.goto(url, timeout=60_000)
            time.sleep(wait_s)  # the software rasterizer draws the first frames slowly
            png = out.with_suffix(".png")
            page.screenshot(path=str(png))
            browser.close()
        if out.suffix.lower() in (".jpg", ".jpeg"):
            cv2.imwrite(str(out), cv2.imread(str(png)), [cv2.IMWRITE_JPEG_QUALITY, 82])
            png.unlink()
    finally:
        os.killpg(srv.pid, signal.SIGTERM)
        srv.wait(timeout=10)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rrd", type=Path)
    ap.add_argument("--out", type=Path, default=Path("docs/img/view.jpg"))
    ap.add_argument("--wait", type=float, default=50.0)
    a = ap.parse_args()
    screenshot(a.rrd, a.out, a.wait)
    print(a.out)
