"""Named sets of levels in the padded JAX form: the test suites, any folder or pool used as a
test set, the training pool of the V- methods and the fine-tuning levels.

A `LevelSet` is a name, one name per level and the stacked `LevelArrays`. Levels the fast
backend refuses (more than one ball, dynamic blocks, joints, springs) are left out, each with a
note saying why; so is a suite whose file is absent (the VLM suites until the VLM pipeline has
made them). Notes are one line each, meant for the console and the run's files.

Level specs (`load_level_set`):

* a suite name (`vsfl.generators.list_suites`): its levels with their suite names;
* a folder: every ``*.json`` in it, named by file stem (``stem-<i>`` when a file holds a list);
* a pool ``*.jsonl`` (its accepted, distinct levels, named ``<pool>-<index>``), a suite file or
  a ``*.json`` list of levels (`vsfl.grounding.pools`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from importlib import resources
from pathlib import Path

from vsfl.errors import UserError
from vsfl.game import jsonfile
from vsfl.game.level import Level
from vsfl.game.level_arrays import LevelArrays, UnsupportedLevel, from_level, stack

DEFAULT_POOL = "default"
"""The name of the shipped training pool (`vsfl/data/pools/default.jsonl`)."""


@dataclasses.dataclass
class LevelSet:
    """name: the set's name (a suite name, a folder or file stem). names: one per level.
    levels: the Level objects. arrays: `LevelArrays` with leading axis len(names). notes: one
    line per level (or whole set) left out."""

    name: str
    names: list[str]
    levels: list[Level]
    arrays: LevelArrays
    notes: list[str]

    @property
    def size(self) -> int:
        return len(self.names)

    def content_hash(self) -> str:
        """sha256 (16 hex digits) of the levels' `stable_hash`es in order: which levels, not how
        the file was written (`content_hash`)."""
        return content_hash(self.levels)


def content_hash(levels: list[Level]) -> str:
    """sha256 (16 hex digits) of the levels' `stable_hash`es in order."""
    digest = hashlib.sha256("\n".join(level.stable_hash() for level in levels).encode())
    return digest.hexdigest()[:16]


def default_pool_path() -> Path:
    """The shipped default pool file."""
    return Path(str(resources.files("vsfl").joinpath(f"data/pools/{DEFAULT_POOL}.jsonl")))


def level_set(name: str, named_levels: list[tuple[str, Level]], notes: list[str] | None = None) -> LevelSet:
    """A `LevelSet` of the levels the fast backend runs; the others become notes. Raises
    `UserError` when none is left."""
    notes = list(notes or [])
    kept_names, kept, arrays = [], [], []
    for level_name, level in named_levels:
        try:
            arrays.append(from_level(level))
        except UnsupportedLevel as exc:
            notes.append(f"{name}: level {level_name} skipped: {exc}")
            continue
        kept_names.append(level_name)
        kept.append(level)
    if not kept:
        raise UserError(f"{name}: no level the jax backend can run" + (f" ({notes[-1]})" if notes else ""))
    return LevelSet(name=name, names=kept_names, levels=kept, arrays=stack(arrays), notes=notes)


def _folder_levels(path: Path) -> list[tuple[str, Level]]:
    from vsfl.grounding.pools import load_levels

    files = sorted(path.glob("*.json"))
    if not files:
        raise UserError(f"{path}: folder holds no *.json level files")
    named = []
    for file in files:
        levels = load_levels(str(file)).levels
        if len(levels) == 1:
            named.append((file.stem, levels[0]))
        else:
            named.extend((f"{file.stem}-{i}", level) for i, level in enumerate(levels))
    return named


