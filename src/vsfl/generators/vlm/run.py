"""Filling a pool: VLM attempts until N distinct valid levels, or levels from a sampler.

`generate_vlm_pool` runs attempts on worker threads (at most the endpoint's concurrency in
flight), turns every reply into a record (accepted, or rejected with a reason) and hands it to a
`PoolWriter` on the calling thread. Run again on the same pool it continues: attempt indices
missing from the log are made first, then new ones, each with the seed `attempt_seed(seed,
attempt)`, until the pool holds N levels (a few more when concurrent requests finish after the
N-th; they are kept, since they were paid for) or the attempt budget is spent.

`generate_sampled_pool` writes the levels of a non-VLM generator
(`vsfl.generators.sample_levels`) in the same record format.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import itertools
import queue
import threading
from collections.abc import Callable, Iterator
from typing import Any

from vsfl.errors import UserError
from vsfl.game.level import Level
from vsfl.generators.vlm.client import RequestFailed
from vsfl.generators.vlm.parse import parse_generation_reply
from vsfl.generators.vlm.pool import PoolStats, PoolWriter
from vsfl.generators.vlm.prompts import Prompt, build_generator_prompt, get_variant
from vsfl.generators.vlm.schemas import FULL_RADIUS_RANGE, generator_reply_schema
from vsfl.generators.vlm.session import ModelSession

CONSECUTIVE_FAILURES_TO_ABORT = 3
"""Stop the run when this many attempts in a row failed at the HTTP level after their retries."""

OnRecord = Callable[[dict[str, Any], PoolWriter], None]


def attempt_seed(seed: int, attempt: int) -> int:
    """The seed of attempt `attempt` of a run seeded `seed`: 31 bits of SHA-256, so that runs
    with neighbouring seeds share no attempt seed."""
    digest = hashlib.sha256(f"vsfl-vlm:{seed}:{attempt}".encode()).digest()
    return int.from_bytes(digest[:4], "big") & 0x7FFFFFFF


def utc_now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds").replace("+00:00", "Z")


@dataclasses.dataclass(frozen=True)
class VlmGenerationSettings:
    """One VLM generation run.

    variant: prompt variant name; example / example_name: the in-context example;
    temperature: sampling temperature (the thesis: 1.0); max_tokens: completion limit (None:
    the server's); max_text_chars / radius_range / min_blocks: schema bounds on think/description
    length, on the ball radius and on the number of blocks (structured dialects only); seed: run
    seed, see `attempt_seed`.
    """

    variant: str
    example: Level
    example_name: str = "hole_hard"
    temperature: float = 1.0
    max_tokens: int | None = None
    max_text_chars: int | None = None
    radius_range: tuple[int, int] = FULL_RADIUS_RANGE
    min_blocks: int = 1
    seed: int = 0


def _check_same_run(writer: PoolWriter, fields: dict[str, Any]) -> None:
    first = writer.first_record
    if first is None:
        return
    for key in ("generator", "variant", "model", "example_hash"):
        if key in fields and first.get(key) != fields[key]:
            raise UserError(
                f"{writer.pool_path} was made with {key}={first.get(key)!r}, not {fields[key]!r}; "
                "write to another pool (-o) or use the same settings"
            )


def _pending_attempts(writer: PoolWriter) -> Iterator[int]:
    """Attempt indices not yet in the log: holes left by a killed concurrent run, then new ones."""
    for attempt in range(writer.next_attempt):
        if attempt not in writer.done_attempts:
            yield attempt
    yield from itertools.count(writer.next_attempt)


def vlm_record(
    *,
    common: dict[str, Any],
    attempt: int,
    seed: int,
    reply: Any | None,
    failure: RequestFailed | None,
    example_hash: str,
) -> dict[str, Any]:
    """The record of one attempt from its reply (or its request failure)."""
    record = dict(common)
    record.update(attempt=attempt, seed=seed)
    if failure is not None:
        record.update(
            raw_reply=None, finish_reason=None, think=None, description=None, status="rejected",
            reason="request_failed", detail=str(failure), level=None, level_hash=None,
            prompt_tokens=0, completion_tokens=0, cost_usd=0.0, latency_s=None,
            request_attempts=failure.attempts,
        )  # fmt: skip
        record["created_at"] = utc_now()
        return record
    parsed = parse_generation_reply(reply.text)
    record.update(
        raw_reply=reply.text, finish_reason=reply.finish_reason, think=parsed.think, description=parsed.description,
        prompt_tokens=reply.prompt_tokens, completion_tokens=reply.completion_tokens, cost_usd=reply.cost_usd,
        latency_s=round(reply.latency_s, 3), request_attempts=reply.attempts,
    )  # fmt: skip
    if parsed.level is not None:
        digest = parsed.level.stable_hash()
        if digest == example_hash:
            record.update(
                status="rejected",
                reason="copy_of_example",
                detail="the reply repeats the example",
                level=None,
                level_hash=digest,
            )
        else:
            record.update(status="accepted", reason=None, detail=None, level=parsed.level.to_dict(), level_hash=digest)
    else:
        reason, detail = parsed.reason, parsed.detail
        if reply.finish_reason == "length" and reason in ("json_syntax", "no_config", "level_format"):
            reason, detail = "truncated", f"the reply hit max_tokens ({detail})"
        record.update(status="rejected", reason=reason, detail=detail, level=None, level_hash=None)
    record["created_at"] = utc_now()
    return record


def generate_vlm_pool(
    writer: PoolWriter,
    session: ModelSession,
    settings: VlmGenerationSettings,
    *,
    target: int,
    max_attempts: int,
    on_record: OnRecord | None = None,
) -> PoolStats:
    """Make attempts until `writer` holds `target` levels or its log holds `max_attempts`
    attempts; return the log's stats. Replies already in flight when the target is reached are
    still recorded, so the pool may end with up to `concurrency - 1` levels beyond `target`.

    Raises `UserError` when the server stops answering (`CONSECUTIVE_FAILURES_TO_ABORT`
    failed attempts in a row) or answers something retrying cannot fix; every record written
    before stays.
    """
    variant = get_variant(settings.variant)
    endpoint = session.endpoint
    json_reply = endpoint.structured != "none"
    prompt: Prompt = build_generator_prompt(
        variant, settings.example, example_name=settings.example_name, vision=endpoint.vision, json_reply=json_reply
    )
    schema = None
    if json_reply:
        schema = generator_reply_schema(
            variant.think, settings.max_text_chars, settings.radius_range, settings.min_blocks
        )
    example_hash = settings.example.stable_hash()
    common = {
        "generator": "vlm", "variant": variant.name, "model": endpoint.model, "base_url": session.base_url_label,
        "structured": endpoint.structured, "temperature": settings.temperature, "max_tokens": settings.max_tokens,
        "example_name": settings.example_name, "example_hash": example_hash, "images_sent": prompt.images_sent,
        "notes": list(prompt.notes),
        "sampling": dict(endpoint.sampling) or None,
        "constraints": {"max_text_chars": settings.max_text_chars, "radius_range": list(settings.radius_range),
                        "min_blocks": settings.min_blocks}
        if json_reply else None,
    }  # fmt: skip
    _check_same_run(writer, common)
    if writer.accepted >= target or writer.stats.attempts >= max_attempts:
        return writer.stats

    jobs: queue.Queue = queue.Queue()
    results: queue.Queue = queue.Queue()
    stop = threading.Event()

    def work() -> None:
        while not stop.is_set():
            item = jobs.get()
            if item is None:
                return
            attempt, seed = item
            try:
                reply = session.client.complete(
                    prompt.messages, temperature=settings.temperature, max_tokens=settings.max_tokens,
                    seed=seed, schema=schema, schema_name="new_game",
                )  # fmt: skip
                results.put((attempt, seed, reply, None))
            except RequestFailed as failure:
                results.put((attempt, seed, None, failure))
            except BaseException as exc:  # noqa: BLE001 -- UserError and bugs: hand them to the main thread
                results.put((attempt, seed, None, exc))

    workers = [threading.Thread(target=work, daemon=True, name=f"vlm-{i}") for i in range(endpoint.concurrency)]
    for thread in workers:
        thread.start()
    pending = _pending_attempts(writer)
    in_flight = 0
    consecutive_failures = 0

    def submit() -> None:
        nonlocal in_flight
        attempt = next(pending)
        jobs.put((attempt, attempt_seed(settings.seed, attempt)))
        in_flight += 1

    try:
        while in_flight < endpoint.concurrency and writer.stats.attempts + in_flight < max_attempts:
            submit()
        while in_flight:
            attempt, seed, reply, problem = results.get()
            in_flight -= 1
            if problem is not None and not isinstance(problem, RequestFailed):
                raise problem
            record = vlm_record(
                common=common, attempt=attempt, seed=seed, reply=reply, failure=problem, example_hash=example_hash
            )
            record = writer.add(record)
            if on_record is not None:
                on_record(record, writer)
            consecutive_failures = consecutive_failures + 1 if problem is not None else 0
            if consecutive_failures >= CONSECUTIVE_FAILURES_TO_ABORT:
                raise UserError(f"the model server at {session.base_url_label} stopped answering: {problem}")
            if writer.accepted < target and writer.stats.attempts + in_flight < max_attempts:
                submit()
    finally:
        stop.set()
        for _ in workers:
            jobs.put(None)
    return writer.stats


MAX_SAMPLER_ROUNDS = 20
"""A sampled pool stops after this many batches even when duplicates keep it short."""


def generate_sampled_pool(
    writer: PoolWriter,
    generator: str,
    *,
    seed: int,
    target: int,
    on_record: OnRecord | None = None,
    sampler: Callable[[str, int, int, int], list[Level]] | None = None,
) -> PoolStats:
    """Write levels of the non-VLM `generator` until the pool holds `target` distinct levels.

    sampler(name, seed, n, start) -> the levels start .. start+n-1 of the generator's
    deterministic stream (default `vsfl.generators.sample_levels`). Level i of the stream is
    attempt i, so a resumed run asks only for the levels after those in the log. Duplicates
    leave the pool short, so batches go on (at most `MAX_SAMPLER_ROUNDS`) until it is full.
    """
    if sampler is None:
        try:
            from vsfl.generators import sample_levels as sampler
        except ImportError as exc:
            raise UserError(
                f"the {generator} generator is unavailable: vsfl.generators.sample_levels ({exc})"
            ) from None
    common = {"generator": generator, "variant": None, "model": None}
    _check_same_run(writer, common)
    start = writer.next_attempt
    for _ in range(MAX_SAMPLER_ROUNDS):
        if writer.accepted >= target:
            break
        levels = sampler(generator, seed, target - writer.accepted, start)
        for offset, level in enumerate(levels):
            attempt = start + offset
            if attempt in writer.done_attempts:
                continue
            record = dict(common, attempt=attempt, seed=seed)
            problems = level.validate()
            if problems:
                record.update(status="rejected", reason="invalid_level", detail="; ".join(map(str, problems)),
                              level=None, level_hash=None)  # fmt: skip
            else:
                record.update(status="accepted", reason=None, detail=None, level=level.to_dict(),
                              level_hash=level.stable_hash())  # fmt: skip
            record["created_at"] = utc_now()
            record = writer.add(record)
            if on_record is not None:
                on_record(record, writer)
        start += len(levels)
    return writer.stats
