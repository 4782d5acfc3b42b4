"""The `Level` type: an I-PHYRE game configuration, its validation, JSON form and stable hash.

A level is exactly I-PHYRE's config dict::

    {"block":   [[[x1, y1], [x2, y2]], ...],      # capsules of radius 10
     "ball":    [[x, y, r], ...],
     "eli":     [0/1 per block, then per ball],   # 1: the block can be clicked away
     "dynamic": [0/1 per block, then per ball],   # 1: the object moves (balls always do)
     "joint":   [[i, j], ...],                    # optional pin joints, indices over blocks+balls
     "spring":  [[i, j], ...]}                    # optional damped springs

`Level.from_dict` also accepts the per-block form of the thesis' generator prompt
(Appendix A), ``{"block": [[[[x1, y1], [x2, y2]], eli], ...], "ball": [[x, y, r]]}``, and
normalises it (blocks static, balls dynamic and not eliminable).

Construction never validates; call `validate()` (a list of `LevelProblem`) or
`check()` (raises `InvalidLevel` naming every problem). `warnings()` lists what is valid but
not promised to simulate alike on both backends (a ball that starts overlapping a block).
The valid ranges are the constants below and the table in docs/input.md.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from vsfl.constants import BLOCK_RADIUS, COLLISION_SLOP, MAX_ELIMINABLE, MAX_OBJECTS, WORLD_SIZE

Point = tuple[float, float]
Block = tuple[Point, Point]
Ball = tuple[float, float, float]
Pair = tuple[int, int]

CANONICAL_DECIMALS = 2
"""Coordinates are rounded to this many decimals (0.01 px) in the canonical form."""

# The valid ranges of a level (docs/input.md, "Valid ranges"). Every reader of levels
# (`validate`, `Level.check`, `level_arrays.from_level`, both simulators, `solve`, the pool and
# suite loaders) refuses a level outside them with the same `LevelProblem` line.
MIN_BALL_RADIUS = 1.0
"""px. A ball's radius is at least 1 px. The float32 kernel breaks down only for radii whose
square underflows (about 1e-19 px: at 1e-30 px it agreed with pymunk on 25% of plans); it agrees
with pymunk on every measured plan from 0.01 px up. I-PHYRE's own balls are 20 to 60 px."""
MAX_BALL_RADIUS = WORLD_SIZE / 2
"""px. A ball's radius is at most half the world (300 px), the largest ball the world holds;
the kernel agrees with pymunk on every measured plan up to it when the ball starts clear."""
MIN_BLOCK_LENGTH = 1.0
"""px. A block's end points are at least 1 px apart. Far below that the float32 kernel sees a
zero-length block, which I-PHYRE's click rule can never remove, while pymunk (float64) still
can; every shipped level has blocks of 1 px or longer."""
START_OVERLAP_TOLERANCE = COLLISION_SLOP
"""px. A ball whose start overlaps a block by more than this (Chipmunk's collision slop: the
overlap a resting contact keeps) gets a warning (`Level.warnings`), not an error: such starts
are common in the shipped pools, and both backends push the ball out, but not the same way."""


class LevelFormatError(ValueError):
    """The input cannot be read as a level at all (wrong types or structure).

    The message is one line that names the offending field.
    """


@dataclasses.dataclass(frozen=True)
class LevelProblem:
    """One reason a well-formed level is not valid: the field path and what is wrong."""

    field: str
    message: str

    def __str__(self) -> str:
        return f"{self.field}: {self.message}"


class InvalidLevel(ValueError):
    """A level failed validation; `problems` lists every reason."""

    def __init__(self, problems: Sequence[LevelProblem], source: str | None = None):
        self.problems = list(problems)
        self.source = source
        prefix = f"{source}: " if source else ""
        super().__init__(prefix + "; ".join(str(p) for p in self.problems))


def _number(value: Any, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise LevelFormatError(f"{field}: expected a number, got {type(value).__name__} {_short_repr(value)}")
    try:
        return float(value)
    except OverflowError:  # an int beyond the largest float
        raise LevelFormatError(f"{field}: number out of range") from None


def _short_repr(value: Any, limit: int = 40) -> str:
    text = repr(value) if not isinstance(value, int) or value.bit_length() < 128 else "(a huge integer)"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _flag(value: Any, field: str) -> int:
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, int):
        if value.bit_length() > 64:
            raise LevelFormatError(f"{field}: expected 0 or 1, got a huge integer")
        return value  # kept as read so that validation can name a bad value
    if isinstance(value, float) and math.isfinite(value) and value.is_integer():
        return int(value)
    raise LevelFormatError(f"{field}: expected 0 or 1, got {type(value).__name__} {_short_repr(value)}")