def load_level_set(spec: str) -> LevelSet:
    """The level set named by `spec` (see the module docstring). Raises `UserError` (one line)
    for a missing file, folder or suite, an invalid level, or no runnable level."""
    from vsfl.generators.suites import KNOWN_SUITES, load_suite, suites_dir

    path = Path(spec)
    if path.is_dir():
        return level_set(path.name or str(path), _folder_levels(path))
    if path.is_file():
        from vsfl.grounding.pools import load_levels

        if path.suffix == ".json":
            try:
                data = jsonfile.read_json(path)
            except UserError:
                data = None  # load_levels below reads it again and names the problem
            if isinstance(data, dict) and data.get("format", "").startswith("vsfl-suite") and data.get("suite"):
                named = load_suite(str(path))
                return level_set(str(data["suite"]), named)
        pool = load_levels(str(path))
        stem = path.name.removesuffix(".jsonl").removesuffix(".json")
        return level_set(stem, [(f"{stem}-{i:04d}", level) for i, level in enumerate(pool.levels)])
    if spec in KNOWN_SUITES or (not spec.endswith(".headroom") and (suites_dir() / f"{spec}.json").is_file()):
        return level_set(spec, load_suite(spec))
    if spec == DEFAULT_POOL:
        return load_level_set(str(default_pool_path()))
    raise UserError(f"{spec}: no such level folder, pool file or suite")


def suite_sets(names: list[str] | None = None) -> tuple[list[LevelSet], list[str]]:
    """The test suites `names` (None: every known suite, in the order of `list_suites`) as level
    sets, and notes for those left out. An absent suite is a note when `names` is None and an
    error when it was asked for by name."""
    from vsfl.generators.suites import list_suites

    infos = {info.name: info for info in list_suites()}
    wanted = list(infos) if names is None else names
    sets, notes = [], []
    for name in wanted:
        info = infos.get(name)
        if info is not None and not info.present:
            if names is not None:
                raise UserError(f"suite {name} is not present ({info.path} is missing); it is made by {info.made_by}")
            notes.append(f"suite {name} skipped: not present (made by {info.made_by})")
            continue
        if info is None:
            raise UserError(f"unknown suite {name!r}; known: {', '.join(infos)}")
        one = load_level_set(name)
        sets.append(one)
        notes.extend(one.notes)
    return sets, notes


def evaluation_sets(suites: list[str] | None = None, levels: list[str] | None = None) -> tuple[list[LevelSet], list[str]]:
    """The evaluation sets of a run or of `vsfl eval`: the named suites (None: all present ones;
    [] none) and the level specs in `levels`. Raises `UserError` when the result is empty or two
    sets share a name."""
    sets, notes = suite_sets(suites) if suites is None or suites else ([], [])
    for spec in levels or []:
        one = load_level_set(spec)
        sets.append(one)
        notes.extend(one.notes)
    if not sets:
        raise UserError("no test levels: give a present suite or --levels PATH")
    names = [s.name for s in sets]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise UserError(f"two test sets are both named {duplicates[0]!r}")
    return sets, notes


def merge_sets(sets: list[LevelSet], name: str) -> LevelSet:
    """One set holding every level of `sets`, level names prefixed by their set's name."""
    named = [(f"{s.name}/{n}", level) for s in sets for n, level in zip(s.names, s.levels)]
    return level_set(name, named, [note for s in sets for note in s.notes])


def write_levels(path: Path, level_set_: LevelSet) -> None:
    """Snapshot a set into a JSON file readable by `load_level_set` ({"levels": [{"name",
    "level"}]}), so that a run keeps the exact levels it used (a pool file may grow)."""
    entries = [{"name": n, "level": level.to_dict()} for n, level in zip(level_set_.names, level_set_.levels)]
    path = Path(path)
    temporary = path.with_name(f".{path.name}.tmp")  # renamed over: a kill leaves no cut snapshot
    temporary.write_text(json.dumps({"name": level_set_.name, "levels": entries}) + "\n")
    os.replace(temporary, path)


def read_levels(path: Path) -> LevelSet:
    """The set written by `write_levels`."""
    data = jsonfile.read_json(path)
    try:
        named = [(entry["name"], Level.from_dict(entry["level"]).check()) for entry in data["levels"]]
    except (KeyError, TypeError, ValueError) as exc:
        raise UserError(f"{path}: not a level snapshot ({type(exc).__name__}: {exc})") from None
    return level_set(str(data.get("name", Path(path).stem)), named)
