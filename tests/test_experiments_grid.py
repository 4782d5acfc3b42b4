"""Several runs in one jitted program (`loop.run_grid`, `vsfl train --method a,b,...`), on the
stand-in programs of test_experiments_loop (no env, compiles in seconds): each run of a grid
ends exactly as it does alone (state, metric lines, checkpoints), a run that is done leaves the
program, a grid split in parts resumes to the uninterrupted one even when its runs were killed at
different checkpoints, a run that diverges stops alone, and folder errors come before any work.
The same equality on real curricula at the tiny preset is in test_cli_grid.py."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_experiments_loop import CONFIG, diverging_step, toy_step

from vsfl.errors import UserError
from vsfl.experiments import grid
from vsfl.experiments import loop as loop_module
from vsfl.experiments.loop import METRICS_FILE, LoopRun, Program, TrainingDiverged, run_grid, run_loop
from vsfl.ppo import checkpoint
from vsfl.ppo.runner import Runner
from vsfl.ppo.train import TrainState


def lanes_state(seeds):
    zero = jnp.zeros(len(seeds), jnp.int32)
    runner = Runner(params={"w": jnp.zeros(len(seeds))}, opt_state=(), train_iterations=zero, train_steps=zero,
                    score_steps=zero, gradient_steps=zero)
    return TrainState(runner=runner, curriculum_state=None, key=jnp.stack([jax.random.PRNGKey(s) for s in seeds]))


def program(seeds, iterations=5, step=toy_step, lane_mode="vmap"):
    config = CONFIG.replace(total_timesteps=4 * iterations)
    return Program(config=config, lanes=[{"seed": s} for s in seeds], initial_state=lambda: lanes_state(seeds),
                   step=step, lane_mode=lane_mode)


A = program([0, 1], iterations=5)
B = program([7, 8], iterations=9, lane_mode="map")
"""Two runs of different budgets (B takes about twice as many chunks) and lane modes."""


def read(run_dir):
    return (run_dir / METRICS_FILE).read_text()


def assert_same_state(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.fixture(scope="module")
def alone(tmp_path_factory):
    root = tmp_path_factory.mktemp("alone")
    return {name: (root / name, *run_loop(p, root / name, progress=False)) for name, p in (("a", A), ("b", B))}


@pytest.fixture(scope="module")
def together(tmp_path_factory):
    root = tmp_path_factory.mktemp("grid")
    results = run_grid([LoopRun(A, root / "a"), LoopRun(B, root / "b")], progress=False)
    return root, results


def test_each_run_of_a_grid_ends_exactly_as_it_does_alone(alone, together):
    root, results = together
    for name, (state, finished) in zip("ab", results, strict=True):
        alone_dir, alone_state, alone_finished = alone[name]
        assert finished and alone_finished
        assert_same_state(state, alone_state)
        assert read(root / name) == read(alone_dir)
        assert checkpoint.iterations(root / name) == checkpoint.iterations(alone_dir)
    np.testing.assert_array_equal(np.asarray(results[1][0].runner.train_iterations), [9, 9])


def test_a_run_that_is_done_leaves_the_program(monkeypatch, tmp_path):
    built = []
    real = loop_module.grid_chunk_function
    monkeypatch.setattr(loop_module, "grid_chunk_function",
                        lambda programs, devices: built.append(len(programs)) or real(programs, devices))
    run_grid([LoopRun(A, tmp_path / "a"), LoopRun(B, tmp_path / "b")], progress=False)
    assert built == [2, 1]  # compiled for both, then again for B alone once A was done
    last_a = max(json.loads(line)["iteration"] for line in read(tmp_path / "a").splitlines())
    assert checkpoint.latest_iteration(tmp_path / "a") >= last_a
    assert checkpoint.latest_iteration(tmp_path / "b") > checkpoint.latest_iteration(tmp_path / "a")


def test_a_grid_killed_between_its_runs_checkpoints_resumes_to_the_uninterrupted_grid(together, tmp_path):
    """Stopped after 2 chunks, then B's newest checkpoint removed (a kill after A's save and
    before B's): each run resumes from its own checkpoint (A from 6, B from 3) and both end as
    the grid that was never stopped."""
    root, results = together
    runs = [LoopRun(A, tmp_path / "a"), LoopRun(B, tmp_path / "b")]
    run_grid(runs, progress=False, stop_after_chunks=2)
    assert checkpoint.iterations(tmp_path / "b") == [3, 6]
    import shutil

    shutil.rmtree(tmp_path / "b" / "checkpoints" / "6")
    resumed = run_grid([LoopRun(A, tmp_path / "a", resume=True), LoopRun(B, tmp_path / "b", resume=True)],
                       progress=False)
    for name, (state, finished), (expected, _) in zip("ab", resumed, results, strict=True):
        assert finished
        assert_same_state(state, expected)
        assert read(tmp_path / name) == read(root / name)


def test_a_run_that_diverges_stops_alone_and_the_grid_says_so(tmp_path):
    bad = program([0, 1], iterations=5, step=diverging_step)
    notes = []
    with pytest.raises(TrainingDiverged) as caught:
        run_grid([LoopRun(bad, tmp_path / "bad"), LoopRun(B, tmp_path / "b")], progress=False, note=notes.append)
    message = str(caught.value)
    assert "\n" not in message and str(tmp_path / "bad") in message and "non-finite values in params/w" in message
    assert checkpoint.iterations(tmp_path / "bad") == [3]  # its last good checkpoint
    assert any("the other runs go on" in n for n in notes)
    _, info = checkpoint.load_config(tmp_path / "b")
    assert info["finished"]  # the other run went on to its end


def test_folder_errors_come_before_any_work(alone, tmp_path):
    with pytest.raises(UserError, match="already holds a run"):
        run_grid([LoopRun(A, tmp_path / "fresh"), LoopRun(B, alone["b"][0])], progress=False)
    assert not (tmp_path / "fresh").exists()
    with pytest.raises(UserError, match="one folder each"):
        run_grid([LoopRun(A, tmp_path / "same"), LoopRun(B, tmp_path / "same")], progress=False)
    with pytest.raises(UserError, match="nothing to resume"):
        run_grid([LoopRun(A, tmp_path / "x", resume=True)], progress=False)


def test_grid_folder_helpers(tmp_path):
    assert grid.parse_methods(" dr, sfl ,v-sfl") == ["dr", "sfl", "v-sfl"]
    for text, message in ((",", "no method"), ("dr,nope", "unknown method 'nope'"), ("dr,sfl,dr", "more than once")):
        with pytest.raises(UserError, match=message):
            grid.parse_methods(text)
    grid.check_grid_folder(tmp_path / "new", ["dr", "sfl"])  # a new folder is fine
    grid.write_grid_file(tmp_path / "g", ["dr", "sfl"])
    assert grid.is_grid(tmp_path / "g") and grid.read_methods(tmp_path / "g") == ["dr", "sfl"]
    grid.check_grid_folder(tmp_path / "g", ["dr", "sfl"])
    with pytest.raises(UserError, match="holds the grid dr,sfl, not dr"):
        grid.check_grid_folder(tmp_path / "g", ["dr"])
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "run.json").write_text("{}")
    with pytest.raises(UserError, match="holds a single run"):
        grid.check_grid_folder(tmp_path / "run", ["dr"])
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "x.txt").write_text("")
    with pytest.raises(UserError, match="not empty and holds no grid"):
        grid.check_grid_folder(tmp_path / "other", ["dr"])
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / grid.GRID_FILE).write_text('{"kind": "train"}')
    with pytest.raises(UserError, match="not a grid record"):
        grid.read_methods(tmp_path / "bad")
    (tmp_path / "g" / "dr").mkdir()
    (tmp_path / "g" / "dr" / "run.json").write_text("{}")
    assert grid.expand_runs([tmp_path / "g", tmp_path / "run"]) == [tmp_path / "g" / "dr", tmp_path / "run"]
