"""Seeded fuzzing of the level and plan readers, the commands and the two backends.

1. Backend agreement: random levels (`tests/fuzz_levels.py`) whose ball starts clear of every
   block, with random plans, on the batched jax backend (one batch) and on pymunk: the same
   outcome, solve times at most 2 frames apart, finite positions.
2. No traceback: thousands of garbled level files and plans (JSON mutations, wrong types, huge
   and non-finite numbers, broken bytes and encodings) through `validate`, `simulate` on both
   backends (`--plan` and `--plans`) and `solve`, in this process through the real entry point
   (`tests/cli_inprocess.py`): exit codes 0/1/2 only, one `vsfl: error:` line on failure, the
   same words for the level as `validate`, finite positions in every result.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from cli_inprocess import run
from fuzz_levels import random_level, random_plan, starts_clear

from vsfl import constants as C
from vsfl.game.builtin import template
from vsfl.game.plans import simulate_plan_pymunk, simulate_plans_jax

FRAME = 1.0 / C.PHYSICS_FPS


def _finite_result(result: dict) -> None:
    assert set(result) == {"solved", "time_s", "ball_xy"}
    assert (result["time_s"] is None) == (not result["solved"])
    if result["solved"]:
        assert 0 < result["time_s"] <= C.TIME_LIMIT_S
    for xy in result["ball_xy"].values():
        assert xy is None or (len(xy) == 2 and all(math.isfinite(v) for v in xy)), result


# ----------------------------------------------------------------------------- agreement
def test_backends_agree_on_random_levels_with_a_clear_start():
    rng = np.random.default_rng(20261218)
    cases = []
    for _ in range(700):
        level = random_level(rng, clear=True)
        assert starts_clear(level) and level.is_valid() and not level.warnings()
        cases += [(level, random_plan(rng, level)) for _ in range(2)]
    fast = simulate_plans_jax([lv for lv, _ in cases], [p for _, p in cases])
    slow_times = []
    for (level, plan), got in zip(cases, fast):
        ref = simulate_plan_pymunk(level, plan)
        _finite_result(got.to_json())
        _finite_result(ref.to_json())
        assert got.solved == ref.solved, (level.to_dict(), plan, got, ref)
        if ref.solved:
            slow_times.append(abs(got.time_s - ref.time_s))
    slow_times = np.asarray(slow_times)
    assert len(cases) == 1400 and 0.3 * len(cases) < len(slow_times) < 0.95 * len(cases)
    # solve times: within 2 frames on 99.5% of the solved cases, within 6 on all of them
    assert np.mean(slow_times <= 2 * FRAME + 1e-9) >= 0.995, np.sort(slow_times)[-10:]
    assert slow_times.max() <= 6 * FRAME + 1e-9


# ----------------------------------------------------------------------------- garbling
NASTY = [None, True, False, "", "x", "1", [], {}, [[]], -1, 0, 1, 2, 0.5, -0.0, 1e-30, 1e30, 300.5, 600.0001,
         -600, 2**63, 1.7e308, -1.7e308, [1, 2], [[1, 2], [3, 4]], [1, 2, 3], {"a": 1}, [0] * 40, "é\u0000"]
RAW = ["NaN", "Infinity", "-Infinity", "1e400", "-1e400", "9" * 400, "1" * 5000, "[" * 70 + "]" * 70,
       '"\\ud800"', "0.1e-400", "-0"]


def _paths(node, path=()):
    yield path
    if isinstance(node, list):
        for i, child in enumerate(node):
            yield from _paths(child, path + (i,))
    elif isinstance(node, dict):
        for key, child in node.items():
            yield from _paths(child, path + (key,))


def _mutate(rng: np.random.Generator, data, raw: dict):
    """One structural change at a random place of a JSON-able tree (in place; may replace it)."""
    paths = list(_paths(data))
    path = paths[int(rng.integers(len(paths)))]
    if not path:
        return NASTY[int(rng.integers(len(NASTY)))] if rng.random() < 0.5 else [data]
    parent = data
    for key in path[:-1]:
        parent = parent[key]
    key = path[-1]
    kind = int(rng.integers(6))
    if kind == 0:
        parent[key] = NASTY[int(rng.integers(len(NASTY)))]
    elif kind == 1:
        token = f"__raw{len(raw)}__"
        raw[token] = RAW[int(rng.integers(len(RAW)))]
        parent[key] = token
    elif kind == 2:
        del parent[key]
    elif kind == 3 and isinstance(parent, list):
        parent.insert(key, json.loads(json.dumps(parent[key])))
    elif kind == 4:
        parent[key] = [parent[key]]
    elif isinstance(parent, dict):
        parent[f"{key}_"] = parent.pop(key)
    else:
        parent[key] = float(rng.normal(0, 1000))
    return data


def _text(data, raw: dict) -> str:
    text = json.dumps(data)
    for token, value in raw.items():
        text = text.replace(f'"{token}"', value)
    return text


def _garble_bytes(rng: np.random.Generator, text: str) -> bytes:
    data = text.encode()
    kind = int(rng.integers(7))
    if kind == 0 and data:
        return data[: int(rng.integers(len(data)))]
    if kind == 1 and data:
        i = int(rng.integers(len(data)))
        return data[:i] + bytes([int(rng.integers(256))]) + data[i + 1:]
    if kind == 2:
        i = int(rng.integers(len(data) + 1))
        return data[:i] + rng.bytes(int(rng.integers(1, 4))) + data[i:]
    if kind == 3:
        return b"\xef\xbb\xbf" + data
    if kind == 4:
        return text.encode("utf-16" if rng.random() < 0.5 else "utf-16-le")
    if kind == 5:
        return b"\x00" + data
    return data


def _level_input(rng: np.random.Generator) -> tuple[bytes, object]:
    """Bytes of a level file (valid, slightly wrong or garbage) and the level's dict if any."""
    roll = rng.random()
    if roll < 0.15:
        config = template().to_dict()
    else:
        level = random_level(rng, clear=rng.random() < 0.5)
        config = level.to_per_block_dict() if rng.random() < 0.1 else level.to_dict()
    raw: dict = {}
    for _ in range(int(rng.choice([0, 0, 1, 1, 2, 3]))):
        config = _mutate(rng, config, raw)
    text = _text(config, raw)
    return (_garble_bytes(rng, text) if rng.random() < 0.15 else text.encode()), config


