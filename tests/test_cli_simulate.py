"""`vsfl simulate`, `vsfl solve`, `vsfl demo` through the real entry point."""

import json
import subprocess
import sys

import pytest

from vsfl.game.builtin import template

VSFL = [sys.executable, "-m", "vsfl.cli"]


def run(*args, cwd=None):
    return subprocess.run([*VSFL, *args], check=False, capture_output=True, text=True, cwd=cwd, timeout=600)


@pytest.fixture(scope="module")
def level_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("lv") / "hole_hard.json"
    template().save(path)
    return path


@pytest.mark.parametrize("backend", ["jax", "pymunk"])
def test_simulate_prints_one_json_object(level_file, backend):
    out = run("simulate", str(level_file), "--plan", "[[0.5, 1], [3.3, 0]]", "--backend", backend)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["solved"] is True
    assert result["time_s"] == pytest.approx(6.25)
    assert set(result["ball_xy"]) == {"1", "2", "3", "5"}
    assert result["ball_xy"]["1"] == pytest.approx([126.287, 125.116], abs=0.01)


def test_simulate_plans_file_keeps_order_and_nulls_after_solving(level_file, tmp_path):
    plans = tmp_path / "plans.json"
    plans.write_text(json.dumps([[], [[0.0, 1], [0.0, 0]], [[0.5, 1], [3.3, 0]]]))
    out = run("simulate", str(level_file), "--plans", str(plans))
    assert out.returncode == 0, out.stderr
    results = json.loads(out.stdout)
    assert [r["solved"] for r in results] == [False, False, True]
    assert results[0]["time_s"] is None
    assert results[2]["ball_xy"]["5"] is not None  # solved at 6.25 s


@pytest.mark.parametrize(
    "plan, message",
    [
        ("[[0.5, 8]]", "unknown block 8"),
        ("[[0.5, 3]]", "block 3 is fixed"),
        ("[[-0.1, 1]]", "negative"),
        ("[[0.5]]", "expected [time_s, block_index]"),
        ("[[0.5, 1]", "--plan: json: Expecting ',' delimiter at line 1 column 10"),
        ('{"a": 1}', "expected a list"),
        # numbers a float cannot hold and nesting past the limit: refused by the one reader (each
        # case is tested in process by tests/test_jsonfile.py; here in the slow tier)
        *(pytest.param(plan, message, marks=pytest.mark.slow) for plan, message in [
            ("[[0.5, " + "9" * 400 + "]]", "--plan: [0][1]: number out of range"),
            ("[[" + "1" * 5000 + ", 1]]", "--plan: [0][0]: number out of range"),
            ("[[1e400, 1]]", "--plan: [0][0]: number out of range"),
            ("[[NaN, 1]]", "--plan: [0][0]: NaN is not a finite number"),
            ("[[0.5, Infinity]]", "--plan: [0][1]: Infinity is not a finite number"),
            ("[" * 100_000, "--plan: json: nested deeper than 64"),  # (an argument holds at most 128 KiB)
        ]),
    ],
)
def test_simulate_rejects_bad_plans_with_one_line(level_file, plan, message):
    out = run("simulate", str(level_file), "--plan", plan)
    assert out.returncode == 2
    assert message in out.stderr
    assert out.stderr.count("\n") == 1 and "Traceback" not in out.stderr


@pytest.mark.slow
def test_simulate_bad_files(tmp_path):
    out = run("simulate", str(tmp_path / "missing.json"), "--plan", "[]")
    assert out.returncode == 2 and "missing.json: file: no such file" in out.stderr
    bad = tmp_path / "bad.json"
    bad.write_text('{"block": [], "ball": [[100, 100, -1]], "eli": [0], "dynamic": [1]}')
    out = run("simulate", str(bad), "--plan", "[]")
    assert out.returncode == 2 and "ball[0][2]" in out.stderr
    two = tmp_path / "two.json"
    two.write_text('{"block": [], "ball": [[100, 100, 5], [200, 100, 5]], "eli": [0, 0], "dynamic": [1, 1]}')
    out = run("simulate", str(two), "--plan", "[]")
    assert out.returncode == 2 and "--backend pymunk" in out.stderr
    ok = run("simulate", str(two), "--plan", "[]", "--backend", "pymunk")
    assert ok.returncode == 0 and json.loads(ok.stdout)["solved"] is True  # nothing holds the balls


