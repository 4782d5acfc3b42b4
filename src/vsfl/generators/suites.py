"""Frozen test suites: JSON files inside the package, their reader and writer (`vsfl suites
--regenerate` remakes them, `vsfl.commands.suites`).

A suite file ``vsfl/data/suites/<suite>.json`` is one JSON object::

    {"format": "vsfl-suite/1",
     "suite": "procedural-shift",
     "description": "one paragraph",
     "made_by": {"command": "vsfl suites --regenerate procedural", ...},
     "levels": [{"name": "procedural-shift-000",
                 "level": {I-PHYRE config dict: block, ball, eli, dynamic},
                 "hash": "Level.stable_hash()",
                 ...extra per-level fields (handmade: rationale, plan, checks)}, ...]}

Known suites: procedural-shift and procedural-rotate (Appendix B, remade by
``vsfl suites --regenerate procedural``), handmade (15 adversarial levels
with a solving plan each, ``--regenerate handmade``), and vlm-shift / vlm-rotate (made by the
VLM pipeline, `vsfl.generators.vlm`, with `write_suite`), and dr-fresh (200 fresh draws of the
``random`` generator that DR trains on, seed `DR_FRESH_SEED`: the in-distribution set,
``--regenerate dr-fresh``), and iphyre (I-PHYRE's own 40 games in its four splits of ten, copied
from the `iphyre` package, MIT-licensed, ``--regenerate iphyre``). Any other ``*.json`` in the folder in this format is listed and
loadable too, except the ``<suite>.headroom.json`` files beside the suites
(`vsfl.experiments.headroom`).

A suite file with ``"pymunk_fallback": true`` (iphyre) keeps the levels the batched simulator
refuses (several balls, dynamic blocks, joints, springs): evaluation plays them on the pymunk
reference (`vsfl.experiments.testsets`, `vsfl.experiments.pymunk_eval`). That is slow, so such a
suite is *on request*: it is left out of "every present suite" (the default of `vsfl train`,
`vsfl eval`, `vsfl headroom`) and evaluated only when named. Level entries may carry a
``"split"`` (iphyre: basic, noisy, compositional, multi_ball); `vsfl eval` then reports each
split too.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from collections.abc import Iterable, Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from vsfl.errors import UserError
from vsfl.game.level import InvalidLevel, Level, LevelFormatError

SUITE_FORMAT = "vsfl-suite/1"
REGENERATE_PROCEDURAL = "vsfl suites --regenerate procedural"
REGENERATE_HANDMADE = "vsfl suites --regenerate handmade"
REGENERATE_DR_FRESH = "vsfl suites --regenerate dr-fresh"
REGENERATE_IPHYRE = "vsfl suites --regenerate iphyre"

KNOWN_SUITES: dict[str, str] = {
    "procedural-shift": REGENERATE_PROCEDURAL,
    "procedural-rotate": REGENERATE_PROCEDURAL,
    "handmade": REGENERATE_HANDMADE,
    "vlm-shift": "the VLM pipeline (vsfl.generators.vlm), prompted to shift blocks",
    "vlm-rotate": "the VLM pipeline (vsfl.generators.vlm), prompted to rotate blocks",
    "dr-fresh": REGENERATE_DR_FRESH,
    "iphyre": REGENERATE_IPHYRE,
}
"""Suite name -> how its file is made (shown when the file is missing)."""

PROCEDURAL_SEEDS = {"procedural-shift": 1001, "procedural-rotate": 1002}
PROCEDURAL_COUNT = 100
COORDINATE_DECIMALS = 2
DR_FRESH_GENERATOR = "random"
"""The generator DR (and PLR, ACCEL, SFL) draw training levels from (`vsfl.curriculum.registry`)."""
DR_FRESH_SEED = 3001
DR_FRESH_COUNT = 200
SIDECAR_SUFFIXES = (".headroom.json",)
"""Files beside the suites that are not suites (`vsfl.experiments.headroom`)."""
"""Suite files store coordinates rounded to 0.01 px (the canonical precision of `Level`)."""


@dataclasses.dataclass(frozen=True)
class SuiteInfo:
    """One suite: its name, whether its file is present, its level count (0 when absent), the
    file path and how the file is made."""

    name: str
    present: bool
    count: int
    path: Path
    made_by: str
    on_request: bool = False
    """A ``pymunk_fallback`` suite: left out of "every present suite", evaluated only when named."""


def suites_dir() -> Path:
    """The package folder holding the suite files."""
    return Path(str(resources.files("vsfl").joinpath("data/suites")))


def suite_path(name: str, directory: Path | None = None) -> Path:
    return (directory or suites_dir()) / f"{name}.json"


def _suite_file_names() -> list[str]:
    """Stems of the suite files in the folder (sidecar files such as headroom left out)."""
    return [p.stem for p in suites_dir().glob("*.json") if not p.name.endswith(SIDECAR_SUFFIXES)]


def _read(path: Path, name: str) -> dict[str, Any]:
    """The suite object of the file; `UserError` when it does not read or is not a suite."""
    from vsfl.game import jsonfile

    source = f"suite {name} ({path})"
    try:
        data = jsonfile.read_json(path, source)
    except jsonfile.JsonInputError as exc:
        if exc.field != "json":
            raise
        raise UserError(f"{source}: not JSON: {exc.problem}") from None
    if not isinstance(data, Mapping) or data.get("format") != SUITE_FORMAT or not isinstance(data.get("levels"), list):
        raise UserError(f"suite {name} ({path}): not a {SUITE_FORMAT} file (needs 'format' and a 'levels' list)")
    return dict(data)


def read_suite(name: str) -> dict[str, Any]:
    """The raw suite object (metadata and level entries) of suite `name`, or of the file `name`
    when it ends in ``.json``.

    Raises `UserError` (one line) for an unknown suite, a missing file (saying how it is made)
    or a file that is not a suite."""
    if name.endswith(".json"):
        path = Path(name)
        if not path.is_file():
            raise UserError(f"{path}: no such suite file")
        return _read(path, path.stem)
    path = suite_path(name)
    if not path.is_file():
        if name in KNOWN_SUITES:
            raise UserError(f"suite {name} is not present ({path} is missing); it is made by {KNOWN_SUITES[name]}")
        known = sorted(set(KNOWN_SUITES) | set(_suite_file_names()))
        raise UserError(f"unknown suite {name!r}; known: {', '.join(known)}")
    return _read(path, name)


def load_suite(name: str) -> list[tuple[str, Level]]:
    """The suite's levels as (level name, `Level`) pairs, in file order, each validated.

    Raises `UserError` naming the suite and level when an entry is malformed or invalid."""
    data = read_suite(name)
    out = []
    for i, entry in enumerate(data["levels"]):
        label = entry.get("name", f"#{i}") if isinstance(entry, Mapping) else f"#{i}"
        try:
            if not isinstance(entry, Mapping) or "level" not in entry:
                raise LevelFormatError("entry: expected an object with 'name' and 'level'")
            level = Level.from_dict(entry["level"]).check()
        except (LevelFormatError, InvalidLevel) as exc:
            raise UserError(f"suite {data.get('suite', name)} level {label}: {exc}") from None
        out.append((str(label), level))
    return out


def suite_levels(name: str) -> list[Level]:
    """The suite's levels without their names."""
    return [level for _, level in load_suite(name)]


