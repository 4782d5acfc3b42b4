"""The pool store: append-only JSONL files of generation records.

A pool is two files:

- the **log** (``NAME.log.jsonl``): one record per generation attempt, accepted or rejected,
  in the order attempts finished;
- the **pool** (``NAME.jsonl``): the accepted records only, one per distinct scene
  (`Level.stable_hash`), in the order they were accepted.

A record is one JSON object per line (see `RECORD_FIELDS`). Each is written with a single
``write`` then flushed (and fsync'ed when ``durable``), log first, then pool. So a run killed at
any moment leaves at most one torn last line, which the next `PoolWriter` cuts off (that attempt
is simply made again), and an accepted record that reached the log but not the pool is copied
over on reopening: nothing is lost and nothing is duplicated.

Every generator (VLM or not) writes this format; training code reads it with `load_pool`.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import json
import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Self

from vsfl.errors import UserError
from vsfl.game import jsonfile
from vsfl.game.level import Level, LevelFormatError

RECORD_VERSION = 1

RECORD_FIELDS = {
    "version": "record format version (1)",
    "attempt": "0-based attempt index within the run; the attempt's seed derives from it",
    "generator": "vlm, random, procedural-shift, procedural-rotate, ...",
    "variant": "prompt variant (VLM only), e.g. variation-think",
    "model": "model name as sent to the server (VLM only)",
    "base_url": "the server's base URL with credentials redacted (redact_url); 'embedded' for vsfl's own llama "
    "server (VLM only)",
    "structured": "structured-output dialect: openai, llama-cpp or none (VLM only)",
    "temperature": "sampling temperature (VLM only)",
    "max_tokens": "completion token limit (VLM only)",
    "seed": "the attempt's seed (sent to the server for VLMs; the generator's seed otherwise)",
    "example_name": "name of the in-context example (VLM only)",
    "example_hash": "stable hash of the in-context example (VLM only)",
    "sampling": "extra sampling fields sent with the request, e.g. top_k, min_p (VLM only)",
    "constraints": "schema bounds of a structured request: max_text_chars, radius_range (VLM only)",
    "images_sent": "images attached to the request (VLM only)",
    "notes": "facts about the request, e.g. a visual variant sent without its picture",
    "raw_reply": "the model's reply text, unchanged (VLM only)",
    "finish_reason": "the server's finish reason, e.g. stop or length (VLM only)",
    "think": "the reply's think part, if any",
    "description": "the reply's description part, if any",
    "status": "accepted or rejected",
    "reason": "why it was rejected (see vsfl.generators.vlm.parse.REJECTION_REASONS), else null",
    "detail": "one line on the rejection, else null",
    "level": "the level in I-PHYRE's dict form (accepted records), else null",
    "level_hash": "Level.stable_hash() of the parsed level, when one parsed",
    "prompt_tokens": "input tokens reported by the server",
    "completion_tokens": "output tokens reported by the server",
    "cost_usd": "cost in US dollars (null when the model's price is unknown)",
    "latency_s": "wall time of the request including retries, seconds",
    "request_attempts": "HTTP tries made for this attempt (1 = no retry)",
    "created_at": "UTC time the record was written (ISO 8601)",
    "checksum": "sha256 (16 hex digits) of the record without this field (`record_checksum`); written by a "
    "writer opened with checksum=True (online re-grounding)",
}
"""Every field of a record and what it holds (absent fields read as null)."""


def _finite(value: Any) -> Any:
    """`value` with every NaN or infinite float replaced by None: records are standard JSON,
    which `iter_records` (`vsfl.game.jsonfile`) reads back (it refuses NaN and Infinity)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: _finite(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(item) for item in value]
    return value


def record_checksum(record: dict[str, Any]) -> str:
    """sha256 (16 hex digits) of `record` without its "checksum" field, as canonical JSON (sorted
    keys, no spaces): what a checksummed line carries, so that a reader can tell a line that was
    written whole from a damaged one."""
    body = {key: value for key, value in record.items() if key != "checksum"}
    text = json.dumps(_finite(body), ensure_ascii=False, separators=(",", ":"), sort_keys=True, allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def checksum_ok(record: dict[str, Any]) -> bool:
    """Whether `record` carries a "checksum" that matches it (`record_checksum`)."""
    return isinstance(record.get("checksum"), str) and record["checksum"] == record_checksum(record)


def default_log_path(pool_path: str | Path) -> Path:
    """``x/NAME.jsonl`` -> ``x/NAME.log.jsonl`` (any other name gets ``.log.jsonl`` appended)."""
    pool_path = Path(pool_path)
    stem = pool_path.name.removesuffix(".jsonl")
    return pool_path.with_name(stem + ".log.jsonl")


def lock_path(path: str | Path) -> Path:
    """``x/NAME.jsonl`` -> ``x/NAME.jsonl.lock``: the file a writer locks while it writes."""
    path = Path(path)
    return path.with_name(path.name + ".lock")


class FileLock:
    """An exclusive lock on `lock_path(path)` (``flock``, non-blocking) held until `release`.

    The lock file holds the holder's pid. A second writer gets a one-line `UserError` naming the
    file and that pid at once, never a wait. The kernel drops the lock when the holder exits,
    however it exits, so a leftover lock file never blocks anyone; it is left in place
    (removing it would let two writers lock two different files).
    """

    def __init__(self, path: str | Path, what: str = "pool"):
        self.path = Path(path)
        self.lock_file = lock_path(self.path)
        self._fd: int | None = None
        try:
            import fcntl
        except ImportError:  # not POSIX: no locking
            return
        self.lock_file.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.lock_file, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 32).decode("ascii", "replace").strip()
            os.close(fd)
            pid = holder if holder.isdigit() else "unknown"
            raise UserError(
                f"{self.path}: another writer (pid {pid}) is writing this {what}; "
                f"wait for it to finish or write to another {what}"
            ) from None
        except OSError as exc:
            os.close(fd)
            raise UserError(f"{self.path}: cannot lock {self.lock_file} ({exc.strerror or exc})") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the lock
            self._fd = None


