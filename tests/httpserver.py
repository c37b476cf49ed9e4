"""A local HTTP server on 127.0.0.1 for offline download tests: Range requests (resume),
a connection cut mid-transfer, 404s and transient 503s; it records every request."""

from __future__ import annotations

import re
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path


class MediaServer:
    def __init__(self, root: Path):
        self.root = Path(root)
        self.requests: list[tuple[str, str, str | None]] = []  # (method, path, Range header)
        # path -> (GETs to serve whole first, bytes to send before dropping the connection);
        # applies to every later GET until the entry is removed
        self.cut_after: dict[str, tuple[int, int]] = {}
        self.gets: dict[str, int] = {}
        self.fail_times: dict[str, int] = {}  # path -> how many 503s to answer first
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_HEAD(self):
                self._serve(head=True)

            def do_GET(self):
                self._serve(head=False)

            def _serve(self, head: bool):
                rng = self.headers.get("Range")
                server.requests.append((self.command, self.path, rng))
                name = self.path.split("?")[0].lstrip("/")
                if server.fail_times.get(name, 0) > 0:
                    server.fail_times[name] -= 1
                    self.send_error(503, "Service Unavailable")
                    return
                f = server.root / name
                if not f.is_file():
                    self.send_error(404, "Not Found")
                    return
                data = f.read_bytes()
                start = 0
                m = re.match(r"bytes=(\d+)-", rng or "")
                if m:
                    start = int(m.group(1))
                    self.send_response(206)
                    self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
                else:
                    self.send_response(200)
                self.send_header("Content-Type", "video/mp4")
                self.send_header("Accept-Ranges", "bytes")
                self.send_header("Content-Length", str(len(data) - start))
                self.end_headers()
                if head:
                    return
                body = data[start:]
                server.gets[name] = server.gets.get(name, 0) + 1
                cut = None
                if name in server.cut_after and server.gets[name] > server.cut_after[name][0]:
                    cut = server.cut_after[name][1]
                if cut is not None:
                    self.wfile.write(body[:cut])
                    self.wfile.flush()
                    self.close_connection = True
                    self.connection.shutdown(2)
                    return
                self.wfile.write(body)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.httpd.server_address[1]}"

    def __enter__(self) -> "MediaServer":
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
