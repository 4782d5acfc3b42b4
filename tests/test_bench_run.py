"""`vsfl bench run`'s parts: the figures derived from its measurements (by hand), and the
batched DR env that the SB3 reference steps (against `vsfl.game.env` directly)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsfl.bench.run import figures, format_report
from vsfl.bench.sb3_env import make_batched_dr
from vsfl.game import env as E


def result(with_sb3=True):
    out = {
        "machine": {"cpu": "test cpu", "cores": 2, "physics_kernel": "AVX2", "network_kernel": "AVX2"},
        "load_before": (0.0, 0.0, 0.0), "load_after": (0.0, 0.0, 0.0), "compilation_cache": None,
        "run": {"method": "v-sfl", "seeds": 3, "wall_s": 120.0, "finished": True, "train_steps": 1_200_000,
                "score_steps": 300_000, "train_iterations": 100, "eval_every": 50, "eval_episodes": 10,
                "config": {"total_timesteps": 409_600},
                "timing": {"seconds": {"setup": 2.0, "first_chunk": 8.0, "chunks": 90.0, "first_evaluation": 4.0,
                                       "evaluation": 8.0, "checkpoints": 3.0, "host": 0.5},
                           "counts": {"setup": 1, "first_chunk": 1, "chunks": 18, "first_evaluation": 1,
                                      "evaluation": 19, "checkpoints": 4, "host": 19}}},
        "updates": {"per_iteration_s": 0.8, "iterations": 100, "total_s": 80.0},
    }
    if with_sb3:
        out["sb3"] = {"steps": 200_704, "wall_s": 40.0, "steps_per_s": 5_000.0}
    return out


def test_figures_by_hand():
    f = figures(result())
    assert f["run_over_updates"] == pytest.approx(120 / 80)
    assert f["evaluation_share"] == pytest.approx(12 / 120)
    assert f["checkpoint_share"] == pytest.approx(3 / 120)
    assert f["start_up_s"] == pytest.approx(2 + (8 - 90 / 18))  # set-up + first chunk beyond a steady one
    assert f["run_steps_per_s"] == pytest.approx(10_000)
    assert f["over_sb3"] == pytest.approx(2.0)
    assert "over_sb3" not in figures(result(with_sb3=False))


def test_report_names_the_machine_and_every_target():
    r = result()
    r["figures"] = figures(r)
    text = "\n".join(format_report(r))
    assert "test cpu" in text and "1.50x | <= 1.5x" in text and "10.0% | | | <= 10%" in text
    assert "2.00x | >= 1.5x" in text


def test_batched_dr_env_restarts_finished_episodes_on_fresh_levels():
    params = E.EnvParams()
    reset_all, step_all = make_batched_dr(4, params)
    obs, state = reset_all(jax.random.PRNGKey(0))
    assert obs.shape == (4, 122)
    assert len({tuple(np.asarray(o).round(5)) for o in obs}) == 4  # four different DR levels
    actions = jnp.zeros(4, jnp.int32)
    done_seen = np.zeros(4, bool)
    key = jax.random.PRNGKey(1)
    for _ in range(params.max_decisions + 1):
        key, k = jax.random.split(key)
        expected = jax.vmap(E.step, in_axes=(None, 0, 0, None))(k, state, actions, params)
        obs, final_obs, state_next, reward, terminated, truncated = step_all(k, state, actions)
        np.testing.assert_array_equal(final_obs, expected[0])  # the step's own last observation
        np.testing.assert_array_equal(reward, expected[2])
        done = np.asarray(terminated | truncated)
        np.testing.assert_array_equal(np.asarray(obs)[~done], np.asarray(expected[0])[~done])
        if done.any():  # a fresh episode: no decision taken, frame 0, a new level's observation
            assert (np.asarray(state_next.frame)[done] == 0).all()
            assert (np.asarray(state_next.decisions)[done] == 0).all()
        done_seen |= done
        state = state_next
    assert done_seen.all()  # every episode ends within the 15 s limit


@pytest.mark.slow
def test_bench_run_command_times_a_whole_run_and_its_updates(tmp_path):
    from tests import cli_inprocess

    out = tmp_path / "bench.json"
    result = cli_inprocess.run("bench", "run", "--method", "dr", "--steps", 4096, "--seeds", 1, "--skip-baseline",
                               "--update-repeats", 1, "--keep", tmp_path / "run", "--json", out)
    assert result.code == 0, result.stderr
    data = __import__("json").loads(out.read_text())
    run = data["run"]
    assert run["finished"] and run["train_steps"] == 4096 and run["train_iterations"] == 1
    assert run["timing"]["counts"]["first_chunk"] == 1 and run["timing"]["counts"]["checkpoints"] == 1
    assert data["updates"]["iterations"] == 1 and data["updates"]["per_iteration_s"] > 0
    f = data["figures"]
    assert f["run_over_updates"] == pytest.approx(run["wall_s"] / data["updates"]["total_s"])
    assert "over_sb3" not in f and "sb3" not in data
    assert (tmp_path / "run" / "timing.json").is_file()
    assert "whole run vs its PPO updates alone" in result.stdout
