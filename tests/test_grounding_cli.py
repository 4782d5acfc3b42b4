"""`vsfl ground` and `vsfl bench ground` through the real entry point, in a subprocess: every
kind of bad input gives one line and exit code 2; a small run over several pool forms writes
the summary, the comparison table, the plots, and resumes to the same numbers."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from vsfl.game.builtin import template
from vsfl.generators import sample_levels

VSFL = [sys.executable, "-m", "vsfl.cli"]


def run(*args: str | Path, timeout: int = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONWARNINGS="ignore", COLUMNS="200")
    return subprocess.run(
        [*VSFL, *map(str, args)], check=False, capture_output=True, text=True, env=env, timeout=timeout
    )


def assert_one_line_error(result: subprocess.CompletedProcess, *fragments: str) -> None:
    assert result.returncode == 2, (result.stdout, result.stderr)
    assert "Traceback" not in result.stdout + result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def write_jsonl_pool(path: Path, levels) -> Path:
    with path.open("w") as handle:
        for i, level in enumerate(levels):
            handle.write(
                json.dumps({"version": 1, "attempt": i, "status": "accepted", "level": level.to_dict()}) + "\n"
            )
    return path


def test_missing_pool_file(tmp_path):
    assert_one_line_error(
        run("ground", tmp_path / "nope.jsonl", "--out", tmp_path / "out"), "nope.jsonl", "no such pool file"
    )


def test_garbled_jsonl_pool(tmp_path):
    pool = tmp_path / "bad.jsonl"
    pool.write_text('{"status": "accepted", "level": ' + json.dumps(template().to_dict()) + "}\nthis is not json\n")
    assert_one_line_error(run("ground", pool, "--out", tmp_path / "out"), "bad.jsonl:2")


def test_invalid_level_in_a_json_list(tmp_path):
    bad = template().to_dict()
    bad["block"][0][0] = [900.0, 150.0]
    pool = tmp_path / "levels.json"
    pool.write_text(json.dumps([template().to_dict(), bad]))
    assert_one_line_error(run("ground", pool, "--out", tmp_path / "out"), "levels.json entry 1", "900")


@pytest.mark.slow
def test_unknown_suite_generator_and_empty_folder(tmp_path):
    assert_one_line_error(run("ground", "no-such-suite", "--out", tmp_path / "out"), "no-such-suite")
    assert_one_line_error(run("ground", "nogen:5", "--out", tmp_path / "out"), "unknown generator")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert_one_line_error(run("ground", empty, "--out", tmp_path / "out"), "no *.json level files")


@pytest.mark.slow
def test_bad_embedder_example_and_out(tmp_path):
    assert_one_line_error(run("ground", "template:2", "--out", tmp_path / "o1", "--embedder", "clip"), "--clip-weights")
    assert_one_line_error(run("ground", "template:2", "--out", tmp_path / "o2", "--embedder", "resnet"), "--embedder")
    assert_one_line_error(
        run("ground", "template:2", "--out", tmp_path / "o3", "--example", tmp_path / "x.json"), "--example", "x.json"
    )
    not_a_folder = tmp_path / "file"
    not_a_folder.write_text("")
    assert_one_line_error(run("ground", "template:2", "--out", not_a_folder), "not a folder")
    result = run("ground", "template:2", "--out", tmp_path / "o4", "--rollouts", "0")
    assert result.returncode == 2 and "Traceback" not in result.stderr


NOT_CLIP = re.compile(r"(?<!not )CLIP")


@pytest.mark.slow
def test_small_run_over_several_pool_forms_and_resume(tmp_path):
    folder = tmp_path / "level-folder"
    folder.mkdir()
    for i, level in enumerate(sample_levels("random", 4, 3)):
        level.save(folder / f"level{i}.json")
    base = template()  # a fourth level the JAX backend refuses: two balls
    base.replace(balls=(*base.balls, (400.0, 100.0, 15.0)), eli=(*base.eli, 0), dynamic=(*base.dynamic, 1)).save(
        folder / "level3.json"
    )
    jsonl = write_jsonl_pool(tmp_path / "vlm.jsonl", sample_levels("random", 5, 4))
    out = tmp_path / "out"
    args = ("ground", "random:5", folder, jsonl, "--out", out, "--rollouts", "16", "--tsne")
    first = run(*args)
    assert first.returncode == 0, first.stderr
    assert "pixel-pyramid (not CLIP)" in first.stdout
    assert "level-folder: 1 level(s) skipped by the JAX backend" in first.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert list(summary["pools"]) == ["random-5", "level-folder", "vlm"]
    assert summary["embedder"] == "pixel-pyramid (not CLIP)" and summary["embedder_is_clip"] is False
    assert summary["rollouts_per_level"] == 16
    for name, entry in summary["pools"].items():
        assert (out / entry["files"]["histogram"]).is_file()
        per_level = json.loads((out / entry["files"]["levels"]).read_text())["levels"]
        assert len(per_level) == entry["sample_complexity"]["levels"]
        played = [row for row in per_level if "skipped" not in row]
        assert all(0 <= row["successes"] <= 16 and row["backend"] == "jax" for row in played)
        shares = entry["sample_complexity"]["share_zero"] + entry["sample_complexity"]["share_full"]
        assert 0 <= shares <= 1
    for file in ("comparison.json", "comparison.md", "histogram.png", "tsne.png", "tsne.json"):
        assert (out / file).is_file(), file
    markdown = (out / "comparison.md").read_text()
    assert "pixel-pyramid (not CLIP)" in markdown and "| random-5 |" in markdown
    for text in (markdown, first.stdout, (out / "comparison.json").read_text()):
        assert not NOT_CLIP.search(text), "a non-CLIP number is called CLIP"
    folder_levels = json.loads((out / "level-folder.levels.json").read_text())["levels"]
    assert folder_levels[3]["backend"] is None and folder_levels[3]["successes"] is None
    assert "2 balls" in folder_levels[3]["skipped"]
    assert summary["pools"]["level-folder"]["sample_complexity"]["levels_played"] == 3
    assert "| level-folder | 3/4 |" in markdown
    tsne = json.loads((out / "tsne.json").read_text())
    assert {p["set"] for p in tsne["points"]} >= {"random-5", "vlm", "test: procedural-shift"}

    second = run(*args[:-1])  # the same run again, without the t-SNE: resumes from the checkpoints
    assert second.returncode == 0, second.stderr
    again = json.loads((out / "summary.json").read_text())
    for name in summary["pools"]:
        assert (
            again["pools"][name]["sample_complexity"]["histogram"]
            == summary["pools"][name]["sample_complexity"]["histogram"]
        )
        assert again["pools"][name]["semantic"] == summary["pools"][name]["semantic"]


@pytest.mark.slow
def test_suite_pool_and_example_file(tmp_path):
    example = tmp_path / "example.json"
    sample_levels("random", 6, 1)[0].save(example)
    result = run("ground", "handmade", "--out", tmp_path / "out", "--rollouts", "8", "--example", example)
    assert result.returncode == 0, result.stderr
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["example"]["name"] == "example"
    assert summary["pools"]["handmade"]["sample_complexity"]["levels"] == 15
    assert not (tmp_path / "out" / "comparison.md").exists()  # one pool: no comparison files


@pytest.mark.slow
def test_bench_ground_prints_the_projection(tmp_path):
    result = run("bench", "ground", "--levels", "3", "--rollouts", "8", "--json", tmp_path / "bench.json")
    assert result.returncode == 0, result.stderr
    assert "projected for 10,000 x 500" in result.stdout and "episodes/s" in result.stdout
    figures = json.loads((tmp_path / "bench.json").read_text())
    assert figures["episodes"] == 24 and figures["projected_target_seconds"] > 0
