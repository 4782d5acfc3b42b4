"""The valid ranges of a level (docs/input.md, "Valid ranges"): every reader refuses a level
outside them with the same one-line message naming the field (`Level.check`, `from_level`,
`vsfl validate`, `vsfl simulate` on both backends, `vsfl solve`); the bounds themselves are
accepted; a ball that starts overlapping a block is a warning everywhere; every shipped suite
and pool still loads; `solve` reports only plans that pymunk confirms."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from cli_inprocess import run

from vsfl.game.builtin import template
from vsfl.game.level import (
    MAX_BALL_RADIUS,
    MIN_BALL_RADIUS,
    MIN_BLOCK_LENGTH,
    InvalidLevel,
    Level,
)
from vsfl.game.level_arrays import from_level
from vsfl.game.plans import simulate_plan_pymunk, simulate_plans_jax
from vsfl.generators.geometry import is_valid


def with_ball(r: float, x: float = 120.0, y: float = 120.0) -> dict:
    config = template().to_dict()
    config["ball"] = [[x, y, r]]
    return config


def with_block(index: int, a, b) -> dict:
    config = template().to_dict()
    config["block"][index] = [list(a), list(b)]
    return config


OUT_OF_RANGE = {
    "radius_1e-30": (with_ball(1e-30), "ball[0][2]: radius 1e-30 is outside [1, 300] px"),
    "radius_0.99": (with_ball(0.99), "ball[0][2]: radius 0.99 is outside [1, 300] px"),
    "radius_0": (with_ball(0.0), "ball[0][2]: radius 0 is outside [1, 300] px"),
    "radius_negative": (with_ball(-5.0), "ball[0][2]: radius -5 is outside [1, 300] px"),
    "radius_300.5": (with_ball(300.5), "ball[0][2]: radius 300.5 is outside [1, 300] px"),
    "radius_1e30": (with_ball(1e30), "ball[0][2]: radius 1e+30 is outside [1, 300] px"),
    "block_0.5px": (with_block(4, (500.0, 300.0), (500.0, 300.5)), "block[4]: length 0.5 px is below the minimum 1 px"),
    "block_1e-9px": (with_block(4, (500.0, 300.0), (500.0, 300.000000001)), "block[4]: length 1e-09 px is below the minimum 1 px"),
    "block_zero": (with_block(4, (500.0, 300.0), (500.0, 300.0)), "block[4]: both end points are the same (zero length)"),
    "block_outside": (with_block(4, (500.0, 300.0), (600.01, 300.0)), "block[4][1][0]: 600.01 is outside the world [0, 600]"),
    "ball_outside": (with_ball(20.0, x=-0.5), "ball[0][0]: -0.5 is outside the world [0, 600]"),
}


def test_the_bounds_are_what_the_docs_say():
    assert (MIN_BALL_RADIUS, MAX_BALL_RADIUS, MIN_BLOCK_LENGTH) == (1.0, 300.0, 1.0)
    text = (Path(__file__).parents[1] / "docs" / "input.md").read_text()
    assert "## Valid ranges" in text
    for needle in ("`ball[i][2]`", "[1, 300]", "at least 1 px", "starts overlapping"):
        assert needle in text


@pytest.mark.parametrize("name", sorted(OUT_OF_RANGE))
def test_library_refuses_with_one_message(name):
    config, message = OUT_OF_RANGE[name]
    level = Level.from_dict(config)
    assert message in [str(p) for p in level.validate()]
    with pytest.raises(InvalidLevel, match=_escape(message)):
        level.check()
    with pytest.raises(InvalidLevel, match=_escape(message)):
        from_level(level)
    with pytest.raises(InvalidLevel, match=_escape(message)):
        simulate_plan_pymunk(level, [])


def _escape(text: str) -> str:
    import re

    return re.escape(text)


@pytest.mark.parametrize("name", sorted(OUT_OF_RANGE))
def test_every_command_refuses_with_the_same_line(tmp_path, name):
    config, message = OUT_OF_RANGE[name]
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(config))
    out = run("validate", path)
    assert out.code == 1 and out.stdout == f"{path}: {message}\n"
    for args in (["simulate", path, "--plan", "[]", "--backend", "jax"],
                 ["simulate", path, "--plan", "[]", "--backend", "pymunk"],
                 ["solve", path, "-o", tmp_path / "out", "--max-clicks", "0"]):
        out = run(*args)
        assert out.code == 2, (args, out)
        assert out.stderr == f"vsfl: error: {path}: {message}\n", args
        assert out.stdout == ""


@pytest.mark.parametrize("config", [with_ball(MIN_BALL_RADIUS), with_ball(MAX_BALL_RADIUS, x=300.0, y=300.0),
                                    with_block(4, (500.0, 300.0), (500.0, 301.0)),
                                    with_block(4, (0.0, 0.0), (600.0, 600.0))],
                         ids=["radius_1", "radius_300", "block_1px", "block_diagonal"])
def test_the_bounds_are_accepted(config):
    level = Level.from_dict(config).check()
    from_level(level)
    assert bool(is_valid(from_level(level)))


def test_the_jittable_validity_mask_agrees():
    arrays = from_level(template())
    assert bool(is_valid(arrays))
    assert not bool(is_valid(arrays.replace(ball=arrays.ball.at[2].set(0.99))))
    assert not bool(is_valid(arrays.replace(ball=arrays.ball.at[2].set(300.5))))
    short = arrays.block_b.at[4].set(arrays.block_a[4] + 0.5)
    assert not bool(is_valid(arrays.replace(block_b=short)))


def _overlapping() -> dict:
    return with_ball(20.0, x=160.0, y=115.0)  # the ball's centre is on block 1


OVERLAP_WARNING = ("ball[0]: starts overlapping block 1 by 30.00 px; the jax and pymunk backends may disagree "
                   "on this level")


def test_an_overlapping_start_is_a_warning_everywhere(tmp_path):
    level = Level.from_dict(_overlapping()).check()  # valid
    assert [str(w) for w in level.warnings()] == [OVERLAP_WARNING]
    assert template().warnings() == []
    resting = Level.from_dict(with_ball(20.0, x=450.0, y=370.05))  # 0.05 px into the floor: a resting contact
    assert resting.check().warnings() == []
    path = tmp_path / "overlap.json"
    path.write_text(json.dumps(_overlapping()))
    out = run("validate", path)
    assert out.code == 0 and out.stdout == f"{path}: warning: {OVERLAP_WARNING}\n{path}: ok\n"
    for backend in ("jax", "pymunk"):
        out = run("simulate", path, "--plan", "[[0.5, 0]]", "--backend", backend)
        assert out.code == 0 and out.stderr == f"vsfl: warning: {path}: {OVERLAP_WARNING}\n"
        assert json.loads(out.stdout)["solved"] in (True, False)
    out = run("solve", path, "-o", tmp_path / "out", "--max-clicks", "0")
    assert out.stderr.startswith(f"vsfl: warning: {path}: {OVERLAP_WARNING}\n")


def test_several_overlaps_are_one_line():
    config = with_ball(300.0, x=300.0, y=300.0)
    (warning,) = Level.from_dict(config).check().warnings()
    assert warning.field == "ball[0]" and "(and 7 other blocks)" in warning.message


def test_every_shipped_suite_and_pool_still_loads():
    from vsfl.generators.suites import list_suites, load_suite
    from vsfl.generators.vlm.pool import load_pool

    pools = sorted((Path(__file__).parents[1] / "src" / "vsfl" / "data" / "pools").glob("*.jsonl"))
    assert len(pools) >= 3
    for pool in pools:
        assert load_pool(pool)
    for info in list_suites():
        if info.present:
            assert load_suite(info.name)


def test_solve_reports_only_plans_pymunk_confirms(tmp_path, monkeypatch):
    from vsfl.experiments import solve

    path = tmp_path / "hole_hard.json"
    template().save(path)
    real = solve.simulate_plan_pymunk
    first = solve.search_solution(template(), 2)
    assert first.plan == [[0.0, 1], [3.2, 0]] and first.rejected_by_pymunk == 0

    def refuse(plans):
        def reference(level, plan):
            result = real(level, plan)
            return result if plan not in plans else type(result)(False, None, result.ball_xy)
        return reference

    monkeypatch.setattr(solve, "simulate_plan_pymunk", refuse([first.plan]))
    second = solve.search_solution(template(), 2)
    assert second.rejected_by_pymunk == 1 and second.plan != first.plan and second.reference.solved
    assert simulate_plans_jax(template(), [second.plan])[0].time_s >= first.result.time_s

    monkeypatch.setattr(solve, "simulate_plan_pymunk", lambda level, plan: type(first.reference)(False, None, {}))
    out = run("solve", path, "-o", tmp_path / "out", "--max-clicks", "2")
    assert out.code == 1
    report = json.loads(out.stdout)
    assert report["plan"] is None and report["rejected_by_pymunk"] == solve.CONFIRM
    assert out.stderr.strip().splitlines()[-1] == (
        f"vsfl: warning: {path}: {solve.CONFIRM} plan(s) that solve the level on the jax backend do not solve "
        "it on pymunk; they are not reported")
