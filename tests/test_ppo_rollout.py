"""Rollout bookkeeping, scores and the callbacks' contracts, on a stand-in env whose outcomes
are known exactly (`ppo_toy_env`): the real env's physics is not needed to check that a
truncated step keeps its final observation's value, that episodes auto-reset to their level,
and that steps are counted where they belong."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from ppo_toy_env import ToyEnv, ToyParams, reset_to_level, step

from vsfl.game.level import Level
from vsfl.game.level_arrays import stack
from vsfl.ppo.config import PPOConfig
from vsfl.ppo.networks import make_networks
from vsfl.ppo.rollout import make_play
from vsfl.ppo.runner import init_runner
from vsfl.ppo.scoring import episode_mean, level_scores, make_estimate_success, make_rollout_and_score
from vsfl.ppo.train import constant_level_source, make_train

# The ball rests on a fixed block; an eliminable block elsewhere can be clicked away (the
# observation changes) but the episode can only time out.
UNSOLVABLE = Level(blocks=(((250.0, 560.0), (350.0, 560.0)), ((50.0, 100.0), (150.0, 100.0))),
                   balls=((300.0, 540.0, 10.0),), eli=(0, 1, 0), dynamic=(0, 0, 1))
# The only block under the ball is eliminable: clicking it (action 1) solves.
SOLVABLE = Level(blocks=(((250.0, 560.0), (350.0, 560.0)),), balls=((300.0, 540.0, 10.0),), eli=(1, 0),
                 dynamic=(0, 1))
CONFIG = PPOConfig(num_envs=4, num_steps=80, num_minibatches=2, update_epochs=2, total_timesteps=4 * 80 * 4,
                   iterations_per_chunk=2, success_num_steps=100, success_batch_size=2)
NETWORKS = make_networks(CONFIG)
PARAMS = NETWORKS.init(jax.random.PRNGKey(0))
TOY = ToyParams()


def levels_of(*levels):
    return stack(list(levels))


def test_truncated_steps_keep_the_value_of_their_final_observation():
    levels = levels_of(UNSOLVABLE, UNSOLVABLE, SOLVABLE, UNSOLVABLE)
    play = jax.jit(make_play(TOY, NETWORKS, 80, env=ToyEnv))
    traj, last_value = play(PARAMS, jax.random.PRNGKey(1), levels)
    trunc = np.asarray(traj.truncated)
    # Unsolvable envs time out after exactly 38 decisions, twice in 80 steps.
    for b in (0, 1, 3):
        assert list(np.nonzero(trunc[:, b])[0]) == [37, 75]
        assert not np.asarray(traj.terminated[:, b]).any()
    # Replay each env with its recorded actions: the final observations and the values bootstrapped.
    actions = np.asarray(traj.actions)
    toy_step = jax.jit(step, static_argnums=3)
    toy_reset = jax.jit(reset_to_level, static_argnums=2)
    value = jax.jit(lambda obs: NETWORKS.value(PARAMS, obs[None])[0])
    for b in range(4):
        level = jax.tree.map(lambda x, b=b: x[b], levels)
        obs, state = toy_reset(None, level, TOY)
        for t in range(80):
            np.testing.assert_allclose(np.asarray(traj.obs[t, b]), np.asarray(obs), atol=0)
            obs, state, _, terminated, truncated, _ = toy_step(None, state, jnp.int32(actions[t, b]), TOY)
            assert bool(truncated) == trunc[t, b]
            if truncated:
                np.testing.assert_allclose(float(traj.truncation_values[t, b]),
                                           float(value(obs)), rtol=1e-5, atol=1e-6)
            if terminated or truncated:  # auto-reset to the same level
                obs, state = toy_reset(None, level, TOY)
        np.testing.assert_allclose(float(last_value[b]), float(value(obs)), rtol=1e-5,
                                   atol=1e-6)
    # Episode returns are the sums of the episode's rewards.
    rewards, done = np.asarray(traj.rewards[:, 0]), np.asarray(traj.done[:, 0])
    assert float(traj.episode_returns[37, 0]) == pytest.approx(rewards[:38].sum(), rel=1e-5)
    assert float(traj.episode_lengths[75, 0]) == 38.0 and done.sum() == 2


def test_episode_mean_counts_each_episode_once_including_the_unfinished_one():
    x = jnp.array([1.0, 3.0, 10.0, 4.0, 6.0])[:, None, None]
    done = jnp.array([False, True, True, False, False])[:, None]
    # episodes: [1, 3] -> 2, [10] -> 10, [4, 6] (unfinished) -> 5
    assert float(episode_mean(x, done, jnp.ones_like(done))[0, 0]) == pytest.approx((2 + 10 + 5) / 3)
    first = jnp.array([True, True, False, False, False])[:, None]
    assert float(episode_mean(x, done, first)[0, 0]) == pytest.approx(2.0)


def test_level_scores_by_hand():
    from vsfl.ppo.rollout import Trajectory

    T = 4
    done = jnp.array([False, True, False, False])[:, None]
    traj = Trajectory(obs=jnp.zeros((T, 1, 122)), actions=jnp.zeros((T, 1), jnp.int32), log_probs=jnp.zeros((T, 1)),
                      values=jnp.array([0.5, 0.25, 0.0, 1.0])[:, None], rewards=jnp.zeros((T, 1)),
                      terminated=done, truncated=jnp.zeros((T, 1), bool), truncation_values=jnp.zeros((T, 1)),
                      solved=done, episode_returns=jnp.array([0.0, 0.9, 0.0, 0.0])[:, None],
                      episode_lengths=jnp.array([0.0, 2.0, 0.0, 0.0])[:, None])
    advantages = jnp.array([1.0, -3.0, 2.0, -1.0])[:, None]
    mc_returns = jnp.array([0.8, 0.9, 0.3, 0.2])[:, None]
    scores = level_scores(traj, advantages, mc_returns, first_episode_only=False)
    # PVL: episode 1 mean(max(A,0)) = 0.5, episode 2 = 1.0 -> 0.75; L1: 2.0 and 1.5 -> 1.75
    assert float(scores.positive_value_loss[0]) == pytest.approx(0.75)
    assert float(scores.l1_value_loss[0]) == pytest.approx(1.75)
    # R_max = best return at an episode start = max(0.8, 0.3); MaxMC: mean(0.3, 0.55) and mean(0.8, -0.2)
    assert float(scores.max_mc[0]) == pytest.approx((0.425 + 0.3) / 2)
    assert int(scores.episodes_finished[0]) == 1
    assert float(scores.success_rate[0]) == 1.0 and float(scores.mean_return[0]) == pytest.approx(0.9)
    first = level_scores(traj, advantages, mc_returns, first_episode_only=True)
    assert float(first.positive_value_loss[0]) == pytest.approx(0.5)


@pytest.mark.slow
def test_rollout_and_score_counts_training_and_scoring_steps_apart():
    rollout_and_score = make_rollout_and_score(CONFIG, TOY, NETWORKS, env=ToyEnv)
    runner = init_runner(CONFIG, NETWORKS, jax.random.PRNGKey(0))
    levels = levels_of(UNSOLVABLE, SOLVABLE, SOLVABLE, UNSOLVABLE)

    @jax.jit
    def either(runner, key, train_branch):
        # Both kinds of call must have the same output structure, as a curriculum's lax.cond needs.
        return jax.lax.cond(train_branch, lambda: rollout_and_score(runner, key, levels, True),
                            lambda: rollout_and_score(runner, key, levels, False))

    trained, scores, metrics = either(runner, jax.random.PRNGKey(1), True)
    assert int(trained.train_steps) == 320 and int(trained.score_steps) == 0
    assert int(trained.train_iterations) == 1 and int(trained.gradient_steps) == 4
    assert np.isfinite(float(metrics["losses/policy"]))
    scored, scores, metrics = either(runner, jax.random.PRNGKey(1), False)
    assert int(scored.train_steps) == 0 and int(scored.score_steps) == 320 and int(scored.train_iterations) == 0
    assert np.isnan(float(metrics["losses/policy"]))
    for a, b in zip(jax.tree.leaves(scored.params), jax.tree.leaves(runner.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert scores.success_rate.shape == (4,)
    assert float(scores.success_rate[0]) == 0.0 and int(scores.episodes_finished[0]) == 2
    with pytest.raises(ValueError, match="num_envs"):
        rollout_and_score(runner, jax.random.PRNGKey(1), levels_of(SOLVABLE, SOLVABLE), True)


def test_estimate_success_pads_chunks_and_counts_scoring_steps():
    estimate_success = jax.jit(make_estimate_success(CONFIG, TOY, NETWORKS, env=ToyEnv))
    runner = init_runner(CONFIG, NETWORKS, jax.random.PRNGKey(0))
    levels = levels_of(UNSOLVABLE, SOLVABLE, UNSOLVABLE, SOLVABLE, UNSOLVABLE)  # 5 levels, chunks of 2
    runner, success, finished = estimate_success(runner, jax.random.PRNGKey(2), levels)
    assert success.shape == (5,) and finished.shape == (5,)
    np.testing.assert_array_equal(np.asarray(finished)[[0, 2, 4]], [2, 2, 2])  # 100 steps: 2 timeouts
    np.testing.assert_array_equal(np.asarray(success)[[0, 2, 4]], [0.0, 0.0, 0.0])
    assert np.all(np.asarray(success)[[1, 3]] > 0.9) and np.all(np.asarray(finished)[[1, 3]] >= 3)
    assert int(runner.score_steps) == 5 * 100 and int(runner.train_steps) == 0


@pytest.mark.slow
def test_train_is_vmappable_over_seeds():
    train = make_train(CONFIG, level_source=constant_level_source(SOLVABLE), env_params=TOY, env=ToyEnv)
    keys = jax.random.split(jax.random.PRNGKey(5), 2)
    states, metrics = jax.jit(jax.vmap(train))(keys)
    assert metrics["losses/policy"].shape == (2, CONFIG.num_iterations)
    np.testing.assert_array_equal(np.asarray(states.runner.train_steps), [CONFIG.total_timesteps] * 2)
    single, _ = jax.jit(train)(keys[0])
    leaf_vmapped = jax.tree.leaves(states.runner.params)[0][0]
    np.testing.assert_allclose(np.asarray(leaf_vmapped), np.asarray(jax.tree.leaves(single.runner.params)[0]),
                               rtol=1e-4, atol=1e-6)
    assert not np.allclose(np.asarray(jax.tree.leaves(states.runner.params)[0][1]), np.asarray(leaf_vmapped))


@pytest.mark.parametrize("with_level_source", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_reusing_the_first_reset_changes_no_trajectory(with_level_source):
    """The real env declares RESET_IGNORES_KEY and max_truncations, so `make_play` reuses each
    env's first reset at every restart and values the final observations of truncated episodes
    after the steps: the trajectory must be the same, bit for bit, as the general path (the same
    env without the declarations), over episodes that end both ways. (Truncation values are
    defined at truncated steps only.)"""
    import types

    from vsfl.game import env as real_env

    assert real_env.RESET_IGNORES_KEY
    general = types.SimpleNamespace(reset_to_level=real_env.reset_to_level, step=real_env.step)
    env_params = CONFIG.env_params()
    levels = levels_of(UNSOLVABLE, SOLVABLE, SOLVABLE, UNSOLVABLE)
    key = jax.random.PRNGKey(11)
    pool = levels_of(UNSOLVABLE, SOLVABLE)
    # With a level source, each new episode draws its level (no reset is reused, but the
    # truncation slots still apply).
    resample = (lambda k: jax.tree.map(lambda x: x[jax.random.randint(k, (), 0, 2)], pool)) if with_level_source else None
    trajectories = [jax.jit(lambda p, k, lv, env=env: make_play(env_params, NETWORKS, 90, env=env)(p, k, lv, resample))(
                        PARAMS, key, levels) for env in (real_env, general)]
    (fixed, fixed_last), (plain, plain_last) = trajectories
    assert int(jnp.sum(fixed.truncated)) > 1 and int(jnp.sum(fixed.terminated)) > 0
    at_truncations = [jnp.where(t.truncated, t.truncation_values, 0.0) for t in (fixed, plain)]
    np.testing.assert_array_equal(*at_truncations)
    assert float(jnp.max(jnp.abs(at_truncations[0]))) > 0.0
    fixed, plain = (t.replace(truncation_values=None) for t in (fixed, plain))
    for a, b in zip(jax.tree.leaves((fixed, fixed_last)), jax.tree.leaves((plain, plain_last)), strict=True):
        np.testing.assert_array_equal(a, b)
