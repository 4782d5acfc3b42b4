"""Level collections as `vsfl view` shows them: a pool, a suite, a file of levels, a run's pool
snapshot, the levels its curriculum's buffer held or those online re-grounding added to its
pool, each level with what is known about it.

Per level (`Collection.rows`): name, hash, block and eliminable-block counts, where it came from
(generator, model, prompt variant, attempt and seed: a pool record's fields, or a suite's
``made_by``), and three measured figures, each None where nothing measured it:

* ``random_success`` -- the uniform random policy's success rate: the collection's own
  headroom file's entry (a suite's ``<suite>.headroom.json``, ``NAME.headroom.json`` beside a
  pool file: what ``vsfl headroom`` printed for it), else the entries of levels of the same
  `Level.stable_hash` in the other headroom files (every suite's), their successes pooled over
  their rollouts when several files measured the level (each draws its own episodes); else a
  ``vsfl ground`` output's ``<pool>.levels.json`` given with ``--ground DIR``;
* ``solvable`` -- "yes" when a headroom entry says so (with its solving plan), else "no" when
  one says so, else "unknown"; None when no headroom file holds the level;
* ``vlm_score`` -- the VLM evaluator's 1-100 score (``vsfl score``: ``NAME.scores.jsonl``
  beside the pool file).

A pool's attempt log (``NAME.log.jsonl`` beside ``NAME.jsonl``) gives `Collection.log_rows`:
every attempt, accepted or rejected, with the rejection reason and detail.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from vsfl.errors import UserError
from vsfl.game import jsonfile
from vsfl.game.level import InvalidLevel, Level, LevelFormatError

SOURCE_FIELDS = ("generator", "model", "variant", "attempt", "seed", "description", "think", "created_at")
"""Fields of a pool record shown for its level (`vsfl.generators.vlm.pool.RECORD_FIELDS`)."""
LOG_FIELDS = ("attempt", "status", "reason", "detail", "generator", "model", "variant", "seed", "level_hash",
              "finish_reason", "prompt_tokens", "completion_tokens", "latency_s", "created_at")
"""Fields of an attempt-log record in `Collection.log_rows`."""


@dataclasses.dataclass
class Measures:
    """Per-level figures found for levels by hash (module docstring)."""

    headroom: dict[str, list[dict]] = dataclasses.field(default_factory=dict)
    """level hash -> its headroom entries (random_success(es), random_rollouts, solvable, plan, ...)."""
    ground: dict[str, float] = dataclasses.field(default_factory=dict)
    """level hash -> random-policy success rate from a `vsfl ground` output."""
    scores: dict[str, int] = dataclasses.field(default_factory=dict)
    """level hash -> VLM score."""
    sources: list[str] = dataclasses.field(default_factory=list)
    """The files read, for the page to say where the figures come from."""
    own: dict[str, dict] = dataclasses.field(default_factory=dict)
    """level hash -> the entry of the collection's own headroom file (taken before the others)."""

    def with_own_headroom(self, path: Path) -> Measures:
        """A copy whose own headroom file is `path` (unchanged when it is not one)."""
        from vsfl.experiments import headroom

        data = headroom.read(path) if path.is_file() else None
        own = {} if data is None else {str(e["hash"]): dict(e) for e in data["levels"]
                                       if isinstance(e, Mapping) and e.get("hash")}
        return dataclasses.replace(self, own=own, sources=self.sources + ([str(path)] if own else []))

    def add_headroom_file(self, path: Path) -> None:
        from vsfl.experiments import headroom

        data = headroom.read(path)
        if data is None:
            return
        for entry in data["levels"]:
            if isinstance(entry, Mapping) and entry.get("hash"):
                self.headroom.setdefault(str(entry["hash"]), []).append(dict(entry))
        self.sources.append(str(path))

    def add_ground_folder(self, folder: Path) -> None:
        """Every ``*.levels.json`` of a `vsfl ground` output folder. Raises `UserError` when it
        holds none."""
        files = sorted(folder.glob("*.levels.json")) if folder.is_dir() else []
        if not files:
            raise UserError(f"--ground {folder}: not a `vsfl ground` output folder (no *.levels.json in it)")
        for path in files:
            data = jsonfile.read_json(path)
            entries = data.get("levels") if isinstance(data, Mapping) else None
            if not isinstance(entries, list):
                raise UserError(f"--ground {path}: not a `vsfl ground` levels file (no 'levels' list)")
            for entry in entries:
                if isinstance(entry, Mapping) and entry.get("hash") and entry.get("success_rate") is not None:
                    self.ground.setdefault(str(entry["hash"]), float(entry["success_rate"]))
            self.sources.append(str(path))

    def add_scores_file(self, path: Path) -> None:
        from vsfl.generators.vlm.evaluate import read_scores

        for digest, score in read_scores(path).items():
            self.scores.setdefault(digest, score)
        self.sources.append(str(path))

    def of(self, digest: str) -> dict[str, Any]:
        entries = [self.own[digest]] if digest in self.own else self.headroom.get(digest) or []
        random_success, solvable, plan = self.ground.get(digest), None, None
        if entries:
            counted = [e for e in entries if e.get("random_successes") is not None and e.get("random_rollouts")]
            if counted:
                random_success = sum(e["random_successes"] for e in counted) / sum(e["random_rollouts"] for e in counted)
            elif entries[0].get("random_success") is not None:
                random_success = float(entries[0]["random_success"])
            verdicts = [e.get("solvable") for e in entries]
            solvable = "yes" if "yes" in verdicts else "no" if "no" in verdicts else "unknown"
            plan = next((e["plan"] for e in entries if e.get("solvable") == "yes" and e.get("plan") is not None), None)
        return {"random_success": None if random_success is None else float(random_success), "solvable": solvable,
                "plan": plan, "vlm_score": self.scores.get(digest)}


