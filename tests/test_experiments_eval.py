"""Zero-shot evaluation and test sets (`vsfl.experiments.evaluate`, `.testsets`), presets, and the
arithmetic of the plots (`vsfl.experiments.plots`): levels whose outcome does not depend on the
policy give exactly 1 and 0 for every lane, hand-computed means and standard errors, NaN skipped."""

import json
import math

import jax
import numpy as np
import pytest

from vsfl.errors import UserError
from vsfl.experiments import evaluate as ev
from vsfl.experiments import plots
from vsfl.experiments.presets import PRESETS, budget_config, get_preset
from vsfl.experiments.testsets import evaluation_sets, level_set, load_level_set, read_levels, write_levels
from vsfl.game.builtin import template
from vsfl.game.level import Level
from vsfl.ppo.config import PPOConfig
from vsfl.ppo.networks import make_networks

# The ball falls past the world's bottom whatever is clicked (its only block is far to the side).
FALLS = Level(blocks=(((100.0, 500.0), (200.0, 500.0)),), balls=((400.0, 100.0, 10.0),), eli=(0, 0), dynamic=(0, 1))
# The ball rests on a wide block that cannot be eliminated: never solved.
STUCK = Level(blocks=(((100.0, 500.0), (500.0, 500.0)),), balls=((300.0, 480.0, 10.0),), eli=(0, 0), dynamic=(0, 1))
TWO_BALLS = Level(blocks=(((100.0, 500.0), (500.0, 500.0)),), balls=((300.0, 100.0, 10.0), (200.0, 100.0, 10.0)),
                  eli=(0, 0, 0), dynamic=(0, 1, 1))
CONFIG = PPOConfig()


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    path = tmp_path_factory.mktemp("levels")
    FALLS.save(path / "falls.json")
    STUCK.save(path / "stuck.json")
    TWO_BALLS.save(path / "two_balls.json")
    return path


@pytest.fixture(scope="module")
def params():
    networks = make_networks(CONFIG)
    keys = jax.numpy.stack([jax.random.PRNGKey(s) for s in range(3)])
    return networks, jax.jit(jax.vmap(networks.init))(keys)


def test_a_folder_is_a_test_set_named_by_file_and_refused_levels_are_notes(folder):
    levels = load_level_set(str(folder))
    assert levels.name == folder.name
    assert levels.names == ["falls", "stuck"]
    assert levels.arrays.ball.shape == (2, 3)
    assert len(levels.notes) == 1 and "two_balls" in levels.notes[0] and "2 balls" in levels.notes[0]


def test_suites_absent_are_skipped_with_a_note_and_errors_when_asked_for(folder, tmp_path, monkeypatch):
    import shutil

    from vsfl.generators import list_suites, suites

    present = tmp_path / "suites"  # a suite folder holding two of the shipped suites only
    present.mkdir()
    for name in ("procedural-shift", "handmade"):
        shutil.copy(suites.suite_path(name), present)
    monkeypatch.setattr(suites, "suites_dir", lambda: present)
    sets, notes = evaluation_sets(None, [str(folder)])
    names = [s.name for s in sets]
    assert names == ["procedural-shift", "handmade", folder.name]
    absent = [info.name for info in list_suites() if not info.present]
    assert {"procedural-rotate", "vlm-shift", "vlm-rotate"} <= set(absent)
    assert all(any(name in note for note in notes) for name in absent)
    for name in absent:
        with pytest.raises(UserError, match="not present"):
            evaluation_sets([name])
    with pytest.raises(UserError, match="unknown suite"):
        evaluation_sets(["no-such-suite"])
    with pytest.raises(UserError, match="no such level folder"):
        load_level_set(str(folder / "missing"))
    with pytest.raises(UserError, match="no test levels"):
        evaluation_sets([], [])


def test_a_snapshot_reads_back_the_same_levels(tmp_path):
    original = level_set("pool", [("a", template()), ("b", FALLS)])
    write_levels(tmp_path / "pool.json", original)
    again = read_levels(tmp_path / "pool.json")
    assert again.names == ["a", "b"] and again.content_hash() == original.content_hash()
    assert level_set("other", [("b", FALLS), ("a", template())]).content_hash() != original.content_hash()


