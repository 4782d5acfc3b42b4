"""The files of online re-grounding in a run folder, and their settings: what the trainer
(`vsfl.experiments.online`) and the generator worker (`vsfl.experiments.online_worker`) exchange.

| file | written by | what |
|---|---|---|
| `online/examples.json` | trainer, atomically (temporary file renamed over) after every chunk | the policy iteration, V-SFL's alpha, the pool's free capacity and the current policy's most learnable levels with their success rates |
| `online/levels.jsonl` | worker, append-only | the accepted levels: one pool record each (`vsfl.generators.vlm.pool`), with its `checksum`, the iteration whose examples prompted it (`examples_iteration`) and its random-policy success |
| `online/attempts.jsonl` | worker, append-only | every attempt, accepted or rejected with its reason |
| `online/worker.log` | worker | one line per problem (a dead server, a garbled reply), and its start and stop lines |
| `online_pool.jsonl` | trainer, before each checkpoint | one line per level it added to the pool: the iteration it was added after, its pool index, hash, entry of levels.jsonl and provenance |

Every record of levels.jsonl is one `write` of a whole line, fsync'ed, carrying the checksum of
its content; `AcceptedLevels` reads only whole lines (ending in a newline) whose checksum matches,
and each distinct level (`Level.stable_hash`) once, in the order of the file, so the entries it
gives are a function of the file's content alone: a line torn by a kill is never taken, and
neither is a second copy of a level.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

from vsfl.errors import UserError
from vsfl.game import jsonfile
from vsfl.game.level import Level, LevelFormatError
from vsfl.generators.vlm.pool import checksum_ok

ONLINE_DIR = "online"
EXAMPLES_FILE = f"{ONLINE_DIR}/examples.json"
LEVELS_FILE = f"{ONLINE_DIR}/levels.jsonl"
ATTEMPTS_FILE = f"{ONLINE_DIR}/attempts.jsonl"
WORKER_LOG = f"{ONLINE_DIR}/worker.log"
ADDED_FILE = "online_pool.jsonl"
BASE_URL_ENV = "VSFL_ONLINE_BASE_URL"
"""The environment variable that hands the worker the model server's URL (which may hold
credentials, so it is on no command line and in no file)."""

EMBEDDED = {"max_tokens": 400, "max_text_chars": 60, "radius_range": (5, 60), "min_blocks": 4, "examples": 2}
"""Request settings for the embedded model: those of `vsfl generate`'s embedded defaults, and
two examples (its server's context is 2048 tokens: the prompt with four 11-block examples and
a 400-token reply come close to it)."""


@dataclasses.dataclass(frozen=True)
class OnlineSettings:
    """How a run re-grounds its pool (run.json's "online").

    base_url: the model server as records show it (`redact_url`; None: the embedded model);
    model, api_key_env, structured: as `vsfl generate` takes them; variant: an online prompt
    variant (`online-think`, `online`); examples: learnable levels shown per prompt; rollouts,
    band: a level is accepted when the uniform random policy's success over `rollouts` episodes
    lies in [band[0], band[1]]; capacity: the most levels the pool can hold (initial ones
    included); seed: the attempts' seeds (`attempt_seed`) and the random policy's; temperature,
    max_tokens, max_text_chars, radius_range, min_blocks: the request (schema bounds only with
    structured replies)."""

    base_url: str | None
    model: str | None
    capacity: int
    api_key_env: str | None = "OPENAI_API_KEY"
    structured: str = "auto"
    variant: str = "online-think"
    examples: int = 4
    rollouts: int = 100
    band: tuple[float, float] = (0.02, 0.98)
    seed: int = 0
    temperature: float = 1.0
    max_tokens: int | None = None
    max_text_chars: int | None = None
    radius_range: tuple[int, int] = (1, 300)
    min_blocks: int = 1

    def __post_init__(self):
        low, high = self.band
        if not 0.0 <= low <= high <= 1.0:
            raise UserError(f"the online acceptance band must satisfy 0 <= low <= high <= 1, got {list(self.band)}")
        if self.examples < 1 or self.rollouts < 1:
            raise UserError("online re-grounding needs at least one example and one rollout per level")

    @classmethod
    def for_model(cls, base_url_label: str | None, model: str | None, capacity: int, **changes: Any) -> OnlineSettings:
        """The settings for a remote model, or (`base_url_label` None) the embedded one with its
        request defaults (`EMBEDDED`)."""
        defaults = dict(EMBEDDED) if base_url_label is None else {}
        return cls(base_url=base_url_label, model=model, capacity=capacity, **{**defaults, **changes})

    def to_json(self) -> dict:
        data = dataclasses.asdict(self)
        data["band"], data["radius_range"] = list(self.band), list(self.radius_range)
        return data

    @classmethod
    def from_json(cls, data: dict) -> OnlineSettings:
        known = {f.name for f in dataclasses.fields(cls)}
        values = {k: v for k, v in data.items() if k in known}
        for key in ("band", "radius_range"):
            if key in values:
                values[key] = tuple(values[key])
        return cls(**values)


def write_examples(path: str | Path, record: dict) -> None:
    """Write the examples file atomically: a temporary file, fsync'ed, renamed over `path`, so a
    reader sees the old content or the new, never a part."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.tmp")
    with temporary.open("w", encoding="utf-8") as handle:
        handle.write(json.dumps(record) + "\n")
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(temporary, path)


def read_examples(path: str | Path) -> dict | None:
    """The examples record at `path`, or None when there is none yet (or it does not read)."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) and isinstance(data.get("examples"), list) else None


@dataclasses.dataclass(frozen=True)
class AcceptedLevel:
    """One entry of levels.jsonl: its position among the entries, level, hash and record."""

    entry: int
    level: Level
    level_hash: str
    record: dict


class AcceptedLevels:
    """Reads levels.jsonl as it grows (see the module docstring): `poll()` returns the entries
    added since the last call. Only whole lines whose checksum matches count, each distinct
    level once; a damaged whole line is skipped and counted in `damaged` (a line cut short by a
    kill has no newline and is left for the next poll, or for the worker to cut off)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.offset = 0
        self.entries: list[AcceptedLevel] = []
        self.hashes: set[str] = set()
        self.damaged = 0

    def poll(self) -> list[AcceptedLevel]:
        try:
            with self.path.open("rb") as handle:
                handle.seek(self.offset)
                data = handle.read()
        except FileNotFoundError:
            return []
        end = data.rfind(b"\n") + 1
        new: list[AcceptedLevel] = []
        for raw in data[:end].splitlines():
            entry = self._entry(raw)
            if entry is None:
                continue
            level, digest, record = entry
            if digest in self.hashes:
                continue
            self.hashes.add(digest)
            item = AcceptedLevel(entry=len(self.entries), level=level, level_hash=digest, record=record)
            self.entries.append(item)
            new.append(item)
        self.offset += end
        return new

    def _entry(self, raw: bytes) -> tuple[Level, str, dict] | None:
        if not raw.strip():
            return None
        try:
            record = jsonfile.parse(jsonfile.decode(raw, str(self.path)), str(self.path))
        except jsonfile.JsonInputError:
            self.damaged += 1
            return None
        if not isinstance(record, dict) or not checksum_ok(record):
            self.damaged += 1
            return None
        if record.get("status") != "accepted":
            return None
        try:
            level = Level.from_dict(record["level"]).check()
        except (KeyError, TypeError, ValueError, LevelFormatError):
            self.damaged += 1
            return None
        return level, level.stable_hash(), record
