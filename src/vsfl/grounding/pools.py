"""Reading the level pools that `vsfl ground` takes.

A pool spec is one of:

* a pool file ``*.jsonl`` (`vsfl.generators.vlm.pool.load_pool`: its accepted, distinct levels);
* a ``*.json`` file holding a JSON list of levels (I-PHYRE config dicts, or objects with a
  ``"level"`` field), a suite file (``{"levels": [{"level": ...}, ...]}``) or one level;
* a folder: every ``*.json`` level file in it, in name order;
* a test-suite name (`vsfl.generators.list_suites`), e.g. ``procedural-shift``;
* ``GENERATOR:N`` or ``GENERATOR:N:SEED``: N levels drawn from a registered generator
  (`vsfl.generators.sample_levels`), e.g. ``random:100`` for the §5.1 random baseline.

Every level is validated. Problems raise `UserError` with one line naming the file and entry.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping
from pathlib import Path

from vsfl.errors import UserError
from vsfl.game import jsonfile
from vsfl.game.level import InvalidLevel, Level, LevelFormatError


@dataclasses.dataclass
class Pool:
    """A named list of levels; `source` says where they came from."""

    name: str
    levels: list[Level]
    source: str


_GENERATOR_SPEC = re.compile(r"^([A-Za-z][\w-]*):(\d+)(?::(\d+))?$")


def _level(entry: object, where: str) -> Level:
    try:
        config = entry["level"] if isinstance(entry, Mapping) and "level" in entry else entry
        return Level.from_dict(config).check()
    except (LevelFormatError, InvalidLevel) as exc:
        raise UserError(f"{where}: {exc}") from None


def _read_json(path: Path) -> list[Level]:
    data = jsonfile.read_json(path)
    if isinstance(data, Mapping) and isinstance(data.get("levels"), list):
        data = data["levels"]
    if isinstance(data, list):
        return [_level(entry, f"{path} entry {i}") for i, entry in enumerate(data)]
    if isinstance(data, Mapping):
        return [_level(data, str(path))]
    raise UserError(f"{path}: expected a level, a list of levels or a suite, got {type(data).__name__}")


def load_levels(spec: str) -> Pool:
    """The pool named by `spec` (see the module docstring). Raises `UserError` when it does not
    exist, does not read, holds an invalid level, or is empty."""
    path = Path(spec)
    if path.is_dir():
        files = sorted(path.glob("*.json"))
        if not files:
            raise UserError(f"{path}: folder holds no *.json level files")
        levels = []
        for file in files:
            levels.extend(_read_json(file))
        pool = Pool(path.name or str(path), levels, f"folder {path}")
    elif path.is_file():
        if path.suffix == ".jsonl":
            from vsfl.generators.vlm.pool import load_pool

            levels = load_pool(path)
        else:
            levels = _read_json(path)
        name = path.name.removesuffix(".jsonl").removesuffix(".json")
        pool = Pool(name, levels, f"file {path}")
    elif (match := _GENERATOR_SPEC.match(spec)) and not spec.endswith((".json", ".jsonl")):
        from vsfl.generators import generator_names, sample_levels

        name, count, seed = match.group(1), int(match.group(2)), int(match.group(3) or 0)
        if name not in generator_names():
            raise UserError(f"{spec}: unknown generator {name!r}; known: {', '.join(generator_names())}")
        pool = Pool(
            f"{name}-{count}" + (f"-seed{seed}" if seed else ""),
            sample_levels(name, seed, count),
            f"generator {name}, seed {seed}, {count} levels",
        )
    elif path.suffix in (".json", ".jsonl") or "/" in spec or "\\" in spec:
        raise UserError(f"{spec}: no such pool file or folder")
    else:
        from vsfl.generators import load_suite

        try:
            levels = [level for _, level in load_suite(spec)]
        except UserError as exc:
            raise UserError(f"{spec}: no such pool file or folder, and not a suite ({exc})") from None
        pool = Pool(spec, levels, f"suite {spec}")
    if not pool.levels:
        raise UserError(f"{spec}: the pool holds no levels")
    return pool


def load_example(path: str | None) -> tuple[str, Level]:
    """The in-context example the semantic similarity compares with: a level JSON file, or the
    template when `path` is None. Returns (name, level)."""
    if path is None:
        from vsfl.game.builtin import TEMPLATE_NAME, template

        return TEMPLATE_NAME, template()
    file = Path(path)
    if not file.is_file():
        raise UserError(f"--example: {file}: no such level file")
    try:
        return file.stem, Level.load(file).check(str(file))
    except LevelFormatError as exc:  # names the file already
        raise UserError(f"--example: {exc}") from None
    except InvalidLevel as exc:
        raise UserError(f"--example: {exc}") from None


def unique_names(pools: list[Pool]) -> list[str]:
    """Pool names made distinct by a numeric suffix where two coincide."""
    seen: dict[str, int] = {}
    out = []
    for pool in pools:
        count = seen.get(pool.name, 0)
        seen[pool.name] = count + 1
        out.append(pool.name if count == 0 else f"{pool.name}-{count + 1}")
    return out