@pytest.mark.slow
def test_outcomes_that_do_not_depend_on_the_policy(folder, params):
    networks, lane_params = params
    levels = load_level_set(str(folder))
    # sharded over every host device (an accelerator's default; a CPU defaults to one device)
    evaluator = ev.Evaluator(networks, CONFIG.env_params(), [levels], episodes=5, chunk_size=4,
                             devices=jax.local_device_count())
    assert evaluator.num_pairs == 10 and evaluator.devices == jax.local_device_count()
    assert ev.Evaluator(networks, CONFIG.env_params(), [levels], episodes=5).devices == 1  # the CPU default
    success = evaluator(lane_params, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(success[levels.name], [[1.0, 0.0]] * 3)
    # one level per lane (single-task fine-tuning): lane i plays only its own level
    lane_levels = jax.tree.map(lambda x: x[np.array([0, 1, 0])], levels.arrays)
    per_lane = ev.Evaluator(networks, CONFIG.env_params(), episodes=3, lane_levels=lane_levels, devices=1)
    np.testing.assert_array_equal(per_lane(lane_params, jax.random.PRNGKey(1))["level"], [[1.0], [0.0], [1.0]])


def test_greedy_plays_one_episode_and_bad_episodes_are_refused(params, folder):
    networks, _ = params
    levels = load_level_set(str(folder))
    assert ev.Evaluator(networks, CONFIG.env_params(), [levels], episodes=20, greedy=True).episodes == 1
    with pytest.raises(UserError, match="episodes"):
        ev.Evaluator(networks, CONFIG.env_params(), [levels], episodes=0)


def test_summary_and_eval_lines_by_hand():
    success = {"s": np.array([[1.0, 0.0], [0.5, 0.5], [1.0, 1.0]], np.float32)}
    summary = ev.summarise(success)["s"]
    assert summary["per_lane"] == [0.5, 0.5, 1.0]
    assert summary["mean"] == pytest.approx(2 / 3)
    assert summary["se"] == pytest.approx(np.std([0.5, 0.5, 1.0], ddof=1) / math.sqrt(3))
    lines = ev.eval_lines(10, [{"seed": 0}, {"seed": 1}, {"seed": 2}], success,
                          {"train_steps": [5, 6, 7]}, episodes=20, greedy=False)
    assert lines[1] == {"iteration": 10, "seed": 1, "train_steps": 6, "episodes": 20, "greedy": False,
                        "eval/s/success": 0.5, "eval/s/levels": [0.5, 0.5]}


def test_curves_interpolate_seeds_onto_a_common_grid_and_skip_nan(tmp_path):
    lines = [
        {"iteration": 0, "seed": 0, "train_steps": 0, "eval/a/success": 0.0, "eval/a/levels": [0.0, 0.0]},
        {"iteration": 0, "seed": 1, "train_steps": 0, "eval/a/success": 0.2, "eval/a/levels": [0.2, 0.2]},
        {"iteration": 4, "seed": 0, "train_steps": 100, "eval/a/success": 1.0, "eval/a/levels": [1.0, 1.0]},
        {"iteration": 4, "seed": 1, "train_steps": 50, "eval/a/success": 0.6, "eval/a/levels": [0.6, 0.6]},
        {"iteration": 6, "seed": 1, "train_steps": 80, "eval/a/success": None, "eval/a/levels": [None, 0.2]},
        {"iteration": 8, "seed": 1, "train_steps": 100, "eval/a/success": 0.2, "eval/a/levels": [0.2, 0.2]},
    ]
    (tmp_path / "run.json").write_text(json.dumps({"kind": "train", "method": "dr"}))
    (tmp_path / "eval.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
    run = plots.read_run(tmp_path)
    grid, mean, se = plots.mean_and_se(plots.lane_curves(run, "a"))
    np.testing.assert_allclose(grid, [0, 50, 100])
    # seed 0 at 50 steps: interpolated 0.5; seed 1: 0.6 (its null at 80 steps is skipped)
    np.testing.assert_allclose(mean, [0.1, 0.55, 0.6], rtol=1e-6)
    np.testing.assert_allclose(se, [np.std([0, 0.2], ddof=1) / math.sqrt(2), np.std([0.5, 0.6], ddof=1) / math.sqrt(2),
                                    np.std([1.0, 0.2], ddof=1) / math.sqrt(2)], rtol=1e-6)
    np.testing.assert_allclose(plots.final_levels(run, "a"), [0.6, 0.6])
    assert plots.final_summary(run, "a")["mean"] == pytest.approx(0.6)
    assert "| dr | train | 60.0 ± 40.0 |" in plots.summary_markdown([run])
    # the CI table: the seeds' final rows [1, 1] and [0.2, 0.2] -> mean 0.6, steps per seed 100
    assert plots.ci_markdown([run]).splitlines()[2].startswith("| dr | 60.0 [20.0, 100.0] | 0.00 M |")


def test_bootstrap_interval_by_hand():
    # constant grid: no spread at all
    ci = plots.bootstrap_ci(np.full((3, 5), 0.4))
    assert ci["mean"] == pytest.approx(0.4) and ci["low"] == pytest.approx(0.4) and ci["high"] == pytest.approx(0.4)
    # one seed, two levels 0 and 1: a resample of 2 levels has mean 0, 0.5 or 1 with odds 1:2:1,
    # so the 95% interval is [0, 1] and the mean 0.5; a NaN level is left out
    ci = plots.bootstrap_ci(np.array([[0.0, 1.0, np.nan]]))
    assert (ci["mean"], ci["low"], ci["high"], ci["seeds"], ci["levels"]) == (0.5, 0.0, 1.0, 1, 2)
    # seeds that differ and levels that agree: only the seed resampling spreads the mean;
    # 3 seeds {0, 0, 1}: resampled means k/3, k ~ Binomial(3, 1/3) -> 2.5% and 97.5% quantiles 0 and 1
    ci = plots.bootstrap_ci(np.array([[0.0] * 4, [0.0] * 4, [1.0] * 4]))
    assert ci["mean"] == pytest.approx(1 / 3) and ci["low"] == 0.0 and ci["high"] == pytest.approx(1.0)
    # more levels narrow the interval around the same mean
    rng = np.random.default_rng(1)
    few, many = rng.random((3, 10)), rng.random((3, 1000))
    width = lambda c: c["high"] - c["low"]
    assert width(plots.bootstrap_ci(many)) < width(plots.bootstrap_ci(few))
    assert plots.bootstrap_ci(np.zeros((0, 0)))["mean"] is None


def test_presets_keep_method_ratios_and_budgets_round_to_iterations():
    cpu = get_preset("cpu")
    accel = cpu.curriculum_config("accel")
    assert accel.buffer_size == cpu.curriculum_config("plr").buffer_size == 256
    assert accel.replay_prob == 0.5 and accel.edit_prob == 1.0 and accel.temperature == 0.3
    sfl = cpu.curriculum_config("sfl")
    assert sfl.update_interval == 10 and sfl.num_buffer_envs * 2 == cpu.ppo_config().num_envs
    assert cpu.curriculum_config("v-sfl").alpha == 0.3 and cpu.curriculum_config("v-sfl").uniform_prob == 0.1
    paper = get_preset("paper")
    assert paper.ppo_config() == PPOConfig() and paper.steps == 30_000_000
    assert paper.curriculum_config("sfl").num_candidates == 1000
    config = cpu.ppo_config(learning_rate=1e-3)
    assert config.learning_rate == 1e-3 and config.batch_size == 4096
    assert budget_config(config, 10_000).total_timesteps == 8192
    assert budget_config(config, 10).total_timesteps == 4096
    with pytest.raises(UserError, match="steps"):
        budget_config(config, 0)
    with pytest.raises(UserError, match="unknown preset 'gpu'; known: " + ", ".join(PRESETS)):
        get_preset("gpu")


def test_curriculum_options_change_one_field_with_its_type():
    from vsfl.curriculum.config import PLRConfig, VSFLConfig
    from vsfl.experiments.presets import with_options
    from vsfl.experiments.train_run import resolve_spec

    config = with_options(VSFLConfig(), ["alpha=0.1", "update_interval=5"])
    assert config.alpha == 0.1 and config.update_interval == 5 and config.subsample_size == VSFLConfig().subsample_size
    assert with_options(PLRConfig(), ["duplicate_check=false"]).duplicate_check is False
    assert with_options(VSFLConfig(), None) == VSFLConfig()
    for bad, message in (("alpha", "KEY=VALUE"), ("beta=1", "not a field of VSFLConfig; known: "),
                         ("update_interval=2.5", "expected a int"), ("alpha=x", "expected a float")):
        with pytest.raises(UserError, match=message):
            with_options(VSFLConfig(), [bad])
    with pytest.raises(UserError, match="buffer_size must be at least 1"):
        with_options(PLRConfig(), ["buffer_size=0"])
    spec, _ = resolve_spec("v-sfl", preset="tiny", curriculum=["alpha=0.5"])
    assert spec.curriculum.alpha == 0.5 and spec.to_json()["curriculum"]["alpha"] == 0.5
