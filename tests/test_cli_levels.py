"""`vsfl validate` and `vsfl render` through the real entry point, in a subprocess: good
files, every kind of bad input (missing, unreadable, not JSON, wrong structure, each
validation error), output formats and exit codes."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from vsfl.game.builtin import template

REFERENCE_PNG = Path(__file__).parent / "data" / "hole_hard_reference.png"
VSFL = [sys.executable, "-m", "vsfl.cli"]


def run(*args: str | Path, cwd: Path | None = None, command: list[str] = VSFL) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONWARNINGS="ignore", COLUMNS="200")
    return subprocess.run([*command, *map(str, args)],
                          check=False, capture_output=True, text=True, cwd=cwd, env=env, timeout=120)


def assert_no_traceback(result: subprocess.CompletedProcess) -> None:
    assert "Traceback" not in result.stdout + result.stderr, result.stderr


def template_dict() -> dict:
    return template().to_dict()


def with_changes(**changes) -> dict:
    config = template_dict()
    config.update(changes)
    return config


def replace_block(index: int, block) -> dict:
    config = template_dict()
    config["block"][index] = block
    return config


# Every kind of problem, with the field its line must name. Values are JSON-able dicts
# (written with json.dumps) or raw text (written as is).
BAD_FILES: dict[str, tuple[object, str]] = {
    # --- not JSON at all
    "syntax": ('{"block": [\n  [[1, 2], [3, 4]],,\n]}', "json: Expecting value at line 2 column 20"),
    "empty": ("", "json: Expecting value at line 1 column 1"),
    "truncated": ('{"block": [', "json: Expecting value at line 1 column 12"),
    # --- the wrong structure (LevelFormatError)
    "top_list": ([1, 2, 3], "level: expected a JSON object, got list"),
    "no_ball": ({"block": [], "eli": [], "dynamic": []}, "ball: missing"),
    "no_block": ({"ball": [[1, 2, 3]], "eli": [0], "dynamic": [1]}, "block: missing"),
    "no_eli": ({"block": [[[1, 2], [3, 4]]], "ball": [[5, 6, 7]]}, "eli: missing"),
    "unknown_field": (with_changes(colour="red"), "colour: unknown field"),
    "string_coordinate": (
        replace_block(2, [["100", 400.0], [250.0, 400.0]]),
        "block[2][0][0]: expected a number, got str",
    ),
    "short_point": (replace_block(3, [[350.0], [500.0, 400.0]]), "block[3][0]: expected 2 entries, got 1"),
    "block_not_list": (replace_block(0, 7), "block[0]: expected a list, got int"),
    "ball_two_numbers": (with_changes(ball=[[120.0, 120.0]]), "ball[0]: expected 3 entries, got 2"),
    "bool_coordinate": (with_changes(ball=[[True, 120.0, 20.0]]), "ball[0][0]: expected a number, got bool"),
    "flag_half": (with_changes(eli=[0.5] + [0] * 8), "eli[0]: expected 0 or 1, got float 0.5"),
    "joint_float": (with_changes(joint=[[0.5, 8]]), "joint[0][0]: expected an integer index"),
    "mixed_forms": (
        {"block": [[[[1, 2], [3, 4]], 1], [[1, 2], [3, 4]]], "ball": [[5, 6, 7]]},
        "block[1]: mixes the per-block form with plain end points",
    ),
    # --- well formed but invalid (Level.validate)
    "zero_balls": (
        {"block": [[[1, 2], [3, 4]]], "ball": [], "eli": [0], "dynamic": [0]},
        "ball: a level needs at least one ball",
    ),
    "too_many_objects": (
        {
            "block": [[[10, 10 + 20 * k], [100, 10 + 20 * k]] for k in range(12)],
            "ball": [[300, 300, 10]],
            "eli": [0] * 13,
            "dynamic": [0] * 12 + [1],
        },
        "block: 13 objects (blocks + balls); at most 12",
    ),
    "outside_world": (
        replace_block(2, [[100.0, 400.0], [650.0, 400.0]]),
        "block[2][1][0]: 650 is outside the world [0, 600]",
    ),
    "negative_coordinate": (
        replace_block(5, [[250.0, -3.0], [250.0, 380.0]]),
        "block[5][0][1]: -3 is outside the world",
    ),
    "not_finite": (
        '{"block": [[[NaN, 1], [2, 3]]], "ball": [[5, 6, 7]], "eli": [0, 0], "dynamic": [0, 1]}',
        "block[0][0][0]: NaN is not a finite number",
    ),
    # --- numbers a float cannot hold, refused by the reader (vsfl.game.jsonfile)
    "huge_int": (
        '{"block": [[[1, ' + "9" * 400 + '], [2, 3]]], "ball": [[5, 6, 7]], "eli": [0, 0], "dynamic": [0, 1]}',
        "block[0][0][1]: number out of range",
    ),
    "huger_int": (  # beyond Python's 4300-digit int limit
        '{"block": [[[1, 2], [2, 3]]], "ball": [[5, 6, -' + "1" * 5000 + ']], "eli": [0, 0], "dynamic": [0, 1]}',
        "ball[0][2]: number out of range",
    ),
    "huge_float": (
        '{"block": [[[1, 2], [2, 3]]], "ball": [[1e400, 6, 7]], "eli": [0, 0], "dynamic": [0, 1]}',
        "ball[0][0]: number out of range",
    ),
    "infinity": (
        '{"block": [[[1, 2], [2, 3]]], "ball": [[5, -Infinity, 7]], "eli": [0, 0], "dynamic": [0, 1]}',
        "ball[0][1]: -Infinity is not a finite number",
    ),
    "huge_flag": ('{"block": [[[1, 2], [2, 3]]], "ball": [[5, 6, 7]], "eli": [0, ' + "1" * 400 + "]}",
                  "eli[1]: number out of range"),
    "huge_joint": (with_changes(joint=[[0, 10**400]]), "joint[0][1]: number out of range"),
    # --- nesting that would exhaust Python's recursion limit
    "deep": ("[" * 100_000 + "]" * 100_000, "json: nested deeper than 64"),
    "deep_object": ('{"block": ' + '{"a": ' * 100_000 + "1" + "}" * 100_001, "json: nested deeper than 64"),
    "zero_length": (replace_block(4, [[500.0, 300.0], [500.0, 300.0]]), "block[4]: both end points are the same"),
    "ball_outside": (with_changes(ball=[[120.0, 601.0, 20.0]]), "ball[0][1]: 601 is outside the world"),
    "ball_radius_zero": (with_changes(ball=[[120.0, 120.0, 0.0]]), "ball[0][2]: radius 0 is outside [1, 300] px"),
    "ball_radius_huge": (
        with_changes(ball=[[120.0, 120.0, 400.0]]),
        "ball[0][2]: radius 400 is outside [1, 300] px",
    ),
    "eli_length": (with_changes(eli=[1, 1, 0]), "eli: has 3 entries; expected 9"),
    "dynamic_length": (with_changes(dynamic=[0, 1]), "dynamic: has 2 entries; expected 9"),
    "flag_two": (with_changes(eli=[2] + [0] * 8), "eli[0]: must be 0 or 1, got 2"),
    "eliminable_ball": (with_changes(eli=[0] * 8 + [1]), "eli[8]: ball 0 cannot be eliminable"),
    "eliminable_dynamic": (
        with_changes(eli=[1] + [0] * 8, dynamic=[1] + [0] * 7 + [1]),
        "eli[0]: block 0 is dynamic; only static blocks can be eliminable",
    ),
    "static_ball": (with_changes(dynamic=[0] * 9), "dynamic[8]: ball 0 must be dynamic"),
    "too_many_eliminable": (with_changes(eli=[1] * 7 + [0, 0]), "eli: 7 eliminable blocks; at most 6"),
    "joint_out_of_range": (with_changes(joint=[[0, 9]]), "joint[0][1]: index 9 is out of range [0, 9)"),
    "spring_to_itself": (with_changes(spring=[[3, 3]]), "spring[0]: connects object 3 to itself"),
}


ENCODED = {"utf16": "utf-16", "utf16_no_bom": "utf-16-le", "utf32": "utf-32"}
"""The template level in encodings other than UTF-8: refused, naming the file."""
ENCODED_NEEDLES = {"utf16": "file: UTF-16 text", "utf16_no_bom": "file: NUL byte", "utf32": "file: UTF-32 text"}


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("bad_levels")
    paths = {}
    for name, (content, _) in BAD_FILES.items():
        path = folder / f"{name}.json"
        path.write_text(content if isinstance(content, str) else json.dumps(content))
        paths[name] = path
    (folder / "latin1.json").write_bytes('{"block": "é"}'.encode("latin-1"))
    paths["latin1"] = folder / "latin1.json"
    for name, encoding in ENCODED.items():
        (folder / f"{name}.json").write_bytes(json.dumps(template_dict()).encode(encoding))
        paths[name] = folder / f"{name}.json"
    paths["missing"] = folder / "missing.json"
    (folder / "a_folder.json").mkdir()
    paths["a_folder"] = folder / "a_folder.json"
    return paths


@pytest.fixture(scope="module")
def good_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("good") / "hole_hard.json"
    template().save(path)
    return path


# ----------------------------------------------------------------------------- validate
def test_validate_good_files_exit_0(good_file, tmp_path):
    per_block = tmp_path / "per_block.json"
    per_block.write_text(json.dumps(template().to_per_block_dict()))
    result = run("validate", good_file, per_block)
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.splitlines() == [f"{good_file}: ok", f"{per_block}: ok"]
    assert result.stderr == ""


def test_validate_names_every_problem_with_its_field(bad_files, good_file):
    expected = {name: needle for name, (_, needle) in BAD_FILES.items()}
    expected.update(ENCODED_NEEDLES)
    expected.update(
        {
            "latin1": "file: not UTF-8 text",
            "missing": "file: no such file",
            "a_folder": "file: is a directory",
        }
    )
    result = run("validate", good_file, *bad_files.values())
    assert result.returncode == 1
    assert_no_traceback(result)
    lines = result.stdout.splitlines()
    assert lines[0] == f"{good_file}: ok"
    by_file: dict[str, list[str]] = {}
    for line in lines[1:]:
        path = next(str(p) for p in bad_files.values() if line.startswith(f"{p}: "))
        by_file.setdefault(path, []).append(line[len(path) + 2 :])
    for name, needle in expected.items():
        problems = by_file.get(str(bad_files[name]), [])
        assert problems, f"{name}: no line"
        assert any(needle in p for p in problems), f"{name}: {problems}"
        for problem in problems:  # "<field>: <what is wrong>", one line each
            field, _, message = problem.partition(": ")
            assert field and message and " " not in field, problem


def test_validate_accepts_a_utf8_bom(tmp_path):
    path = tmp_path / "bom.json"
    path.write_bytes(b"\xef\xbb\xbf" + template().to_json().encode())
    result = run("validate", path)
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.strip() == f"{path}: ok"


def test_validate_lists_each_problem_of_a_file_on_its_own_line(tmp_path):
    config = template_dict()
    config["block"][0] = [[-5.0, 150.0], [330.0, 700.0]]
    config["ball"] = [[120.0, 120.0, -1.0]]
    config["joint"] = [[0, 12]]
    path = tmp_path / "many.json"
    path.write_text(json.dumps(config))
    result = run("validate", path)
    assert result.returncode == 1
    assert result.stdout.splitlines() == [
        f"{path}: block[0][0][0]: -5 is outside the world [0, 600]",
        f"{path}: block[0][1][1]: 700 is outside the world [0, 600]",
        f"{path}: ball[0][2]: radius -1 is outside [1, 300] px",
        f"{path}: joint[0][1]: index 12 is out of range [0, 9)",
    ]


def test_validate_needs_a_file():
    result = run("validate")
    assert result.returncode == 2
    assert "Missing argument" in result.stderr


def test_installed_console_script_runs_validate(good_file):
    script = Path(sys.executable).with_name("vsfl")
    if not script.exists():
        script = shutil.which("vsfl")
    if script is None:
        pytest.skip("the vsfl console script is not installed")
    result = run("validate", good_file, command=[str(script)])
    assert result.returncode == 0 and result.stdout.strip() == f"{good_file}: ok"


# ----------------------------------------------------------------------------- render
def test_render_draws_the_reference_picture(good_file, tmp_path):
    out = tmp_path / "pictures" / "hole_hard.png"
    result = run("render", good_file, "-o", out)
    assert result.returncode == 0, result.stderr
    assert str(out) in result.stdout
    mine = np.asarray(Image.open(out).convert("RGB"))
    reference = np.asarray(Image.open(REFERENCE_PNG).convert("RGB"))
    assert np.array_equal(mine, reference)


def test_render_size_and_default_output(good_file, tmp_path):
    level = tmp_path / "level.json"
    shutil.copy(good_file, level)
    result = run("render", level, "--size", "150")
    assert result.returncode == 0, result.stderr
    assert Image.open(tmp_path / "level.png").size == (150, 150)


@pytest.mark.parametrize(
    "name, needle",
    [
        ("missing", "file: no such file"),
        ("syntax", "json: Expecting value at line 2 column 20"),
        ("string_coordinate", "block[2][0][0]: expected a number, got str"),
        ("outside_world", "block[2][1][0]: 650 is outside the world"),
        ("eliminable_ball", "eli[8]: ball 0 cannot be eliminable"),
        ("a_folder", "file: is a directory"),
        ("huge_int", "block[0][0][1]: number out of range"),
        ("huger_int", "ball[0][2]: number out of range"),
        ("infinity", "ball[0][1]: -Infinity is not a finite number"),
        ("deep", "json: nested deeper than 64"),
        ("utf16", "file: UTF-16 text"),
    ],
)
def test_render_bad_level_is_one_line_and_exit_2(bad_files, tmp_path, name, needle):
    out = tmp_path / "out.png"
    result = run("render", bad_files[name], "-o", out)
    assert result.returncode == 2
    assert_no_traceback(result)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"vsfl: error: {bad_files[name]}: ")
    assert needle in lines[0]
    assert not out.exists()


@pytest.mark.parametrize(
    "output, needle",
    [
        ("picture.jpg", "give a file name ending in .png"),
        ("blocker/picture.png", "cannot write the picture"),
    ],
)
def test_render_bad_output_is_one_line_and_exit_2(good_file, tmp_path, output, needle):
    (tmp_path / "blocker").write_text("a file where a folder should be")
    result = run("render", good_file, "-o", tmp_path / output)
    assert result.returncode == 2
    assert_no_traceback(result)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vsfl: error: ") and needle in lines[0]
    assert not list(tmp_path.rglob("*.partial"))


def test_render_does_not_clobber_on_bad_input(bad_files, tmp_path):
    out = tmp_path / "keep.png"
    out.write_bytes(b"previous picture")
    result = run("render", bad_files["outside_world"], "-o", out)
    assert result.returncode == 2
    assert out.read_bytes() == b"previous picture"


def test_render_rejects_a_bad_size(good_file, tmp_path):
    result = run("render", good_file, "-o", tmp_path / "x.png", "--size", "0")
    assert result.returncode == 2
    assert_no_traceback(result)
    assert "--size" in result.stderr