def suite_measures(extra_ground: Iterable[Path] = ()) -> Measures:
    """Measures from every headroom file beside the shipped suites and the given `vsfl ground`
    folders."""
    from vsfl.experiments.headroom import SUFFIX
    from vsfl.generators.suites import suites_dir

    measures = Measures()
    for path in sorted(suites_dir().glob(f"*{SUFFIX}")):
        measures.add_headroom_file(path)
    for folder in extra_ground:
        measures.add_ground_folder(Path(folder))
    return measures


@dataclasses.dataclass
class Collection:
    """A list of levels with what is known of each. `kind`: pool, suite, levels (a file of
    levels), run-pool (a run's pool snapshot), buffer (the levels a run's buffer held) or
    online (the levels online re-grounding added to a run's pool).
    `info[i]`: level i's source fields; `meta`: the collection's own description fields."""

    id: str
    kind: str
    name: str
    path: str | None
    names: list[str]
    levels: list[Level]
    info: list[dict[str, Any]]
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)
    log_path: Path | None = None
    notes: list[str] = dataclasses.field(default_factory=list)
    measures: Measures = dataclasses.field(default_factory=Measures)
    pictures: dict[tuple[int, int], bytes] = dataclasses.field(default_factory=dict, repr=False)
    """PNG pictures drawn so far, by (level index, size)."""
    _hashes: list[str] | None = None

    @property
    def size(self) -> int:
        return len(self.levels)

    @property
    def hashes(self) -> list[str]:
        if self._hashes is None:
            self._hashes = [level.stable_hash() for level in self.levels]
        return self._hashes

    def level(self, index: int) -> Level:
        if not 0 <= index < self.size:
            raise UserError(f"{self.name}: no level {index} (it holds levels 0..{self.size - 1})")
        return self.levels[index]

    def row(self, index: int) -> dict[str, Any]:
        level, digest = self.levels[index], self.hashes[index]
        return {"index": index, "name": self.names[index], "hash": digest, "blocks": level.num_blocks,
                "eliminable": len(level.eliminable_blocks), **self.info[index], **self.measures.of(digest)}

    def rows(self) -> list[dict[str, Any]]:
        return [self.row(i) for i in range(self.size)]

    def summary(self) -> dict[str, Any]:
        rows = self.rows()

        def share(values):
            values = [v for v in values if v is not None]
            return None if not values else sum(values) / len(values)

        known = [r for r in rows if r["solvable"] is not None]
        return {"id": self.id, "kind": self.kind, "name": self.name, "path": self.path, "levels": self.size,
                "meta": self.meta, "notes": self.notes, "has_log": self.log_path is not None,
                "measured_from": self.measures.sources,
                "random_success_mean": share([r["random_success"] for r in rows]),
                "random_success_known": sum(r["random_success"] is not None for r in rows),
                "solvable_yes": sum(r["solvable"] == "yes" for r in known), "solvable_known": len(known),
                "vlm_score_mean": share([r["vlm_score"] for r in rows]),
                "vlm_score_known": sum(r["vlm_score"] is not None for r in rows)}

    def log_rows(self) -> list[dict[str, Any]]:
        """Every attempt of the pool's log (empty without one)."""
        if self.log_path is None:
            return []
        from vsfl.generators.vlm.pool import iter_records

        return [{k: record.get(k) for k in LOG_FIELDS} for record in iter_records(self.log_path)]