def _sequence(value: Any, field: str, length: int | None = None) -> Sequence[Any]:
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        raise LevelFormatError(f"{field}: expected a list, got {type(value).__name__}")
    if length is not None and len(value) != length:
        raise LevelFormatError(f"{field}: expected {length} entries, got {len(value)}")
    return value


def _point(value: Any, field: str) -> Point:
    seq = _sequence(value, field, 2)
    return (_number(seq[0], f"{field}[0]"), _number(seq[1], f"{field}[1]"))


def _pairs(value: Any, field: str) -> tuple[Pair, ...]:
    pairs = []
    for i, pair in enumerate(_sequence(value, field)):
        seq = _sequence(pair, f"{field}[{i}]", 2)
        ints = []
        for j, idx in enumerate(seq):
            number = _number(idx, f"{field}[{i}][{j}]")
            if not number.is_integer():
                raise LevelFormatError(f"{field}[{i}][{j}]: expected an integer index, got {idx!r}")
            ints.append(int(number))
        pairs.append((ints[0], ints[1]))
    return tuple(pairs)


@dataclasses.dataclass(frozen=True)
class Level:
    """An immutable I-PHYRE level. Indices of `eli`, `dynamic`, joints and springs run over
    blocks first, then balls."""

    blocks: tuple[Block, ...]
    balls: tuple[Ball, ...]
    eli: tuple[int, ...]
    dynamic: tuple[int, ...]
    joints: tuple[Pair, ...] = ()
    springs: tuple[Pair, ...] = ()

    # ----------------------------------------------------------------------------- reading
    @classmethod
    def from_dict(cls, config: Mapping[str, Any]) -> Level:
        """Read an I-PHYRE config dict or the thesis' per-block form.

        Raises `LevelFormatError` (one line naming the field) when the structure is unreadable.
        Values are not validated here.
        """
        if not isinstance(config, Mapping):
            raise LevelFormatError(f"level: expected a JSON object, got {type(config).__name__}")
        for key in ("block", "ball"):
            if key not in config:
                raise LevelFormatError(f"{key}: missing (a level needs 'block' and 'ball')")
        unknown = set(config) - {"block", "ball", "eli", "dynamic", "joint", "spring", "name"}
        if unknown:
            raise LevelFormatError(f"{min(unknown)}: unknown field")
        raw_blocks = _sequence(config["block"], "block")
        blocks: list[Block] = []
        per_block_eli: list[int] = []
        per_block_form = None
        for i, entry in enumerate(raw_blocks):
            field = f"block[{i}]"
            entry = _sequence(entry, field, 2)
            is_per_block = isinstance(entry[0], Sequence) and len(entry[0]) == 2 and all(
                isinstance(p, Sequence) and not isinstance(p, str) for p in entry[0]
            )
            if per_block_form is None:
                per_block_form = is_per_block
            elif per_block_form != is_per_block:
                raise LevelFormatError(f"{field}: mixes the per-block form with plain end points")
            if is_per_block:
                a, b = _sequence(entry[0], f"{field}[0]", 2)
                blocks.append((_point(a, f"{field}[0][0]"), _point(b, f"{field}[0][1]")))
                per_block_eli.append(_flag(entry[1], f"{field}[1]"))
            else:
                blocks.append((_point(entry[0], f"{field}[0]"), _point(entry[1], f"{field}[1]")))
        balls: list[Ball] = []
        for i, entry in enumerate(_sequence(config["ball"], "ball")):
            seq = _sequence(entry, f"ball[{i}]", 3)
            balls.append(tuple(_number(v, f"ball[{i}][{j}]") for j, v in enumerate(seq)))  # type: ignore[misc]
        if per_block_form:
            if "eli" in config and config["eli"] is not None:
                raise LevelFormatError("eli: the per-block form carries eli inside each block")
            eli = per_block_eli + [0] * len(balls)
            dynamic = [0] * len(blocks) + [1] * len(balls)
            if "dynamic" in config:
                dynamic = [_flag(v, f"dynamic[{i}]") for i, v in enumerate(_sequence(config["dynamic"], "dynamic"))]
        else:
            if "eli" not in config:
                raise LevelFormatError("eli: missing (one 0/1 per block, then per ball)")
            eli = [_flag(v, f"eli[{i}]") for i, v in enumerate(_sequence(config["eli"], "eli"))]
            if "dynamic" in config:
                dynamic = [_flag(v, f"dynamic[{i}]") for i, v in enumerate(_sequence(config["dynamic"], "dynamic"))]
            else:
                dynamic = [0] * len(blocks) + [1] * len(balls)
        joints = _pairs(config.get("joint", []) or [], "joint")
        springs = _pairs(config.get("spring", []) or [], "spring")
        return cls(tuple(blocks), tuple(balls), tuple(eli), tuple(dynamic), joints, springs)

    @classmethod
    def from_json(cls, text: str | bytes, source: str | None = None) -> Level:
        """Parse JSON text (or the bytes of a file) with `vsfl.game.jsonfile`: any problem is a
        one-line `LevelFormatError`, ``"[<source>: ]<field>: <what is wrong>"``."""
        from vsfl.game import jsonfile

        prefix = f"{source}: " if source else ""
        try:
            if isinstance(text, bytes):
                text = jsonfile.decode(text)
            data = jsonfile.parse(text)
        except jsonfile.JsonInputError as exc:
            raise LevelFormatError(prefix + str(exc)) from None
        try:
            return cls.from_dict(data)
        except LevelFormatError as exc:
            raise LevelFormatError(prefix + str(exc)) from None
        except (TypeError, ValueError, IndexError, KeyError, AttributeError) as exc:
            # from_dict should name every structural problem itself; this keeps a gap in it
            # from ever showing the user a traceback.
            raise LevelFormatError(f"{prefix}level: cannot be read ({type(exc).__name__}: {exc})") from None

    @classmethod
    def load(cls, path: str | Path) -> Level:
        """Read a level file (`vsfl.game.jsonfile`: UTF-8 with or without a BOM, bounded
        nesting, finite numbers). Every problem, a missing file included, is a one-line
        `LevelFormatError` ``"<path>: <field>: <what is wrong>"`` (field ``file`` when the file
        cannot be read, ``json`` when it is not JSON)."""
        from vsfl.game import jsonfile

        path = Path(path)
        try:
            data = jsonfile.read_bytes(path)
        except jsonfile.JsonInputError as exc:
            raise LevelFormatError(str(exc)) from None
        return cls.from_json(data, str(path))

    # ----------------------------------------------------------------------------- writing
    def to_dict(self) -> dict[str, Any]:
        """The I-PHYRE config dict (joint/spring keys only when present)."""
        out: dict[str, Any] = {
            "block": [[list(a), list(b)] for a, b in self.blocks],
            "ball": [list(b) for b in self.balls],
            "eli": list(self.eli),
            "dynamic": list(self.dynamic),
        }
        if self.joints:
            out["joint"] = [list(p) for p in self.joints]
        if self.springs:
            out["spring"] = [list(p) for p in self.springs]
        return out

    def to_per_block_dict(self) -> dict[str, Any]:
        """The thesis prompt's form: ``{"block": [[[a, b], eli], ...], "ball": [[x, y, r]]}``."""
        return {
            "block": [[[list(a), list(b)], self.eli[i]] for i, (a, b) in enumerate(self.blocks)],
            "ball": [list(b) for b in self.balls],
        }

    def to_json(self, indent: int | None = None) -> str:
        return json.dumps(self.to_dict(), indent=indent)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json(indent=2) + "\n")

    # ----------------------------------------------------------------------------- queries
    @property
    def num_blocks(self) -> int:
        return len(self.blocks)

    @property
    def num_objects(self) -> int:
        return len(self.blocks) + len(self.balls)

    @property
    def eliminable_blocks(self) -> tuple[int, ...]:
        """Indices (into `blocks`) of the eliminable blocks, in config order: action k clicks
        the centre of the k-th of them (k = 1..)."""
        return tuple(i for i in range(self.num_blocks) if self.eli[i] == 1)

    def block_centre(self, index: int) -> Point:
        (x1, y1), (x2, y2) = self.blocks[index]
        return ((x1 + x2) / 2.0, (y1 + y2) / 2.0)

    def replace(self, **changes: Any) -> Level:
        return dataclasses.replace(self, **changes)

    # ----------------------------------------------------------------------------- validity
    def validate(self) -> list[LevelProblem]:
        """Every problem that makes this level invalid; empty when it is valid."""
        problems: list[LevelProblem] = []
        add = lambda field, message: problems.append(LevelProblem(field, message))
        n_blocks, n_balls, n_objects = len(self.blocks), len(self.balls), self.num_objects
        if n_balls == 0:
            add("ball", "a level needs at least one ball")
        if n_objects > MAX_OBJECTS:
            add("block", f"{n_objects} objects (blocks + balls); at most {MAX_OBJECTS} are allowed")

        def check_coordinate(value: float, field: str) -> None:
            if not math.isfinite(value):
                add(field, f"{value} is not a finite number")
            elif not 0.0 <= value <= WORLD_SIZE:
                add(field, f"{value:g} is outside the world [0, {WORLD_SIZE:g}]")

        for i, (a, b) in enumerate(self.blocks):
            for e, point in enumerate((a, b)):
                for c, value in enumerate(point):
                    check_coordinate(value, f"block[{i}][{e}][{c}]")
            if all(math.isfinite(v) for v in (*a, *b)):
                length = math.dist(a, b)
                if a == b:
                    add(f"block[{i}]", "both end points are the same (zero length)")
                elif length < MIN_BLOCK_LENGTH:
                    add(f"block[{i}]", f"length {length:.3g} px is below the minimum {MIN_BLOCK_LENGTH:g} px")
        for i, (x, y, r) in enumerate(self.balls):
            check_coordinate(x, f"ball[{i}][0]")
            check_coordinate(y, f"ball[{i}][1]")
            if not math.isfinite(r):
                add(f"ball[{i}][2]", f"radius {r} is not a finite number")
            elif not MIN_BALL_RADIUS <= r <= MAX_BALL_RADIUS:
                add(f"ball[{i}][2]", f"radius {r:g} is outside [{MIN_BALL_RADIUS:g}, {MAX_BALL_RADIUS:g}] px")
        for name, flags in (("eli", self.eli), ("dynamic", self.dynamic)):
            if len(flags) != n_objects:
                add(name, f"has {len(flags)} entries; expected {n_objects} (one per block, then per ball)")
            for i, value in enumerate(flags):
                if value not in (0, 1):
                    add(f"{name}[{i}]", f"must be 0 or 1, got {value}")
        if len(self.eli) == n_objects and len(self.dynamic) == n_objects:
            for i in range(n_objects):
                if self.eli[i] != 1:
                    continue
                if i >= n_blocks:
                    add(f"eli[{i}]", f"ball {i - n_blocks} cannot be eliminable (only static blocks can)")
                elif self.dynamic[i] == 1:
                    add(f"eli[{i}]", f"block {i} is dynamic; only static blocks can be eliminable")
            for i in range(n_blocks, n_objects):
                if self.dynamic[i] != 1:
                    add(f"dynamic[{i}]", f"ball {i - n_blocks} must be dynamic (balls always move)")
            n_eli = sum(1 for v in self.eli[:n_blocks] if v == 1)
            if n_eli > MAX_ELIMINABLE:
                add("eli", f"{n_eli} eliminable blocks; at most {MAX_ELIMINABLE} are allowed")
        for name, pairs in (("joint", self.joints), ("spring", self.springs)):
            for i, (p, q) in enumerate(pairs):
                for j, idx in enumerate((p, q)):
                    if not 0 <= idx < n_objects:
                        add(f"{name}[{i}][{j}]", f"index {idx} is out of range [0, {n_objects})")
                if p == q:
                    add(f"{name}[{i}]", f"connects object {p} to itself")
        return problems

    def is_valid(self) -> bool:
        return not self.validate()

    def warnings(self) -> list[LevelProblem]:
        """What is allowed but not promised to simulate the same on both backends: a ball that
        starts overlapping a block by more than `START_OVERLAP_TOLERANCE` (one line per ball,
        naming the deepest overlap). Empty for a level whose balls all start clear."""
        out: list[LevelProblem] = []
        for i, ball in enumerate(self.balls):
            if not all(math.isfinite(v) for v in ball):
                continue
            overlaps = []
            for j, (a, b) in enumerate(self.blocks):
                if not all(math.isfinite(v) for v in (*a, *b)):
                    continue
                depth = ball[2] + BLOCK_RADIUS - _segment_distance(ball[:2], a, b)
                if depth > START_OVERLAP_TOLERANCE:
                    overlaps.append((depth, j))
            if overlaps:
                depth, j = max(overlaps)
                more = f" (and {len(overlaps) - 1} other block{'s' if len(overlaps) > 2 else ''})" if len(overlaps) > 1 else ""
                out.append(LevelProblem(
                    f"ball[{i}]", f"starts overlapping block {j} by {depth:.2f} px{more}; "
                                  "the jax and pymunk backends may disagree on this level"))
        return out

    def check(self, source: str | None = None) -> Level:
        """Return self if valid, else raise `InvalidLevel` listing every problem."""
        problems = self.validate()
        if problems:
            raise InvalidLevel(problems, source)
        return self

    # ----------------------------------------------------------------------------- identity
    def canonical(self) -> dict[str, Any]:
        """A form that is equal for levels that are the same scene.

        Coordinates are rounded to 0.01 px, each block's end points are put in lexicographic
        order, blocks are sorted by (end points, eli, dynamic) and balls by (x, y, r); joint and
        spring indices are remapped to the new order and sorted. Block order and end-point
        order change the observation's row and action order but not the physics, so levels
        that differ only in them hash the same.
        """

        def rnd(v: float) -> float:
            return round(v, CANONICAL_DECIMALS) + 0.0  # + 0.0 folds -0.0 into 0.0

        n_blocks = len(self.blocks)
        eli = list(self.eli) + [0] * max(0, self.num_objects - len(self.eli))
        dyn = list(self.dynamic) + [0] * max(0, self.num_objects - len(self.dynamic))
        keyed = []
        for i, (a, b) in enumerate(self.blocks):
            pa, pb = (rnd(a[0]), rnd(a[1])), (rnd(b[0]), rnd(b[1]))
            if pb < pa:
                pa, pb = pb, pa
            keyed.append(((pa, pb, eli[i], dyn[i]), i))
        for j, (x, y, r) in enumerate(self.balls):
            keyed.append((((rnd(x), rnd(y), rnd(r)), eli[n_blocks + j], dyn[n_blocks + j]), n_blocks + j))
        block_order = sorted(keyed[:n_blocks])
        ball_order = sorted(keyed[n_blocks:])
        new_index = {old: new for new, (_, old) in enumerate(block_order + ball_order)}

        def remap(pairs: tuple[Pair, ...]) -> list[list[int]]:
            return sorted(sorted([new_index.get(p, p), new_index.get(q, q)]) for p, q in pairs)

        return {
            "block": [[list(k[0]), list(k[1])] for k, _ in block_order],
            "ball": [list(k[0]) for k, _ in ball_order],
            "eli": [k[2] for k, _ in block_order] + [k[1] for k, _ in ball_order],
            "dynamic": [k[3] for k, _ in block_order] + [k[2] for k, _ in ball_order],
            "joint": remap(self.joints),
            "spring": remap(self.springs),
        }

    def stable_hash(self) -> str:
        """16 hex digits of SHA-256 over the canonical form: equal for the same scene, stable
        across processes and versions of Python."""
        text = json.dumps(self.canonical(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def _segment_distance(p: Sequence[float], a: Point, b: Point) -> float:
    """Distance from point `p` to the segment a-b (float64)."""
    (px, py), (ax, ay), (bx, by) = p, a, b
    dx, dy = bx - ax, by - ay
    length_sq = dx * dx + dy * dy
    t = 0.0 if length_sq == 0 else max(0.0, min(1.0, ((px - ax) * dx + (py - ay) * dy) / length_sq))
    return math.hypot(px - ax - t * dx, py - ay - t * dy)


def fast_backend_refusal(level: Level) -> str | None:
    """Why the batched JAX simulator cannot run `level`, or None when it can.

    That backend models exactly one dynamic ball against static blocks.
    """
    reasons = []
    if len(level.balls) != 1:
        reasons.append(f"{len(level.balls)} balls (it needs exactly one)")
    n_dynamic_blocks = sum(level.dynamic[: level.num_blocks])
    if n_dynamic_blocks:
        reasons.append(f"{n_dynamic_blocks} dynamic block(s)")
    if level.joints:
        reasons.append("joints")
    if level.springs:
        reasons.append("springs")
    if not reasons:
        return None
    return "the jax backend simulates one ball against static blocks; this level has " + ", ".join(reasons) + " (use --backend pymunk)"
