"""One client for any OpenAI-compatible chat endpoint (OpenAI, vLLM, Ollama, llama.cpp, LM Studio).

It speaks through the `openai` SDK with the SDK's own retries off, and adds:

- retries with exponential backoff and jitter on rate limits (429, honouring ``Retry-After``),
  server errors (5xx), timeouts and dropped connections; other 4xx answers are the user's to
  fix and raise `UserError` at once;
- structured output in the dialect the server speaks (`STRUCTURED_DIALECTS`);
- images only for a model declared able to see (`Endpoint.vision`): a request with an image
  part for a text-only model is a programming error (`ValueError`), never sent;
- bounded concurrency (a semaphore: at most `Endpoint.concurrency` requests in flight, whatever
  the number of calling threads);
- token usage and cost (`Pricing`, US dollars per million tokens).

Thread-safe: one `ChatClient` may serve many threads.
"""

from __future__ import annotations

import dataclasses
import os
import random
import threading
import time
import urllib.parse
from collections.abc import Callable
from typing import Any

from vsfl.errors import UserError
from vsfl.generators.vlm.redact import redact_url, scrub

STRUCTURED_DIALECTS = ("openai", "llama-cpp", "gbnf", "none")
"""How to ask for schema-constrained output:

- ``openai``: ``response_format={"type": "json_schema", "json_schema": {"name", "schema",
  "strict": false}}`` (OpenAI, vLLM, Ollama >= 0.5, LM Studio). Not strict because OpenAI's
  strict mode refuses the ``prefixItems`` that the config's fixed-length arrays need;
- ``llama-cpp``: ``response_format={"type": "json_object", "schema": {...}}``, the form
  llama-cpp-python's server takes (it answers HTTP 500 to ``json_schema``, docs/references.md §5);
- ``gbnf``: ``"grammar": "<GBNF>"`` compiled from the schema by `vsfl.generators.vlm.gbnf`
  (llama.cpp servers): bounded integers and compact JSON, which llama-cpp-python's own schema
  converter does not give. The embedded model uses it;
- ``none``: free text (the thesis' tag format).
"""


@dataclasses.dataclass(frozen=True)
class Pricing:
    """US dollars per million input (prompt) and output (completion) tokens.

    known=False marks a model whose price vsfl does not know: its cost is reported as unknown,
    not as zero.
    """

    input_per_million: float = 0.0
    output_per_million: float = 0.0
    known: bool = True

    def cost(self, prompt_tokens: int, completion_tokens: int) -> float:
        return (prompt_tokens * self.input_per_million + completion_tokens * self.output_per_million) / 1e6


FREE = Pricing(0.0, 0.0)
"""A local model: no cost."""

GPT_4_1_PRICING = Pricing(2.00, 8.00)
"""gpt-4.1 (the thesis' gpt-4.1-2025-04-14) at OpenAI's list price when it was released
(April 2025): $2.00 per 1M input tokens, $8.00 per 1M output tokens (cached input, $0.50, is
not modelled). Check the current price list before trusting a cost."""

KNOWN_PRICES = {
    "gpt-4.1-nano": Pricing(0.10, 0.40),
    "gpt-4.1-mini": Pricing(0.40, 1.60),
    "gpt-4.1": GPT_4_1_PRICING,
}
"""List prices (April 2025) by model-name prefix; the longest matching prefix wins."""


def default_pricing(model: str) -> Pricing:
    """The known price of `model` (by longest prefix), else ``Pricing(known=False)``."""
    for prefix in sorted(KNOWN_PRICES, key=len, reverse=True):
        if model.startswith(prefix):
            return KNOWN_PRICES[prefix]
    return Pricing(known=False)


@dataclasses.dataclass(frozen=True)
class Endpoint:
    """Where and how to reach a chat model.

    base_url: e.g. ``https://api.openai.com/v1`` or ``http://127.0.0.1:8000/v1``.
    api_key_env: name of the environment variable holding the key (None: no key; local servers
    ignore it). vision: the model can see images. structured: one of `STRUCTURED_DIALECTS`.
    timeout_s: per-request timeout. max_retries: retries after the first try.
    backoff_initial_s / backoff_max_s: the first retry's delay scale and the cap (seconds).
    concurrency: requests in flight at most. sampling: extra request fields sent with every
    chat request (e.g. llama.cpp's ``top_k``, ``min_p``); recorded by the caller.
    """

    base_url: str = dataclasses.field(repr=False)  # may hold credentials: see vsfl.generators.vlm.redact
    model: str
    api_key_env: str | None = "OPENAI_API_KEY"
    vision: bool = False
    structured: str = "none"
    pricing: Pricing = Pricing(known=False)
    timeout_s: float = 120.0
    max_retries: int = 6
    backoff_initial_s: float = 1.0
    backoff_max_s: float = 60.0
    concurrency: int = 4
    sampling: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.structured not in STRUCTURED_DIALECTS:
            raise UserError(f"unknown structured-output dialect {self.structured!r}; use one of {STRUCTURED_DIALECTS}")
        if self.concurrency < 1:
            raise UserError(f"concurrency must be >= 1, got {self.concurrency}")