def _suite_source(meta: Mapping[str, Any]) -> dict[str, Any]:
    made_by = meta.get("made_by") if isinstance(meta.get("made_by"), Mapping) else {}
    return {"generator": made_by.get("generator"), "model": made_by.get("model"), "variant": made_by.get("variant")}


def pool_collection(cid: str, path: Path, measures: Measures) -> Collection:
    """A pool file (``NAME.jsonl``, or its log ``NAME.log.jsonl``: the pool beside it is read)."""
    from vsfl.experiments.headroom import SUFFIX
    from vsfl.generators.vlm.evaluate import default_scores_path
    from vsfl.generators.vlm.pool import default_log_path, load_pool_records

    if path.name.endswith(".log.jsonl"):
        log = path
        pool_path = path.with_name(path.name.removesuffix(".log.jsonl") + ".jsonl")
        if not pool_path.is_file():
            pool_path = path  # a log alone: its accepted records are the pool
    else:
        pool_path, log = path, default_log_path(path)
    records = load_pool_records(pool_path)
    if not records:
        raise UserError(f"{pool_path}: the pool holds no accepted level")
    stem = pool_path.name.removesuffix(".jsonl").removesuffix(".log")
    own = measures.with_own_headroom(pool_path.parent / f"{stem}{SUFFIX}")
    own.scores = dict(measures.scores)
    scores = default_scores_path(pool_path)
    if scores.is_file():
        own.add_scores_file(scores)
    info = [{k: record.get(k) for k in SOURCE_FIELDS} for _, record in records]
    first = records[0][1]
    meta = {k: first.get(k) for k in ("generator", "model", "variant", "temperature", "structured", "example_name")}
    return Collection(id=cid, kind="pool", name=stem, path=str(pool_path), names=[f"{stem}-{i:04d}" for i in
                                                                                  range(len(records))],
                      levels=[level for level, _ in records], info=info, meta=meta,
                      log_path=log if log.is_file() else None, measures=own)


def suite_collection(cid: str, spec: str, measures: Measures) -> Collection:
    """A suite, by name (`vsfl.generators.list_suites`) or as a ``vsfl-suite/1`` file."""
    from vsfl.experiments.headroom import headroom_path
    from vsfl.generators.suites import load_suite, read_suite, suite_path

    data = read_suite(spec)
    named = load_suite(spec)
    name = str(data.get("suite") or Path(spec).stem)
    meta = {"description": data.get("description"), **_suite_source(data)}
    source = _suite_source(data)
    entries = data["levels"]
    info = []
    for entry in entries:
        row = dict(source)
        for key in ("rationale", "pool_attempt"):
            if isinstance(entry, Mapping) and key in entry:
                row[key] = entry[key]
        if isinstance(entry, Mapping) and entry.get("plan") is not None:
            row["suite_plan"] = entry["plan"]
        info.append(row)
    path = spec if spec.endswith(".json") else str(suite_path(spec))
    own = headroom_path(name, Path(path).parent)
    return Collection(id=cid, kind="suite", name=name, path=path, names=[n for n, _ in named],
                      levels=[lv for _, lv in named], info=info, meta=meta, measures=measures.with_own_headroom(own))


def _named_levels(data: Any, path: Path) -> list[tuple[str, Level]]:
    if isinstance(data, Mapping) and isinstance(data.get("levels"), list):
        data = data["levels"]
    entries = data if isinstance(data, list) else [data]
    out = []
    for i, entry in enumerate(entries):
        config = entry["level"] if isinstance(entry, Mapping) and "level" in entry else entry
        name = entry.get("name") if isinstance(entry, Mapping) and isinstance(entry.get("name"), str) else None
        try:
            level = Level.from_dict(config).check()
        except (LevelFormatError, InvalidLevel) as exc:
            raise UserError(f"{path} entry {i}: {exc}") from None
        out.append((name or (path.stem if len(entries) == 1 else f"{path.stem}-{i}"), level))
    return out


def levels_collection(cid: str, path: Path, measures: Measures, kind: str = "levels",
                      name: str | None = None) -> Collection:
    """A ``*.json`` file of levels: one level, a list, or ``{"levels": [{"name", "level"}, ...]}``
    (a run's pool.json snapshot). Raises `UserError` when it holds no valid level."""
    data = jsonfile.read_json(path)
    named = _named_levels(data, path)
    if not named:
        raise UserError(f"{path}: holds no level")
    return Collection(id=cid, kind=kind, name=name or path.stem, path=str(path), names=[n for n, _ in named],
                      levels=[lv for _, lv in named], info=[{} for _ in named], measures=measures)