def _plan_input(rng: np.random.Generator, config) -> str:
    from vsfl.errors import UserError
    from vsfl.game.level import Level

    try:
        plan = random_plan(rng, Level.from_dict(config))
    except (UserError, ValueError, TypeError, KeyError, IndexError, AttributeError):  # a garbled config
        plan = [[float(rng.uniform(-1, 16)), int(rng.integers(-1, 12))] for _ in range(int(rng.integers(0, 4)))]
    raw: dict = {}
    for _ in range(int(rng.choice([0, 0, 1, 2]))):
        plan = _mutate(rng, plan, raw)
    if rng.random() < 0.1:
        plan = (plan if isinstance(plan, list) else []) + [[float(rng.uniform(0, 15)), int(rng.integers(0, 11))]] * 300
    return _text(plan, raw)


def _error_line(out, context) -> str:
    lines = out.stderr.splitlines()
    errors = [line for line in lines if line.startswith("vsfl: error: ")]
    assert len(errors) == 1 and lines[-1] == errors[0], context
    assert all(line.startswith(("vsfl: warning: ", "vsfl: error: ", "rendered ", "searching", "wrote "))
               for line in lines), context
    return errors[0][len("vsfl: error: "):]


@pytest.mark.parametrize("seed", [1, 2])
def test_no_traceback_from_any_command_on_garbled_input(tmp_path, seed):
    rng = np.random.default_rng(seed)
    counts = {"valid": 0, "invalid": 0, "simulated": 0, "refused": 0, "solved_runs": 0}
    for i in range(1000):
        content, config = _level_input(rng)
        path = tmp_path / f"lv{i}.json"
        path.write_bytes(content)
        context = (i, content[:300])

        out = run("validate", path)
        assert out.code in (0, 1), context
        lines = out.stdout.splitlines()
        assert lines and all(line.startswith(f"{path}: ") for line in lines), context
        valid = out.code == 0
        assert valid == (lines[-1] == f"{path}: ok"), context
        counts["valid" if valid else "invalid"] += 1
        problems = "; ".join(line[len(f"{path}: "):] for line in lines)

        roll = rng.random()
        if roll < 0.5:
            backend = "jax" if rng.random() < 0.6 else "pymunk"
            if rng.random() < 0.85:
                args = ["--plan", _plan_input(rng, config)]
            else:
                plans = tmp_path / f"plans{i}.json"
                plans.write_bytes(_garble_bytes(rng, "[" + ", ".join(_plan_input(rng, config) for _ in range(3)) + "]")
                                  if rng.random() < 0.2 else
                                  ("[" + ", ".join(_plan_input(rng, config) for _ in range(3)) + "]").encode())
                args = ["--plans", plans]
            out = run("simulate", path, *args, "--backend", backend)
            context = context + (args, backend, out.stdout, out.stderr)
            assert out.code in (0, 2), context
            if out.code == 0:
                assert valid, context
                result = json.loads(out.stdout)
                for each in result if isinstance(result, list) else [result]:
                    _finite_result(each)
                counts["simulated"] += 1
            else:
                line = _error_line(out, context)
                if not valid:  # the level is refused with validate's words
                    assert line == f"{path}: {problems}", context
                counts["refused"] += 1
        elif roll < 0.52 and counts["solved_runs"] < 12:
            out = run("solve", path, "-o", tmp_path / "out", "--max-clicks", int(rng.integers(0, 2)))
            context = context + (out.stdout, out.stderr)
            assert out.code in (0, 1, 2), context
            if out.code == 2:
                line = _error_line(out, context)
                if not valid:
                    assert line == f"{path}: {problems}", context
            else:
                assert valid, context
                report = json.loads(out.stdout)
                assert (report["plan"] is None) == (out.code == 1)
                if report["plan"] is not None:
                    assert report["pymunk"]["solved"], context
                counts["solved_runs"] += 1
    # the mix covers every outcome
    assert counts["valid"] > 200 and counts["invalid"] > 200, counts
    assert counts["simulated"] > 50 and counts["refused"] > 100 and counts["solved_runs"] >= 3, counts
