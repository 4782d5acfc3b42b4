"""Named sets of levels in the padded JAX form: the test suites, any folder or pool used as a
test set, the training pool of the V- methods and the fine-tuning levels.

A `LevelSet` is a name, one name per level and the stacked `LevelArrays`. Levels the fast
backend refuses (more than one ball, dynamic blocks, joints, springs) are left out, each with a
note saying why; so is a suite whose file is absent (the VLM suites until the VLM pipeline has
made them). Notes are one line each, meant for the console and the run's files.

A suite whose file asks for it (``"pymunk_fallback": true``: iphyre), loaded as an evaluation
set (`load_level_set(..., allow_pymunk=True)`, which `suite_sets` and `evaluation_sets` do),
keeps the refused levels instead: they stay in `names` / `levels` (and in the content hash),
their positions are in `LevelSet.pymunk`, and the evaluator plays them on the pymunk reference
(`vsfl.experiments.pymunk_eval`); `arrays` holds the other levels. Loaded as a training or
fine-tuning set it is like any other (the refused levels are notes). Such a suite is on
request: `suite_sets(None)` ("every present suite") leaves it out, naming it loads it. Suites whose
entries carry a "split" keep it per level (`LevelSet.splits`).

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
    arrays: LevelArrays | None
    notes: list[str]
    pymunk: list[int] = dataclasses.field(default_factory=list)
    """Positions (in names / levels) of the levels played on the pymunk reference; `arrays` holds
    the others, in order (None when there are none). Empty unless loaded with `pymunk_fallback`."""
    splits: list[str] | None = None
    """The split of each level (a suite whose entries carry one), else None."""

    @property
    def size(self) -> int:
        return len(self.names)

    @property
    def fast(self) -> list[int]:
        """Positions of the levels the batched simulator plays (those in `arrays`)."""
        on_pymunk = set(self.pymunk)
        return [i for i in range(self.size) if i not in on_pymunk]

    def fast_part(self) -> LevelSet | None:
        """The set of its batched-simulator levels alone (same name; itself when it has no pymunk
        level), or None when it has none."""
        if not self.pymunk:
            return self
        keep = self.fast
        if not keep:
            return None
        return LevelSet(name=self.name, names=[self.names[i] for i in keep], levels=[self.levels[i] for i in keep],
                        arrays=self.arrays, notes=list(self.notes),
                        splits=None if self.splits is None else [self.splits[i] for i in keep])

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


def level_set(name: str, named_levels: list[tuple[str, Level]], notes: list[str] | None = None, *,
              pymunk_fallback: bool = False, splits: list[str] | None = None) -> LevelSet:
    """A `LevelSet` of the levels the fast backend runs; the others become notes, or, with
    `pymunk_fallback`, levels played on pymunk (`LevelSet.pymunk`). `splits`: one per entry of
    `named_levels`. Raises `UserError` when no level is left."""
    notes = list(notes or [])
    kept_names, kept, arrays, on_pymunk, kept_splits = [], [], [], [], []
    for i, (level_name, level) in enumerate(named_levels):
        try:
            arrays.append(from_level(level))
        except UnsupportedLevel as exc:
            if not pymunk_fallback:
                notes.append(f"{name}: level {level_name} skipped: {exc}")
                continue
            on_pymunk.append(len(kept))
        kept_names.append(level_name)
        kept.append(level)
        if splits is not None:
            kept_splits.append(splits[i])
    if not kept:
        raise UserError(f"{name}: no level the jax backend can run" + (f" ({notes[-1]})" if notes else ""))
    return LevelSet(name=name, names=kept_names, levels=kept, arrays=stack(arrays) if arrays else None, notes=notes,
                    pymunk=on_pymunk, splits=kept_splits if splits is not None else None)


def _suite_set_from(name: str, source: str, allow_pymunk: bool) -> LevelSet:
    """The `LevelSet` named `name` of suite `source` (a suite name or file), with its splits;
    with `allow_pymunk`, pymunk fallback as its file says."""
    from vsfl.generators.suites import load_suite, pymunk_fallback, read_suite, suite_splits

    data = read_suite(source)
    return level_set(name, load_suite(source), pymunk_fallback=allow_pymunk and pymunk_fallback(data),
                     splits=suite_splits(data))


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


def load_level_set(spec: str, allow_pymunk: bool = False) -> LevelSet:
    """The level set named by `spec` (see the module docstring). `allow_pymunk`: keep the levels
    a ``pymunk_fallback`` suite plays on pymunk (evaluation sets); without it they are left out
    with notes, as in any other set (training and fine-tuning sets, which the batched simulator
    plays). Raises `UserError` (one line) for a missing file, folder or suite, an invalid level,
    or no runnable level."""
    from vsfl.generators.suites import KNOWN_SUITES, suites_dir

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
                return _suite_set_from(str(data["suite"]), str(path), allow_pymunk)
        pool = load_levels(str(path))
        stem = path.name.removesuffix(".jsonl").removesuffix(".json")
        return level_set(stem, [(f"{stem}-{i:04d}", level) for i, level in enumerate(pool.levels)])
    if spec in KNOWN_SUITES or (not spec.endswith(".headroom") and (suites_dir() / f"{spec}.json").is_file()):
        return _suite_set_from(spec, spec, allow_pymunk)
    if spec == DEFAULT_POOL:
        return load_level_set(str(default_pool_path()))
    raise UserError(f"{spec}: no such level folder, pool file or suite")


def suite_sets(names: list[str] | None = None) -> tuple[list[LevelSet], list[str]]:
    """The test suites `names` (None: every known suite but the on-request ones, in the order of
    `list_suites`) as level sets, and notes for those left out. An absent suite is a note when
    `names` is None and an error when it was asked for by name."""
    from vsfl.generators.suites import list_suites

    infos = {info.name: info for info in list_suites()}
    wanted = [n for n, info in infos.items() if not info.on_request] if names is None else names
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
        one = load_level_set(name, allow_pymunk=True)
        sets.append(one)
        notes.extend(one.notes)
    return sets, notes


def evaluation_sets(suites: list[str] | None = None, levels: list[str] | None = None) -> tuple[list[LevelSet], list[str]]:
    """The evaluation sets of a run or of `vsfl eval`: the named suites (None: all present ones
    but the on-request ones, iphyre; [] none) and the level specs in `levels`. Raises `UserError` when the result is empty or two
    sets share a name."""
    sets, notes = suite_sets(suites) if suites is None or suites else ([], [])
    for spec in levels or []:
        one = load_level_set(spec, allow_pymunk=True)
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
