"""The one reader of the JSON that vsfl takes as input: level files, click plans (``--plan``,
``--plans``), suite files, level snapshots and the lines of pool and log files.

Every problem is one `JsonInputError` line, ``"<source>: <field>: <what is wrong>"``, never a
traceback:

* the file is read as bytes; UTF-8 only, with or without a UTF-8 byte-order mark (BOM). UTF-16
  and UTF-32 (a BOM of theirs, or NUL bytes) and bytes that are not UTF-8 are refused with the
  field ``file``;
* nesting deeper than `MAX_NESTING` arrays/objects is refused (field ``json``) before the text
  is parsed, so no input can exhaust Python's recursion limit;
* numbers must fit a float and be finite: an integer too large for a float (e.g. 400 digits, or
  more than Python's 4300-digit limit for ``int``), a float that overflows to infinity (``1e400``)
  and the ``NaN`` / ``Infinity`` / ``-Infinity`` that Python's json module would accept are
  refused with the JSON path of the value as the field, e.g. ``block[0][0][1]: number out of
  range``;
* a JSON syntax error names its line and column (field ``json``).
"""

from __future__ import annotations

import itertools
import json
import math
import re
from pathlib import Path
from typing import Any

from vsfl.errors import UserError

MAX_NESTING = 64
"""Most arrays/objects nested in one another that a document may hold (a level needs at most 5,
a pool record or a VLM reply 6)."""

_FLOAT_DIGITS = 309
"""An integer with more digits than this is beyond the largest float (about 1.8e308)."""

_UTF8_BOM = b"\xef\xbb\xbf"
_OTHER_BOMS = (
    (b"\x00\x00\xfe\xff", "UTF-32"),
    (b"\xff\xfe\x00\x00", "UTF-32"),
    (b"\xfe\xff", "UTF-16"),
    (b"\xff\xfe", "UTF-16"),
)
_STRING = re.compile(r'"[^"\\]*+(?:\\.[^"\\]*+)*+"', re.DOTALL)
_SUSPECT = re.compile(r"\d{300,}|[eE][+-]?\d{3,}|NaN|Infinity")
"""Outside strings, what a number vsfl refuses must contain; text without it parses on the fast
path (no per-number hooks)."""
_NOT_BRACKET = re.compile(r"[^\[\]{}]+")
_DEPTH_STEP = {"[": 1, "{": 1, "]": -1, "}": -1}


class JsonInputError(UserError, ValueError):
    """Input that cannot be read: `str(error)` is ``"<source>: <field>: <problem>"`` (no source
    prefix when the input has no name)."""

    def __init__(self, field: str, problem: str, source: str | None = None):
        self.field = field
        self.problem = problem
        self.source = source
        prefix = f"{source}: " if source else ""
        super().__init__(f"{prefix}{field}: {problem}")


class _BadNumber:
    """Stands in for a number the parser met that vsfl refuses; found and named after parsing."""

    __slots__ = ("problem",)

    def __init__(self, problem: str):
        self.problem = problem


def decode(data: bytes, source: str | None = None) -> str:
    """UTF-8 text of `data` (a UTF-8 BOM is dropped); anything else raises `JsonInputError`."""
    for bom, name in _OTHER_BOMS:
        if data.startswith(bom):
            raise JsonInputError("file", f"{name} text; save it as UTF-8", source)
    data = data.removeprefix(_UTF8_BOM)
    nul = data.find(b"\x00")
    if nul != -1:
        raise JsonInputError("file", f"NUL byte at byte {nul} (UTF-16 or binary?); save it as UTF-8 text", source)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise JsonInputError("file", f"not UTF-8 text (byte {exc.start})", source) from None


def nesting_depth(text: str, limit: int = MAX_NESTING, *, strings_removed: bool = False) -> int:
    """The deepest nesting of arrays/objects in JSON `text` (brackets inside strings do not
    count), scanning no further than the first point deeper than `limit`."""
    brackets = _NOT_BRACKET.sub("", text if strings_removed else _STRING.sub("", text))
    deepest = 0
    for depth in itertools.accumulate(map(_DEPTH_STEP.__getitem__, brackets)):
        if depth > deepest:
            deepest = depth
            if deepest > limit:
                break
    return deepest


def _path(parts: list[str | int]) -> str:
    out = ""
    for part in parts:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "value"


def _find_bad(value: Any, parts: list[str | int]) -> tuple[list[str | int], _BadNumber] | None:
    if isinstance(value, _BadNumber):
        return parts, value
    if isinstance(value, dict):
        items = value.items()
    elif isinstance(value, list):
        items = enumerate(value)
    else:
        return None
    for key, item in items:
        found = _find_bad(item, [*parts, key])
        if found is not None:
            return found
    return None


def parse(text: str, source: str | None = None) -> Any:
    """Parse JSON `text` as the module docstring says; raises `JsonInputError`."""
    text = text.removeprefix("\ufeff")
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as exc:  # lone surrogates: bytes that were not UTF-8 (argv, a str)
        raise JsonInputError("file", f"not UTF-8 text (character {exc.start})", source) from None
    outside_strings = _STRING.sub('""', text)
    if nesting_depth(outside_strings, strings_removed=True) > MAX_NESTING:
        raise JsonInputError("json", f"nested deeper than {MAX_NESTING} arrays/objects", source)
    if not _SUSPECT.search(outside_strings):
        return _loads(text, source)  # no number here can be out of range: the fast path
    bad: list[_BadNumber] = []

    def refuse(problem: str) -> _BadNumber:
        number = _BadNumber(problem)
        bad.append(number)
        return number

    def parse_int(digits: str) -> int | _BadNumber:
        if len(digits.lstrip("-")) > _FLOAT_DIGITS:
            return refuse("number out of range")
        value = int(digits)
        try:
            float(value)
        except OverflowError:
            return refuse("number out of range")
        return value

    def parse_float(literal: str) -> float | _BadNumber:
        value = float(literal)
        return value if math.isfinite(value) else refuse("number out of range")

    def parse_constant(name: str) -> _BadNumber:
        return refuse(f"{name} is not a finite number (JSON has no {name})")

    data = _loads(text, source, parse_int=parse_int, parse_float=parse_float, parse_constant=parse_constant)
    if bad:
        found = _find_bad(data, [])
        parts, number = found if found is not None else ([], bad[0])
        raise JsonInputError(_path(parts), number.problem, source)
    return data


def _loads(text: str, source: str | None, **hooks: Any) -> Any:
    try:
        return json.loads(text, **hooks)
    except json.JSONDecodeError as exc:
        raise JsonInputError("json", f"{exc.msg} at line {exc.lineno} column {exc.colno}", source) from None
    except RecursionError:
        raise JsonInputError("json", f"nested deeper than {MAX_NESTING} arrays/objects", source) from None


def read_bytes(path: str | Path, source: str | None = None) -> bytes:
    """The bytes of the file at `path`; a missing or unreadable file raises `JsonInputError`
    (field ``file``; `source` defaults to the path)."""
    path = Path(path)
    source = str(path) if source is None else source
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise JsonInputError("file", "no such file", source) from None
    except IsADirectoryError:
        raise JsonInputError("file", "is a directory, not a file", source) from None
    except OSError as exc:
        raise JsonInputError("file", f"cannot be read ({exc.strerror or exc})", source) from None


def read_json(path: str | Path, source: str | None = None) -> Any:
    """The JSON document in the file at `path`, read as the module docstring says. Errors are
    `JsonInputError` lines whose source is `source` (default: the path)."""
    source = str(path) if source is None else source
    return parse(decode(read_bytes(path, source), source), source)