def buffer_collection(cid: str, run_name: str, path: Path, measures: Measures) -> Collection:
    """The levels a run's buffer held (``buffer_levels.jsonl``, `vsfl.experiments.buffer_log`)."""
    levels, names, info = [], [], []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        try:
            entry = json.loads(line)
            level = Level.from_dict(entry["level"]).check()
        except (json.JSONDecodeError, KeyError, TypeError, LevelFormatError, InvalidLevel) as exc:
            raise UserError(f"{path}:{number}: not a buffer level ({type(exc).__name__}: {exc})") from None
        levels.append(level)
        names.append(f"buffer-{entry.get('hash', number)}")
        info.append({"first_held_at": entry.get("iteration")})
    return Collection(id=cid, kind="buffer", name=f"{run_name}: levels its buffer held", path=str(path), names=names,
                      levels=levels, info=info, measures=measures)


ONLINE_FIELDS = ("pool_index", "added_after_iteration", "examples_iteration")
"""Fields of a level added online (`online_collection`) beside its source fields."""


def online_collection(cid: str, run_name: str, run_dir: Path, measures: Measures,
                      meta: Mapping[str, Any] | None = None) -> Collection | None:
    """The levels online re-grounding added to a run's pool (`vsfl.experiments.online_files`),
    in pool order: one per line of ``online_pool.jsonl`` (its pool index, the iteration after
    which the trainer added it, the iteration whose examples prompted it), the level being the
    entry of ``online/levels.jsonl`` with that line's hash. ``info[i]``: the record's source
    fields, `ONLINE_FIELDS`, ``example_hashes`` and ``example_success`` (the levels the prompt
    showed and their success rates). The worker's random-policy success (over its ``rollouts``
    episodes) is the level's ``random_success`` where no headroom file measured it. None when the
    run added no level. A torn or unreadable line is skipped; a line whose level levels.jsonl
    does not hold is left out and named in ``notes``; raises `UserError` (one line) when that
    leaves none."""
    from vsfl.experiments import online_files as F

    added_path = run_dir / F.ADDED_FILE
    if not added_path.is_file():
        return None
    lines = []
    for raw in added_path.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            line = json.loads(raw)
        except json.JSONDecodeError:
            continue
        if isinstance(line, Mapping) and isinstance(line.get("index"), int) and isinstance(line.get("level_hash"), str):
            lines.append(line)
    if not lines:
        return None
    reader = F.AcceptedLevels(run_dir / F.LEVELS_FILE)
    reader.poll()
    by_hash = {entry.level_hash: entry for entry in reader.entries}
    levels, names, info, notes, seen = [], [], [], [], set()
    rates: dict[str, float] = {}
    for line in lines:
        index, digest = line["index"], line["level_hash"]
        if index in seen:
            continue
        entry = by_hash.get(digest)
        if entry is None:
            notes.append(f"{F.ADDED_FILE}: pool level {index} (hash {digest}) is not in {F.LEVELS_FILE}; left out")
            continue
        seen.add(index)
        record = entry.record
        levels.append(entry.level)
        names.append(f"online-{index:04d}")
        info.append({**{k: record.get(k) for k in SOURCE_FIELDS}, "pool_index": index,
                     "added_after_iteration": line.get("iteration"),
                     "examples_iteration": line.get("examples_iteration", record.get("examples_iteration")),
                     "example_hashes": record.get("example_hashes"), "example_success": record.get("example_success")})
        if isinstance(record.get("random_success"), (int, float)):
            rates[digest] = float(record["random_success"])
    if not levels:
        raise UserError(f"{notes[0]}" + (f" (and {len(notes) - 1} more such lines)" if len(notes) > 1 else ""))
    own = dataclasses.replace(measures, ground={**rates, **measures.ground},
                              sources=measures.sources + [str(run_dir / F.LEVELS_FILE)])
    return Collection(id=cid, kind="online", name=f"{run_name}: levels added online", path=str(added_path),
                      names=names, levels=levels, info=info, meta=dict(meta or {}), notes=notes, measures=own)


def is_suite_file(path: Path) -> bool:
    """Whether `path` is a ``vsfl-suite/1`` file."""
    from vsfl.generators.suites import SUITE_FORMAT

    try:
        data = json.loads(path.read_text(encoding="utf-8-sig"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return isinstance(data, Mapping) and data.get("format") == SUITE_FORMAT
