"""The local web server of `vsfl view`: the standard library's `ThreadingHTTPServer` bound to
127.0.0.1, serving the page (``vsfl/view/static/``: plain HTML, JavaScript and CSS shipped in
the package, nothing from the network) and the JSON API of `vsfl.view.app.App`.

    server = make_server(App(["runs/v-sfl"]), port=0)   # 0: a free port
    print(url_of(server)); server.serve_forever()
"""

from __future__ import annotations

import http.server
import threading
from importlib import resources
from urllib.parse import urlsplit

from vsfl.errors import UserError
from vsfl.view.app import App

HOST = "127.0.0.1"
STATIC_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                ".css": "text/css; charset=utf-8", ".svg": "image/svg+xml", ".png": "image/png"}


def static_file(name: str) -> bytes | None:
    """The bytes of the shipped static file `name` (no folders), or None."""
    if "/" in name or "\\" in name or name.startswith(".") or not any(name.endswith(s) for s in STATIC_TYPES):
        return None
    item = resources.files("vsfl.view").joinpath("static", name)
    return item.read_bytes() if item.is_file() else None


class Handler(http.server.BaseHTTPRequestHandler):
    """GET only: ``/`` the page, ``/static/NAME`` its files, ``/api/...`` the app's API."""

    server: ViewServer
    protocol_version = "HTTP/1.1"

    def do_GET(self) -> None:  # http.server's name for the GET handler
        path = urlsplit(self.path).path
        if path in ("/", "/index.html"):
            self._static("index.html")
        elif path == "/favicon.ico":
            self._static("favicon.svg")
        elif path.startswith("/static/"):
            self._static(path.removeprefix("/static/"))
        elif path.startswith("/api/"):
            try:
                status, kind, body, headers = self.server.app.handle(self.path)
            except Exception as exc:  # noqa: BLE001 (a bug must not take the server down; the page shows the line)
                self.server.errors.append(f"{type(exc).__name__}: {exc}")
                status, kind, body, headers = 500, "application/json", \
                    b'{"error": "internal error in vsfl view (see the terminal)"}', {}
                self.log_error("error on %s: %r", self.path, exc)
            self._send(status, kind, body, headers)
        else:
            self._send(404, "text/plain; charset=utf-8", b"not found\n")

    def _static(self, name: str) -> None:
        body = static_file(name)
        if body is None:
            self._send(404, "text/plain; charset=utf-8", b"not found\n")
            return
        suffix = name[name.rfind("."):]
        self._send(200, STATIC_TYPES[suffix], body, {"Cache-Control": "no-cache"})

    def _send(self, status: int, kind: str, body: bytes, headers: dict[str, str] | None = None) -> None:
        try:
            self.send_response(status)
            self.send_header("Content-Type", kind)
            self.send_header("Content-Length", str(len(body)))
            for key, value in (headers or {}).items():
                self.send_header(key, value)
            self.end_headers()
            self.wfile.write(body)
        except (BrokenPipeError, ConnectionResetError):  # the page went away (a new page, a closed tab)
            self.close_connection = True

    def log_message(self, format: str, *args) -> None:
        if self.server.verbose:
            super().log_message(format, *args)


class ViewServer(http.server.ThreadingHTTPServer):
    daemon_threads = True

    def __init__(self, app: App, port: int, verbose: bool = False):
        self.app, self.verbose = app, verbose
        self.errors: list[str] = []
        """Unexpected exceptions met while answering (tests check it stays empty)."""
        super().__init__((HOST, port), Handler)


def make_server(app: App, port: int = 0, verbose: bool = False) -> ViewServer:
    """A server for `app` on 127.0.0.1:`port` (0: a free port). Raises `UserError` when the port
    cannot be had."""
    if not 0 <= port <= 65535:
        raise UserError(f"--port must be 0..65535, got {port}")
    try:
        return ViewServer(app, port, verbose)
    except OSError as exc:
        raise UserError(f"cannot listen on {HOST}:{port} ({exc.strerror or exc})") from None


def url_of(server: ViewServer) -> str:
    host, port = server.server_address[:2]
    return f"http://{host}:{port}/"


def serve_in_thread(server: ViewServer) -> threading.Thread:
    """Serve in a daemon thread (tests; stop with ``server.shutdown()``)."""
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    return thread