def _repair_torn_tail(path: Path) -> bool:
    """Cut a last line that has no newline (a write interrupted by a kill). True if cut."""
    if not path.exists() or path.stat().st_size == 0:
        return False
    with path.open("rb+") as handle:
        handle.seek(-1, os.SEEK_END)
        if handle.read(1) == b"\n":
            return False
        handle.seek(0)
        keep = handle.read().rfind(b"\n") + 1
        handle.truncate(keep)
    return True


def iter_records(path: str | Path) -> Iterator[dict[str, Any]]:
    """The records of a pool or log file, in order.

    Each line is read with `vsfl.game.jsonfile` (UTF-8, bounded nesting, finite numbers). A torn
    last line (no newline: the writer was killed) is skipped; any other line that is not a JSON
    object raises a one-line `UserError` naming the file and line.
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such pool file")
    with path.open("rb") as handle:
        for number, raw in enumerate(handle, start=1):
            torn = not raw.endswith(b"\n")
            where = f"{path}:{number}"
            try:
                line = jsonfile.decode(raw, where)
                if not line.strip():
                    continue
                record = jsonfile.parse(line, where)
            except jsonfile.JsonInputError as exc:
                if torn:
                    return  # torn tail
                if exc.field == "json":
                    raise UserError(f"{where}: not a JSON record ({exc.problem})") from None
                raise
            if not isinstance(record, dict):
                raise UserError(f"{where}: not a JSON object")
            yield record


def read_records(path: str | Path) -> list[dict[str, Any]]:
    """`iter_records` as a list."""
    return list(iter_records(path))


def load_pool(path: str | Path) -> list[Level]:
    """The accepted, distinct levels of a pool (or log) file, in the order they were accepted.

    Raises `UserError` for a missing file, a malformed line or an accepted record whose level
    does not read or validate.
    """
    return [level for level, _ in load_pool_records(path)]


def load_pool_records(path: str | Path) -> list[tuple[Level, dict[str, Any]]]:
    """`load_pool` with each level's record (the first accepted record of each distinct level)."""
    out: list[tuple[Level, dict[str, Any]]] = []
    seen: set[str] = set()
    for number, record in enumerate(iter_records(path), start=1):
        if record.get("status") != "accepted":
            continue
        try:
            level = Level.from_dict(record["level"]).check()
        except (KeyError, TypeError, LevelFormatError, ValueError) as exc:
            raise UserError(f"{path}: record {number} (accepted) has no valid level: {exc}") from None
        digest = level.stable_hash()
        if digest in seen:
            continue
        seen.add(digest)
        out.append((level, record))
    return out


@dataclasses.dataclass
class PoolStats:
    """Counts over a log: attempts, accepted, rejections by reason, tokens and cost."""

    attempts: int = 0
    accepted: int = 0
    rejected: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cost_usd: float = 0.0
    cost_unknown: int = 0
    latency_s: float = 0.0

    def add(self, record: dict[str, Any]) -> None:
        self.attempts += 1
        if record.get("status") == "accepted":
            self.accepted += 1
        else:
            self.rejected[record.get("reason") or "unknown"] += 1
        self.prompt_tokens += int(record.get("prompt_tokens") or 0)
        self.completion_tokens += int(record.get("completion_tokens") or 0)
        cost = record.get("cost_usd")
        if cost is None and record.get("generator") == "vlm":
            self.cost_unknown += 1
        else:
            self.cost_usd += float(cost or 0.0)
        self.latency_s += float(record.get("latency_s") or 0.0)


