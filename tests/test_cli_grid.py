"""`vsfl train --method a,b,...` (a grid: one run folder per method, every method's chunk in one
jitted program) through the real entry point, on the CPU at the tiny preset:

- each method's run in the grid equals the same method run alone (`vsfl train --method M`):
  metric lines, evaluation lines and final parameters bit for bit. On the CPU the grid's
  program computes each method's part with the same operations on the same shapes as the
  program alone, so exact equality is expected and asserted (a GPU's reductions need not be
  reproducible: test_gpu.py compares to float tolerance);
- a grid stopped after one chunk and given the same command again resumes every run and ends as
  the uninterrupted grid; `vsfl plot GRID_DIR` draws its runs;
- bad grids are one line and exit 2 before any work (fast, in-process).
"""

from __future__ import annotations

import json
import os

import jax
import numpy as np
import pytest
from cli_inprocess import run as run_inprocess
from cli_subprocess import run, run_all

from vsfl.game.level import Level
from vsfl.ppo import checkpoint

METHODS = ("dr", "sfl", "plr")
"""Three kinds of control flow: plain DR, SFL's re-evaluation cond on the iteration index, PLR⊥'s
replay coin (both branches under the seed vmap), and PLR's longer run (its scoring iterations)."""
FALLS = Level(blocks=(((100.0, 500.0), (200.0, 500.0)),), balls=((400.0, 100.0, 10.0),), eli=(0, 0), dynamic=(0, 1))


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    cache = tmp_path_factory.mktemp("jax-cache")
    return dict(os.environ, PYTHONWARNINGS="ignore", COLUMNS="200", TF_CPP_MIN_LOG_LEVEL="3",
                XLA_FLAGS="--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true",
                JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")


def train_args(method: str, out, folder, *extra) -> list:
    return ["train", "--method", method, "--preset", "tiny", "--seeds", 2, "--out", out, "--eval-suites", "none",
            "--eval-levels", folder, "--quiet", *extra]


@pytest.fixture(scope="module")
def runs(env, tmp_path_factory):
    """The grid, the grid stopped after one chunk, and each method alone."""
    root = tmp_path_factory.mktemp("grid-runs")
    folder = root / "levels"
    folder.mkdir()
    FALLS.save(folder / "falls.json")
    commands = [train_args(",".join(METHODS), root / "grid", folder),
                train_args(",".join(METHODS), root / "split", folder, "--stop-after-chunks", 1),
                *(train_args(m, root / "alone" / m, folder) for m in METHODS)]
    results = run_all(env, commands, timeout=2400)  # the grid compiles three methods' chunks at once
    for args, result in zip(commands, results, strict=True):
        assert result.returncode == 0, f"{args}: {result.stderr[-3000:]}"
    return root, folder, results


def assert_same_params(a, b):
    _, _, pa, _ = checkpoint.load_policy(a)
    _, _, pb, _ = checkpoint.load_policy(b)
    for x, y in zip(jax.tree.leaves(pa), jax.tree.leaves(pb), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.slow
def test_each_run_of_the_grid_equals_the_method_run_alone(runs):
    root, _, results = runs
    assert json.loads((root / "grid" / "grid.json").read_text())["methods"] == list(METHODS)
    for method in METHODS:
        in_grid, alone = root / "grid" / method, root / "alone" / method
        info = json.loads((in_grid / "run.json").read_text())
        assert info["method"] == method and info["seeds"] == [0, 1]
        for name in ("metrics.jsonl", "eval.jsonl"):
            assert (in_grid / name).read_text() == (alone / name).read_text(), f"{method} {name}"
        assert_same_params(in_grid, alone)
        assert checkpoint.load_config(in_grid)[1]["finished"]
    # PLR⊥ ran past DR and SFL (its fresh-level iterations only score): DR left the program first
    last = {m: max(json.loads(x)["iteration"] for x in (root / "grid" / m / "metrics.jsonl").read_text().splitlines())
            for m in METHODS}
    assert last["dr"] == last["sfl"] == 4 and last["plr"] > 4
    assert results[0].stderr.count("finished: ") == len(METHODS)


@pytest.mark.slow
def test_the_same_grid_command_again_resumes_every_run_to_the_uninterrupted_grid(env, runs, tmp_path):
    root, folder, results = runs
    assert results[1].stderr.count("stopped (resume with --resume)") == len(METHODS)
    again = run(env, *train_args(",".join(METHODS), root / "split", folder), timeout=2400)
    assert again.returncode == 0, again.stderr
    assert again.stderr.count("holds this run (its run.json matches the command): resuming it") == len(METHODS)
    for method in METHODS:
        for name in ("metrics.jsonl", "eval.jsonl"):
            assert (root / "split" / method / name).read_text() == (root / "grid" / method / name).read_text()
        assert_same_params(root / "split" / method, root / "grid" / method)
    plotted = run(env, "plot", root / "grid", "--out", tmp_path / "plots")
    assert plotted.returncode == 0, plotted.stderr
    summary = (tmp_path / "plots" / "summary.md").read_text()
    assert all(m.upper() in summary.upper() for m in METHODS)
    assert (tmp_path / "plots" / "zero_shot_curves.png").is_file()


def test_bad_grids_are_one_line_and_exit_2(tmp_path):
    single = tmp_path / "single"
    single.mkdir()
    (single / "run.json").write_text("{}")
    other = tmp_path / "other"
    other.mkdir()
    (other / "grid.json").write_text(json.dumps({"kind": "grid", "methods": ["dr", "sfl"]}))
    cases = [
        (["--method", "dr,nope", "--out", tmp_path / "a"], "unknown method 'nope'"),
        (["--method", "dr,sfl,dr", "--out", tmp_path / "a"], "more than once"),
        (["--method", "dr,sfl", "--pool", "x.jsonl", "--out", tmp_path / "a"], "none of which is in the grid"),
        (["--method", "dr,sfl", "--curriculum", "alpha=0.1", "--out", tmp_path / "a"], "not a field of any method"),
        (["--method", "dr,sfl", "--out", single], "holds a single run"),
        (["--method", "dr,plr", "--out", other], "holds the grid dr,sfl, not dr,plr"),
        (["--method", "dr,sfl", "--out", tmp_path / "new", "--resume"], "not a grid folder"),
        (["--out", other, "--resume"], "cannot resume"),
    ]
    for args, message in cases:
        result = run_inprocess("train", "--preset", "tiny", *args)
        assert result.code == 2, (args, result.stderr)
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0], (args, result.stderr)
    assert not (tmp_path / "a").exists() and not (tmp_path / "new").exists()