def list_suites() -> list[SuiteInfo]:
    """Every known suite (present or not) and every other suite file in the folder, by name."""
    names = list(KNOWN_SUITES) + sorted(n for n in _suite_file_names() if n not in KNOWN_SUITES)
    infos = []
    for name in names:
        path = suite_path(name)
        present = path.is_file()
        data = read_suite(name) if present else {"levels": []}
        infos.append(SuiteInfo(name, present, len(data["levels"]), path, KNOWN_SUITES.get(name, "(unknown)"),
                               on_request=bool(data.get("pymunk_fallback"))))
    return infos


def pymunk_fallback(data: Mapping[str, Any]) -> bool:
    """Whether a suite object (`read_suite`) plays the levels the batched simulator refuses on
    pymunk (see the module docstring)."""
    return bool(data.get("pymunk_fallback"))


def suite_splits(data: Mapping[str, Any]) -> list[str] | None:
    """The split of every level of a suite object (`read_suite`), in file order, or None when
    its entries carry no "split"."""
    splits = [entry.get("split") if isinstance(entry, Mapping) else None for entry in data["levels"]]
    if all(split is None for split in splits):
        return None
    return [str(split) if split is not None else "(none)" for split in splits]


def round_level(level: Level, decimals: int = COORDINATE_DECIMALS) -> Level:
    """`level` with every coordinate and radius rounded to `decimals` places."""

    def rnd(v: float) -> float:
        return round(float(v), decimals) + 0.0

    blocks = tuple(((rnd(a[0]), rnd(a[1])), (rnd(b[0]), rnd(b[1]))) for a, b in level.blocks)
    balls = tuple(tuple(rnd(v) for v in ball) for ball in level.balls)
    return level.replace(blocks=blocks, balls=balls)