@dataclasses.dataclass(frozen=True)
class ChatReply:
    """One successful completion.

    text: the message content ('' when the server sent none); finish_reason: e.g. ``stop`` or
    ``length``; prompt_tokens / completion_tokens: as reported (0 when not, see
    usage_reported); cost_usd: None when the price is unknown; latency_s: wall time of the
    whole call including retries and backoff; attempts: tries made (1 = no retry).
    """

    text: str
    finish_reason: str | None
    prompt_tokens: int
    completion_tokens: int
    usage_reported: bool
    cost_usd: float | None
    latency_s: float
    attempts: int
    model: str


class RequestFailed(Exception):
    """A request that still failed after every retry (timeouts, 429s, 5xx, lost connections).

    `str(error)` is one line; `attempts` is the number of tries made; `connection` is True when
    the server could not be reached at all.
    """

    def __init__(self, message: str, attempts: int, connection: bool = False):
        super().__init__(message)
        self.attempts = attempts
        self.connection = connection


def backoff_delay(retry: int, initial_s: float, max_s: float, rng: random.Random) -> float:
    """Seconds to wait before retry number `retry` (0-based): "equal jitter" exponential backoff,
    uniform in [d/2, d] with d = min(max_s, initial_s * 2**retry)."""
    ceiling = min(max_s, initial_s * (2.0**retry))
    return ceiling / 2.0 + rng.random() * ceiling / 2.0


def structured_output_fields(dialect: str, schema: dict[str, Any] | None, name: str = "reply") -> dict[str, Any]:
    """The request fields that ask `dialect` for replies matching `schema` ({} for free text)."""
    if schema is None or dialect == "none":
        return {}
    if dialect == "openai":
        return {
            "response_format": {"type": "json_schema", "json_schema": {"name": name, "schema": schema, "strict": False}}
        }
    if dialect == "llama-cpp":
        return {"response_format": {"type": "json_object", "schema": schema}}
    if dialect == "gbnf":
        from vsfl.generators.vlm.gbnf import schema_to_gbnf

        return {"grammar": schema_to_gbnf(schema)}
    raise ValueError(f"unknown dialect {dialect!r}")


def split_query(url: str) -> tuple[str, dict[str, str]]:
    """(`url` without its query and fragment, the query's parameters).

    The openai SDK appends request paths to the base URL's query (``/v1?key=K`` becomes
    ``/v1/?key=Kchat/completions``), so a query written into ``--base-url`` is sent as the SDK's
    ``default_query`` instead: on every request, after the request's own path."""
    parts = urllib.parse.urlsplit(url)
    if not parts.query and not parts.fragment:
        return url, {}
    base = urllib.parse.urlunsplit((parts.scheme, parts.netloc, parts.path, "", ""))
    return base, dict(urllib.parse.parse_qsl(parts.query, keep_blank_values=True))


def _has_image(messages: list[dict[str, Any]]) -> bool:
    for message in messages:
        content = message.get("content")
        if isinstance(content, list) and any(part.get("type") == "image_url" for part in content):
            return True
    return False


def _one_line(text: str, limit: int = 300) -> str:
    line = " ".join(str(text).split())
    return line if len(line) <= limit else line[: limit - 3] + "..."


def _retry_after_s(exc: Exception) -> float | None:
    response = getattr(exc, "response", None)
    headers = getattr(response, "headers", None)
    if not headers:
        return None
    value = headers.get("retry-after")
    try:
        return float(value) if value is not None else None
    except ValueError:
        return None


