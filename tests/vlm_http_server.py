"""A small, real OpenAI-compatible HTTP server for the VLM tests (stdlib, one thread per request).

It serves ``GET /v1/models`` and ``POST /v1/chat/completions`` on 127.0.0.1 and answers each
chat request by calling a *behaviour*: the next one from a script (a queue), else the default.
A behaviour gets the request number and body and returns an `Answer`: a reply text with token
counts, an HTTP error (429 with Retry-After, 5xx, 401 ...), a delay (to make a client time out)
or a block on an event (to freeze a run mid-way and kill it). Every request body is kept, and
the highest number of requests in flight at once is tracked.

Not a mock of the client: the client under test talks HTTP to it through the openai SDK.
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from collections import deque
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, Self
from urllib.parse import urlsplit


@dataclasses.dataclass
class Answer:
    text: str | None = None
    status: int = 200
    error: str = "error"
    headers: dict[str, str] = dataclasses.field(default_factory=dict)
    delay_s: float = 0.0
    wait_for: threading.Event | None = None
    prompt_tokens: int = 100
    completion_tokens: int = 20
    finish_reason: str = "stop"
    raw_body: bytes | None = None


Behaviour = Callable[[int, dict[str, Any]], Answer]


def reply(text: str, **kwargs: Any) -> Behaviour:
    return lambda number, body: Answer(text=text, **kwargs)


def error(status: int, message: str = "error", headers: dict[str, str] | None = None) -> Behaviour:
    return lambda number, body: Answer(status=status, error=message, headers=headers or {})


class FakeOpenAIServer:
    """Use as a context manager; `base_url` is ``http://127.0.0.1:PORT/v1``."""

    def __init__(self, default: Behaviour | None = None, model: str = "fake-model"):
        self.default = default or reply("no script")
        self.script: deque[Behaviour] = deque()
        self.requests: list[dict[str, Any]] = []
        self.authorizations: list[str | None] = []
        self.paths: list[str] = []
        self.model = model
        self.lock = threading.Lock()
        self.in_flight = 0
        self.max_in_flight = 0
        self.count = 0
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args: Any) -> None:
                pass

            def _send(self, status: int, payload: bytes, headers: dict[str, str] | None = None) -> None:
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(payload)))
                for key, value in (headers or {}).items():
                    self.send_header(key, value)
                self.end_headers()
                try:
                    self.wfile.write(payload)
                except (BrokenPipeError, ConnectionResetError):
                    pass

            def do_GET(self) -> None:
                if urlsplit(self.path).path.rstrip("/").endswith("/models"):
                    body = {"object": "list", "data": [{"id": server.model, "object": "model", "owned_by": "test"}]}
                    self._send(200, json.dumps(body).encode())
                else:
                    self._send(404, b'{"error": {"message": "not found"}}')

            def do_POST(self) -> None:
                length = int(self.headers.get("Content-Length") or 0)
                body = json.loads(self.rfile.read(length) or b"{}")
                if not urlsplit(self.path).path.rstrip("/").endswith("/chat/completions"):
                    self._send(404, b'{"error": {"message": "not found"}}')
                    return
                with server.lock:
                    number = server.count
                    server.count += 1
                    server.requests.append(body)
                    server.authorizations.append(self.headers.get("Authorization"))
                    server.paths.append(self.path)
                    behaviour = server.script.popleft() if server.script else server.default
                    server.in_flight += 1
                    server.max_in_flight = max(server.max_in_flight, server.in_flight)
                try:
                    answer = behaviour(number, body)
                    if answer.wait_for is not None:
                        answer.wait_for.wait()
                    if answer.delay_s:
                        time.sleep(answer.delay_s)
                finally:
                    with server.lock:
                        server.in_flight -= 1
                if answer.raw_body is not None:
                    self._send(answer.status, answer.raw_body, answer.headers)
                    return
                if answer.status != 200:
                    payload = {"error": {"message": answer.error, "type": "test_error", "code": answer.status}}
                    self._send(answer.status, json.dumps(payload).encode(), answer.headers)
                    return
                payload = {
                    "id": f"chatcmpl-{number}",
                    "object": "chat.completion",
                    "created": 0,
                    "model": body.get("model", server.model),
                    "choices": [
                        {
                            "index": 0,
                            "message": {"role": "assistant", "content": answer.text},
                            "finish_reason": answer.finish_reason,
                        }
                    ],
                    "usage": {
                        "prompt_tokens": answer.prompt_tokens,
                        "completion_tokens": answer.completion_tokens,
                        "total_tokens": answer.prompt_tokens + answer.completion_tokens,
                    },
                }
                self._send(200, json.dumps(payload).encode())

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}/v1"

    def queue(self, *behaviours: Behaviour) -> None:
        with self.lock:
            self.script.extend(behaviours)

    def __enter__(self) -> Self:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


def level_reply_text(index: int, *, think: bool = True) -> str:
    """A thesis-format (tags) reply whose level is the template with the ball moved by `index`
    px: distinct levels for distinct indices."""
    blocks = [
        [[[100, 150], [330, 200]], 1],
        [[[160, 100], [160, 130]], 1],
        [[[100, 400], [250, 400]], 0],
        [[[350, 400], [500, 400]], 0],
    ]
    config = {"block": blocks, "ball": [[120 + index, 120, 20]]}
    parts = []
    if think:
        parts.append(f"<think>move the ball by {index}</think>")
    parts.append(f"<description>variation {index}</description>")
    parts.append("<new_game_config>\n```json\n" + json.dumps(config) + "\n```\n</new_game_config>")
    return "\n".join(parts)


def levels_by_request(number: int, body: dict[str, Any]) -> Answer:
    """Default behaviour: request k answers `level_reply_text(k)`."""
    return Answer(text=level_reply_text(number), prompt_tokens=1000, completion_tokens=50)