def write_suite(
    name: str,
    description: str,
    made_by: Mapping[str, Any],
    entries: Iterable[Mapping[str, Any]],
    directory: Path | None = None,
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Write suite `name` atomically (a temporary file renamed over the old one).

    entries: mappings with "name" (str) and "level" (a valid `Level`) and any extra JSON fields,
    kept as given. Levels are checked; "hash" is added. extra: more top-level fields (iphyre:
    "pymunk_fallback", "splits", "license"). Returns the path written."""
    levels = []
    seen = set()
    for entry in entries:
        level: Level = entry["level"]
        level.check(f"suite {name} level {entry['name']}")
        if entry["name"] in seen:
            raise ValueError(f"suite {name}: duplicate level name {entry['name']!r}")
        seen.add(entry["name"])
        record = {"name": entry["name"], "level": level.to_dict(), "hash": level.stable_hash()}
        record.update({k: v for k, v in entry.items() if k not in ("name", "level")})
        levels.append(record)
    data = {"format": SUITE_FORMAT, "suite": name, "description": description, "made_by": dict(made_by),
            **dict(extra or {}), "levels": levels}
    path = suite_path(name, directory)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as handle:
        handle.write(_dump(data))
    os.chmod(tmp, 0o644)  # mkstemp makes it private; package data is world-readable
    os.replace(tmp, path)
    return path


def _dump(data: Mapping[str, Any]) -> str:
    """JSON with one level entry per block of lines: readable diffs, compact coordinates."""
    head = {k: v for k, v in data.items() if k != "levels"}
    lines = json.dumps(head, indent=2)[:-2] + ',\n  "levels": [\n'
    body = ",\n".join("    " + json.dumps(entry, separators=(", ", ": ")) for entry in data["levels"])
    return lines + body + "\n  ]\n}\n"


# --------------------------------------------------------------------------- pictures
def write_contact_sheet(name: str, path: Path, columns: int = 10, tile_size: int = 150) -> Path:
    """Draw every level of suite `name` (titled with its level name) into one PNG at `path`,
    with `vsfl.game.render.contact_sheet`. Returns the path."""
    from vsfl.game.render import contact_sheet, save_png

    pairs = load_suite(name)
    image = contact_sheet([level for _, level in pairs], columns=columns, titles=[n for n, _ in pairs],
                          tile_size=tile_size)
    return save_png(image, path)


# --------------------------------------------------------------------------- procedural suites
PROCEDURAL_DESCRIPTIONS = {
    "procedural-shift": "Thesis Appendix B Procedural Shift: the ramp and stopper, the lower structure and the "
    "ball shifted by separate uniform offsets; ball outside [20, 580] and blocks outside the world excluded.",
    "procedural-rotate": "Thesis Appendix B Procedural Rotate: Shift's block offsets, the ball moved with the ramp "
    "and stopper, then those three rotated by an angle in [-pi/4, pi/4] about the ramp's centre; same exclusions.",
}


def procedural_entries(suite: str, count: int = PROCEDURAL_COUNT) -> list[dict[str, Any]]:
    """The entries of a procedural suite: level i is draw i of the suite's seed
    (`sample_levels(suite, PROCEDURAL_SEEDS[suite], count)`), rounded to 0.01 px."""
    from vsfl.generators.procedural import BALL_MARGIN
    from vsfl.generators.registry import sample_levels

    width = max(3, len(str(count - 1)))
    entries = []
    for i, level in enumerate(sample_levels(suite, PROCEDURAL_SEEDS[suite], count)):
        level = round_level(level).check()
        x, y, _ = level.balls[0]
        assert BALL_MARGIN <= x <= 600 - BALL_MARGIN and BALL_MARGIN <= y <= 600 - BALL_MARGIN, (suite, i)
        entries.append({"name": f"{suite}-{i:0{width}d}", "level": level})
    return entries


# --------------------------------------------------------------------------- dr-fresh
DR_FRESH_DESCRIPTION = (
    "Fresh domain-randomisation levels: 200 draws of the 'random' generator (thesis §5.1: each object "
    "of the template moved with probability 0.3 by up to 100 px), the generator DR, PLR, ACCEL and SFL "
    "train on, under a seed of their own (level i = draw i of seed 3001; training draws from other keys). "
    "Success here is in-distribution success for DR."
)


def dr_fresh_entries(count: int = DR_FRESH_COUNT) -> list[dict[str, Any]]:
    """The entries of dr-fresh: level i is draw i of `DR_FRESH_SEED`
    (`sample_levels(DR_FRESH_GENERATOR, DR_FRESH_SEED, count)`), rounded to 0.01 px."""
    from vsfl.generators.registry import sample_levels

    width = max(3, len(str(count - 1)))
    return [{"name": f"dr-fresh-{i:0{width}d}", "level": round_level(level).check()}
            for i, level in enumerate(sample_levels(DR_FRESH_GENERATOR, DR_FRESH_SEED, count))]


VLM_SUITE_DESCRIPTIONS = {
    "vlm-shift": "VLM-generated Shift (§4.4): the VLM asked to make new levels by shifting the example's blocks",
    "vlm-rotate": "VLM-generated Rotate (§4.4): the VLM asked to make new levels by rotating the example's blocks",
}


# --------------------------------------------------------------------------- iphyre
IPHYRE_DESCRIPTION = (
    "I-PHYRE's own 40 games (Li et al., 2024; the iphyre package 0.2.3), in the package's order and its four "
    "splits of ten: basic, noisy, compositional, multi_ball. 12 of them (one ball, static blocks) run on the "
    "batched simulator; the other 28 (dynamic blocks, joints, springs, several balls) are played on the pymunk "
    "reference with the same 122-number observation and the same actions."
)
IPHYRE_LICENSE = {
    "name": "MIT",
    "source": "the iphyre package 0.2.3 (PyPI; https://lishiqianhugh.github.io/IPHYRE/), iphyre/games.py PARAS",
    "text": (
        "MIT License\n\nCopyright (c) 2022 CoRe\n\nPermission is hereby granted, free of charge, to any person "
        "obtaining a copy of this software and associated documentation files (the \"Software\"), to deal in the "
        "Software without restriction, including without limitation the rights to use, copy, modify, merge, "
        "publish, distribute, sublicense, and/or sell copies of the Software, and to permit persons to whom the "
        "Software is furnished to do so, subject to the following conditions:\n\nThe above copyright notice and "
        "this permission notice shall be included in all copies or substantial portions of the Software.\n\n"
        "THE SOFTWARE IS PROVIDED \"AS IS\", WITHOUT WARRANTY OF ANY KIND, EXPRESS OR IMPLIED, INCLUDING BUT NOT "
        "LIMITED TO THE WARRANTIES OF MERCHANTABILITY, FITNESS FOR A PARTICULAR PURPOSE AND NONINFRINGEMENT. IN NO "
        "EVENT SHALL THE AUTHORS OR COPYRIGHT HOLDERS BE LIABLE FOR ANY CLAIM, DAMAGES OR OTHER LIABILITY, WHETHER "
        "IN AN ACTION OF CONTRACT, TORT OR OTHERWISE, ARISING FROM, OUT OF OR IN CONNECTION WITH THE SOFTWARE OR "
        "THE USE OR OTHER DEALINGS IN THE SOFTWARE."
    ),
}
"""The licence of the iphyre package (its dist-info LICENSE), kept in the suite file with the games."""


def iphyre_entries() -> list[dict[str, Any]]:
    """The entries of the iphyre suite: every game of the `iphyre` package (`vsfl.game.builtin`,
    needs it installed), named as there, with its split and the backend that plays it ("jax",
    or "pymunk" with the batched simulator's reason)."""
    from vsfl.game.builtin import iphyre_games, iphyre_splits
    from vsfl.game.level import fast_backend_refusal

    splits = iphyre_splits()
    entries = []
    for name, level in iphyre_games().items():
        level = level.check(f"iphyre game {name}")
        refusal = fast_backend_refusal(level)
        entry: dict[str, Any] = {"name": name, "level": level, "split": splits[name],
                                 "backend": "jax" if refusal is None else "pymunk"}
        if refusal is not None:
            entry["refusal"] = refusal.removesuffix(" (use --backend pymunk)")
        entries.append(entry)
    return entries