class ChatClient:
    """Chat completions against one `Endpoint` (see the module docstring).

    Requests go to the real ``endpoint.base_url``; every message it raises (`UserError`,
    `RequestFailed`) shows it as `shown_url` (`redact_url`: no userinfo, no secret-looking query
    values) and has the URL's secrets scrubbed from whatever the server said.
    """

    def __init__(self, endpoint: Endpoint, *, seed: int = 0, sleep: Callable[[float], None] = time.sleep):
        import openai

        self.endpoint = endpoint
        self.shown_url = redact_url(endpoint.base_url)
        self._openai = openai
        api_key = "not-needed"
        if endpoint.api_key_env:
            api_key = os.environ.get(endpoint.api_key_env, "")
            if not api_key:
                if "api.openai.com" in endpoint.base_url:
                    raise UserError(f"set the environment variable {endpoint.api_key_env} to your OpenAI API key")
                api_key = "not-needed"
        base_url, query = split_query(endpoint.base_url)
        self._client = openai.OpenAI(
            base_url=base_url, api_key=api_key, timeout=endpoint.timeout_s, max_retries=0, default_query=query or None
        )
        self._slots = threading.BoundedSemaphore(endpoint.concurrency)
        self._rng = random.Random(seed)
        self._rng_lock = threading.Lock()
        self._sleep = sleep

    # ------------------------------------------------------------------------------------ checks
    def check_reachable(self) -> None:
        """Raise a one-line `UserError` when the server cannot be reached (GET /models).

        A server without /models (404) counts as reachable.
        """
        openai = self._openai
        try:
            self._client.with_options(timeout=min(10.0, self.endpoint.timeout_s)).models.list()
        except openai.NotFoundError:
            return
        except openai.APIConnectionError as exc:
            raise UserError(self._scrub(f"cannot reach the model server at {self.shown_url}: {_cause(exc)}")) from None
        except openai.AuthenticationError as exc:
            raise UserError(
                self._scrub(f"the model server at {self.shown_url} refused the API key: {_status_line(exc)}")
            ) from None
        except openai.APIStatusError:
            return  # it answers; /models may just be unsupported

    # ---------------------------------------------------------------------------------- requests
    def complete(
        self,
        messages: list[dict[str, Any]],
        *,
        temperature: float,
        max_tokens: int | None = None,
        seed: int | None = None,
        schema: dict[str, Any] | None = None,
        schema_name: str = "reply",
    ) -> ChatReply:
        """One chat completion, retried as the module docstring says.

        Raises `RequestFailed` after the last retry, `UserError` for answers that retrying
        cannot fix (400, 401, 403, 404, 422 ...), `ValueError` for an image sent to a text-only
        model.
        """
        openai = self._openai
        endpoint = self.endpoint
        if _has_image(messages) and not endpoint.vision:
            raise ValueError(f"model {endpoint.model} is declared text-only; refusing to send it an image")
        kwargs: dict[str, Any] = {"model": endpoint.model, "messages": messages, "temperature": temperature}
        if max_tokens is not None:
            kwargs["max_tokens"] = max_tokens
        if seed is not None:
            kwargs["seed"] = seed
        extra = dict(endpoint.sampling)
        extra.update(structured_output_fields(endpoint.structured, schema, schema_name))
        if extra:
            # Through extra_body so that the SDK's typed parameters cannot reshape a dialect
            # they do not know (llama.cpp's json_object + schema, its grammar field).
            kwargs["extra_body"] = extra
        started = time.monotonic()
        attempts = 0
        while True:
            attempts += 1
            try:
                with self._slots:
                    completion = self._client.chat.completions.create(**kwargs)
                return self._reply(completion, started, attempts)
            except (openai.RateLimitError, openai.InternalServerError, openai.APIConnectionError) as exc:
                problem, connection, wait_hint = _transient(exc, openai)
            except openai.APIStatusError as exc:
                if exc.status_code in (408, 409):
                    problem, connection, wait_hint = _status_line(exc), False, None
                else:
                    raise UserError(
                        self._scrub(f"the model server at {self.shown_url} answered {_status_line(exc)}")
                    ) from None
            if attempts > endpoint.max_retries:
                raise RequestFailed(self._scrub(f"{problem} (gave up after {attempts} tries)"), attempts, connection)
            with self._rng_lock:
                delay = backoff_delay(attempts - 1, endpoint.backoff_initial_s, endpoint.backoff_max_s, self._rng)
            if wait_hint is not None:
                delay = min(max(delay, wait_hint), endpoint.backoff_max_s)
            self._sleep(delay)

    def _scrub(self, text: str) -> str:
        return scrub(text, self.endpoint.base_url)

    def _reply(self, completion: Any, started: float, attempts: int) -> ChatReply:
        choices = getattr(completion, "choices", None) or []
        if not choices:
            text, finish = "", None
        else:
            text = choices[0].message.content or ""
            finish = choices[0].finish_reason
        usage = getattr(completion, "usage", None)
        prompt_tokens = int(getattr(usage, "prompt_tokens", 0) or 0) if usage else 0
        completion_tokens = int(getattr(usage, "completion_tokens", 0) or 0) if usage else 0
        pricing = self.endpoint.pricing
        cost = pricing.cost(prompt_tokens, completion_tokens) if pricing.known else None
        return ChatReply(
            text=text,
            finish_reason=finish,
            prompt_tokens=prompt_tokens,
            completion_tokens=completion_tokens,
            usage_reported=usage is not None,
            cost_usd=cost,
            latency_s=time.monotonic() - started,
            attempts=attempts,
            model=getattr(completion, "model", None) or self.endpoint.model,
        )


def _cause(exc: Exception) -> str:
    cause = exc.__cause__ or exc.__context__
    text = str(cause) if cause is not None else str(exc)
    if "refused" in text.lower():
        return "connection refused"
    return _one_line(text or type(exc).__name__, 160)


def _status_line(exc: Any) -> str:
    body = getattr(exc, "body", None)
    message = None
    if isinstance(body, dict):
        error = body.get("error", body)
        message = error.get("message") if isinstance(error, dict) else str(error)
        if message is None and isinstance(body.get("detail"), str):
            message = body["detail"]
    if message is None:
        message = getattr(exc, "message", "") or str(exc)
    return f"HTTP {exc.status_code}: {_one_line(message, 200)}"


def _transient(exc: Exception, openai: Any) -> tuple[str, bool, float | None]:
    """(one-line problem, is-a-connection-failure, server's Retry-After seconds or None)."""
    if isinstance(exc, openai.APITimeoutError):
        return "request timed out", False, None
    if isinstance(exc, openai.APIConnectionError):
        return f"cannot reach the model server ({_cause(exc)})", True, None
    return _status_line(exc), False, _retry_after_s(exc)