@pytest.mark.slow
def test_demo_finds_a_plan_and_writes_png_gif_json(tmp_path):
    out = run("demo", "-o", str(tmp_path), "--no-train")  # training: tests/test_cli_learning.py
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert set(result) == {"solve"}
    report = result["solve"]
    assert report["plan"] and report["jax"]["solved"] and report["pymunk"]["solved"]
    assert len(report["plan"]) == 2  # the template needs both clicks
    for name in ("hole_hard.png", "hole_hard_solution.gif", "hole_hard_solution.json"):
        assert (tmp_path / name).stat().st_size > 0


def _one_line_error(out) -> str:
    assert out.returncode == 2, out.stdout + out.stderr
    assert "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    return lines[0]


BAD_LEVELS = {
    "huge_int": (('{"block": [[[1, ' + "9" * 400 + '], [2, 3]]], "ball": [[5, 6, 7]], "eli": [0, 0]}').encode(),
                 "block[0][0][1]: number out of range"),
    "nan": (b'{"block": [[[1, 2], [2, 3]]], "ball": [[NaN, 6, 7]], "eli": [0, 0]}',
            "ball[0][0]: NaN is not a finite number"),
    "deep": (b"[" * 100_000 + b"]" * 100_000, "json: nested deeper than 64"),
    "utf16": (template().to_json().encode("utf-16"), "file: UTF-16 text"),
    "latin1": ('{"block": "\u00e9"}'.encode("latin-1"), "file: not UTF-8 text (byte 11)"),
}


@pytest.mark.parametrize("command", ["simulate", "solve"])
# one bad file in the fast tier; the others, one subprocess start each, in the slow tier
@pytest.mark.parametrize("name", [name if name == "deep" else pytest.param(name, marks=pytest.mark.slow)
                                  for name in sorted(BAD_LEVELS)])
def test_simulate_and_solve_read_level_files_like_validate(tmp_path, command, name):
    content, needle = BAD_LEVELS[name]
    path = tmp_path / f"{name}.json"
    path.write_bytes(content)
    extra = ["--plan", "[]"] if command == "simulate" else ["-o", str(tmp_path / "out")]
    line = _one_line_error(run(command, str(path), *extra))
    assert line.startswith(f"vsfl: error: {path}: {needle}"), line
    validate = run("validate", str(path))  # the same reader, the same words
    assert validate.returncode == 1 and validate.stdout.startswith(f"{path}: {needle}")


def test_simulate_accepts_a_utf8_bom_in_level_and_plans_files(tmp_path):
    level = tmp_path / "bom.json"
    level.write_bytes(b"\xef\xbb\xbf" + template().to_json().encode())
    plans = tmp_path / "plans.json"
    plans.write_bytes(b"\xef\xbb\xbf" + json.dumps([[[0.5, 1], [3.3, 0]]]).encode())
    out = run("simulate", str(level), "--plans", str(plans), "--backend", "pymunk")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)[0]["solved"] is True


@pytest.mark.parametrize(
    "content, needle",
    [
        pytest.param(json.dumps([[[0.5, 1]]]).encode("utf-16"), "file: UTF-16 text", id="utf16"),
        pytest.param(b"[[[0.5, 1]]" + b"[" * 100_000, "json: nested deeper than 64", id="deep", marks=pytest.mark.slow),
        pytest.param(b"[[[0.5, 1e999]]]", "[0][0][1]: number out of range", id="huge_float", marks=pytest.mark.slow),
        pytest.param(b"\xff[]", "file: not UTF-8 text (byte 0)", id="latin1", marks=pytest.mark.slow),
    ],
)
def test_simulate_bad_plans_file_is_one_line(level_file, tmp_path, content, needle):
    plans = tmp_path / "plans.json"
    plans.write_bytes(content)
    line = _one_line_error(run("simulate", str(level_file), "--plans", str(plans)))
    assert line.startswith(f"vsfl: error: {plans}: {needle}"), line


def test_simulate_long_plan_and_plans_file_errors_name_the_plan(level_file, tmp_path):
    # 300 clicks (most on blocks already removed) run like the 2 that matter, on both backends
    plan = [[0.5, 1], [3.3, 0]] + [[round(4 + i / 60, 4), i % 2] for i in range(300)]
    for backend in ("jax", "pymunk"):
        out = run("simulate", str(level_file), "--plan", json.dumps(plan), "--backend", backend)
        assert out.returncode == 0, out.stderr
        assert json.loads(out.stdout)["time_s"] == pytest.approx(6.25)
    plans = tmp_path / "plans.json"
    plans.write_text(json.dumps([[[0.5, 1]], [[0.5, 1], [0.7, 3]]]))
    line = _one_line_error(run("simulate", str(level_file), "--plans", str(plans)))
    assert line == f"vsfl: error: {plans}: plan 1: plan[1]: block 3 is fixed (not eliminable)"