class PoolWriter:
    """Appends records to a pool and its log (see the module docstring).

    On opening it locks the pool and the log (`FileLock`: a second writer of either, in any
    process, is refused with a one-line `UserError` naming the file and the first writer's pid),
    repairs torn tails, reads what is there (attempt indices done, accepted hashes, stats) and
    copies to the pool any accepted log record missing from it. The locks are held until `close`.
    durable: fsync after every record (crash-safe against power loss, not only kills).
    checksum: every record written carries its `record_checksum`.
    Not thread-safe: call `add` from one thread.
    """

    def __init__(self, pool_path: str | Path, log_path: str | Path | None = None, *, durable: bool = True,
                 checksum: bool = False):
        self.pool_path = Path(pool_path)
        self.log_path = Path(log_path) if log_path is not None else default_log_path(self.pool_path)
        if self.pool_path.resolve() == self.log_path.resolve():
            raise UserError(f"{self.pool_path}: the pool and its log must be different files")
        for what, path in (("pool", self.pool_path), ("log", self.log_path)):
            if path.exists() and not path.is_file():
                kind = "a folder" if path.is_dir() else "a special file"
                hint = " (give -o a file such as NAME.jsonl)" if what == "pool" else " (give --log a file)"
                raise UserError(f"{path}: is {kind}, not a {what} file{hint}")
        self.durable = durable
        self.checksum = checksum
        self._locks: list[FileLock] = []
        try:
            self._locks.append(FileLock(self.pool_path, "pool"))
            self._locks.append(FileLock(self.log_path, "log"))
            self._open()
        except BaseException:
            self.close()
            raise

    def _open(self) -> None:
        for path in (self.pool_path, self.log_path):
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise UserError(f"{path}: cannot create its folder {path.parent} ({exc.strerror or exc})") from None
            _repair_torn_tail(path)
        self.stats = PoolStats()
        self.done_attempts: set[int] = set()
        self.first_record: dict[str, Any] | None = None
        accepted_in_log: dict[str, dict[str, Any]] = {}
        if self.log_path.exists():
            for record in iter_records(self.log_path):
                if self.first_record is None:
                    self.first_record = record
                self.stats.add(record)
                if isinstance(record.get("attempt"), int):
                    self.done_attempts.add(record["attempt"])
                if record.get("status") == "accepted" and record.get("level_hash"):
                    accepted_in_log.setdefault(record["level_hash"], record)
        self.accepted_hashes: dict[str, int | None] = {}
        if self.pool_path.exists():
            for record in iter_records(self.pool_path):
                if record.get("status") == "accepted" and record.get("level_hash"):
                    self.accepted_hashes.setdefault(record["level_hash"], record.get("attempt"))
                    if self.first_record is None:
                        self.first_record = record
        self._log = self.log_path.open("a", encoding="utf-8")
        self._pool = self.pool_path.open("a", encoding="utf-8")
        self.recovered = 0
        for digest, record in accepted_in_log.items():
            if digest not in self.accepted_hashes:
                self._append(self._pool, record)
                self.accepted_hashes[digest] = record.get("attempt")
                self.recovered += 1

    @property
    def accepted(self) -> int:
        """Distinct accepted levels in the pool."""
        return len(self.accepted_hashes)

    @property
    def next_attempt(self) -> int:
        """One past the highest attempt index in the log (0 for a new pool)."""
        return max(self.done_attempts) + 1 if self.done_attempts else 0

    def _append(self, handle: Any, record: dict[str, Any]) -> None:
        text = json.dumps(_finite(record), ensure_ascii=False, separators=(",", ":"), allow_nan=False)
        handle.write(text + "\n")
        handle.flush()
        if self.durable:
            os.fsync(handle.fileno())

    def add(self, record: dict[str, Any]) -> dict[str, Any]:
        """Write one attempt's record; return it as written.

        An accepted record whose ``level_hash`` is already in the pool is turned into a
        rejection with reason ``duplicate`` before it is written.
        """
        record = dict(record)
        record.pop("checksum", None)
        record.setdefault("version", RECORD_VERSION)
        digest = record.get("level_hash")
        if record.get("status") == "accepted":
            if not digest:
                raise ValueError("an accepted record needs its level_hash")
            if digest in self.accepted_hashes:
                first = self.accepted_hashes[digest]
                record.update(
                    status="rejected",
                    reason="duplicate",
                    detail=f"same scene as attempt {first}" if first is not None else "same scene as an earlier level",
                )
        if self.checksum:
            record["checksum"] = record_checksum(record)
        self._append(self._log, record)
        if record.get("status") == "accepted":
            self._append(self._pool, record)
            self.accepted_hashes[digest] = record.get("attempt")
        if isinstance(record.get("attempt"), int):
            self.done_attempts.add(record["attempt"])
        self.stats.add(record)
        return record

    def close(self) -> None:
        for handle in (getattr(self, "_log", None), getattr(self, "_pool", None)):
            if handle is not None and not handle.closed:
                handle.close()
        self._release()

    def _release(self) -> None:
        while self._locks:
            self._locks.pop().release()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
