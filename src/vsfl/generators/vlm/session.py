"""Opening a model for a run: a remote OpenAI-compatible endpoint, or the embedded one.

`open_model` is a context manager yielding a `ModelSession` (a ready `ChatClient` and the
facts a record needs), and, for the embedded model, starting the llama server on entry and
stopping it on exit, whatever happens in between.
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
from collections.abc import Iterator
from typing import Any

from vsfl.errors import UserError
from vsfl.generators.vlm.client import ChatClient, Endpoint, Pricing, default_pricing
from vsfl.generators.vlm.embedded import EmbeddedServer, embedded_endpoint, require_embedded
from vsfl.generators.vlm.redact import redact_url

SEEING_MODEL_PREFIXES = ("gpt-4.1", "gpt-4o", "gpt-5", "o3", "o4")
"""Models assumed able to see when ``vision`` is left to auto (None)."""


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """What the user asked for. base_url None means the embedded model.

    vision None: auto (True for `SEEING_MODEL_PREFIXES`, False otherwise and for the embedded
    model). structured "auto": gbnf for the embedded model, none (free text, the thesis'
    tags) for a remote one. price_input / price_output: US$ per 1M tokens, overriding
    `default_pricing`. embedded_threads / embedded_servers: CPU threads per embedded llama
    server, and how many such servers to run side by side (requests are spread over them).
    """

    base_url: str | None = dataclasses.field(default=None, repr=False)  # may hold credentials
    model: str | None = None
    api_key_env: str | None = "OPENAI_API_KEY"
    vision: bool | None = None
    structured: str = "auto"
    concurrency: int | None = None
    timeout_s: float | None = None
    max_retries: int = 6
    price_input: float | None = None
    price_output: float | None = None
    embedded_threads: int = 1
    embedded_servers: int = 1

    @property
    def embedded(self) -> bool:
        return self.base_url is None


class BalancedClient:
    """Spreads `complete` calls over several `ChatClient`s (one per embedded server): each call
    goes to the client with the fewest calls in flight. Thread-safe."""

    def __init__(self, clients: list[ChatClient]):
        self.clients = clients
        self._busy = [0] * len(clients)
        self._lock = threading.Lock()

    def complete(self, *args: Any, **kwargs: Any) -> Any:
        with self._lock:
            index = min(range(len(self.clients)), key=self._busy.__getitem__)
            self._busy[index] += 1
        try:
            return self.clients[index].complete(*args, **kwargs)
        finally:
            with self._lock:
                self._busy[index] -= 1


@dataclasses.dataclass
class ModelSession:
    """A ready client; `base_url_label` is what records store and messages show: the base URL
    as `redact_url` writes it (no credentials), or ``embedded`` for vsfl's own server, whose
    port changes every run."""

    client: ChatClient | BalancedClient
    endpoint: Endpoint
    base_url_label: str
    embedded: bool


def _remote_endpoint(spec: ModelSpec) -> Endpoint:
    if not spec.model:
        raise UserError("--model is required with --base-url (the model name the server knows)")
    vision = spec.vision if spec.vision is not None else spec.model.startswith(SEEING_MODEL_PREFIXES)
    pricing = default_pricing(spec.model)
    if spec.price_input is not None or spec.price_output is not None:
        pricing = Pricing(spec.price_input or 0.0, spec.price_output or 0.0)
    structured = "none" if spec.structured == "auto" else spec.structured
    return Endpoint(
        base_url=spec.base_url,
        model=spec.model,
        api_key_env=spec.api_key_env,
        vision=vision,
        structured=structured,
        pricing=pricing,
        timeout_s=spec.timeout_s if spec.timeout_s is not None else 120.0,
        max_retries=spec.max_retries,
        concurrency=spec.concurrency if spec.concurrency is not None else 4,
    )


@contextlib.contextmanager
def open_model(spec: ModelSpec, *, seed: int = 0) -> Iterator[ModelSession]:
    """Yield a `ModelSession` for `spec`; raise a one-line `UserError` when the server cannot
    be reached or the embedded extra is missing."""
    if not spec.embedded:
        endpoint = _remote_endpoint(spec)
        client = ChatClient(endpoint, seed=seed)
        client.check_reachable()
        yield ModelSession(client, endpoint, redact_url(spec.base_url) or "", embedded=False)
        return
    if spec.vision:
        raise UserError("the embedded model (Gemma 3 270M) is text-only: drop --vision or pass --base-url")
    if spec.model:
        raise UserError("--model needs --base-url; without it vsfl runs its embedded model")
    if spec.structured == "none":
        raise UserError(
            "the embedded model is a base model: it needs schema-constrained replies (not --structured none)"
        )
    require_embedded()
    if spec.embedded_servers < 1:
        raise UserError(f"the number of embedded servers must be >= 1, got {spec.embedded_servers}")
    with contextlib.ExitStack() as stack:
        servers = [stack.enter_context(EmbeddedServer(n_threads=spec.embedded_threads))
                   for _ in range(spec.embedded_servers)]  # fmt: skip
        endpoints = []
        for server in servers:
            endpoint = embedded_endpoint(
                server.base_url,
                concurrency=spec.concurrency if spec.concurrency is not None else 1,
                timeout_s=spec.timeout_s if spec.timeout_s is not None else 600.0,
            )
            if spec.structured not in ("auto", endpoint.structured):
                endpoint = dataclasses.replace(endpoint, structured=spec.structured)
            endpoints.append(endpoint)
        clients = [ChatClient(endpoint, seed=seed + i) for i, endpoint in enumerate(endpoints)]
        client = clients[0] if len(clients) == 1 else BalancedClient(clients)
        total = dataclasses.replace(endpoints[0], concurrency=sum(e.concurrency for e in endpoints))
        yield ModelSession(client, total, "embedded", embedded=True)
