"""Each curriculum strategy, driven by stand-in PPO callbacks.

The stand-ins are pure jittable functions (the real `rollout_and_score` / `estimate_success` are
PPO's): a level's score is a known function of its ball's x position, and the `runner` pytree
records how each callback was called (train or not, on which levels), so the tests can check
what a strategy did without any policy.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsfl.curriculum import (
    ACCELConfig,
    Callbacks,
    DRConfig,
    PLRConfig,
    SFLConfig,
    VSFLConfig,
    make_curriculum,
)
from vsfl.curriculum import buffer as level_buffer
from vsfl.curriculum.scores import sfl_top_k
from vsfl.curriculum.types import LevelScores
from vsfl.curriculum.vsfl import sample_pool_indices
from vsfl.errors import UserError
from vsfl.game.builtin import template
from vsfl.game.level_arrays import from_level

TEMPLATE = from_level(template())
NUM_ENVS = 8
POOL_SIZE = 40
EDIT_SHIFT = 7.0


def with_ball_x(x):
    return TEMPLATE.replace(ball=TEMPLATE.ball.at[0].set(jnp.float32(x)))


def random_source(key):
    """Stand-in random generator: the template with its ball at x ~ U[100, 500]."""
    return with_ball_x(jax.random.uniform(key, (), minval=100.0, maxval=500.0))


POOL = jax.vmap(with_ball_x)(100.0 + 10.0 * jnp.arange(POOL_SIZE))  # x = 100, 110, ..., 490


def shift_mutator(key, level, n_edits):
    """Stand-in editor: moves the ball right by EDIT_SHIFT per edit (ignores the key)."""
    return level.replace(ball=level.ball.at[0].add(EDIT_SHIFT * n_edits))


def zeros_like_batch(n):
    return jax.tree.map(lambda x: jnp.zeros((n, *x.shape), x.dtype), TEMPLATE)


def new_runner(num_candidates=1):
    return {
        "train_calls": jnp.zeros((), jnp.int32),
        "score_calls": jnp.zeros((), jnp.int32),
        "estimate_calls": jnp.zeros((), jnp.int32),
        "resampled": jnp.zeros((), bool),
        "train_levels": zeros_like_batch(NUM_ENVS),
        "score_levels": zeros_like_batch(NUM_ENVS),
        "estimate_levels": zeros_like_batch(num_candidates),
    }


def stand_in_scores(levels):
    x = levels.ball[:, 0]
    return LevelScores(
        positive_value_loss=x / 600.0,
        l1_value_loss=x / 300.0,
        max_mc=1.0 - x / 600.0,
        success_rate=jnp.clip((x - 100.0) / 400.0, 0.0, 1.0),
        episodes_finished=jnp.full(x.shape, 3, jnp.int32),
        mean_return=jnp.zeros_like(x),
    )


def rollout_and_score(runner, key, levels, train, resample=None):
    runner = dict(runner)
    if train:
        runner.update(train_calls=runner["train_calls"] + 1, train_levels=levels)
        metrics = {"losses/stub": jnp.float32(1.0)}
    else:
        runner.update(score_calls=runner["score_calls"] + 1, score_levels=levels)
        metrics = {"scoring/stub": jnp.float32(2.0)}
    if resample is not None:
        resample(key)  # proves the resampler is a jittable key -> level function
        runner["resampled"] = jnp.asarray(True)
    return runner, stand_in_scores(levels), metrics


def estimate_success(runner, key, levels):
    """p rises with x; levels with x < 200 never finish an episode, and carry p = 0.5 (the
    learnability maximum) to catch a strategy that ranks them anyway."""
    x = levels.ball[:, 0]
    finished = jnp.where(x < 200.0, 0, 5).astype(jnp.int32)
    p = jnp.where(finished > 0, jnp.clip((x - 100.0) / 400.0, 0.0, 1.0), 0.5)
    runner = dict(runner, estimate_calls=runner["estimate_calls"] + 1, estimate_levels=levels)
    return runner, p, finished


def estimate_nothing_finishes(runner, key, levels):
    runner = dict(runner, estimate_calls=runner["estimate_calls"] + 1, estimate_levels=levels)
    return runner, jnp.full(levels.ball.shape[0], 0.5), jnp.zeros(levels.ball.shape[0], jnp.int32)


CALLBACKS = Callbacks(rollout_and_score=rollout_and_score, estimate_success=estimate_success, num_envs=NUM_ENVS)

SMALL_CONFIGS = {
    "dr": DRConfig(),
    "plr": PLRConfig(buffer_size=16),
    "accel": ACCELConfig(buffer_size=16),
    "sfl": SFLConfig(update_interval=3, num_candidates=24, buffer_size=6, num_buffer_envs=4),
    "v-uniform": DRConfig(),
    "v-plr": PLRConfig(buffer_size=16),
    "v-accel": ACCELConfig(buffer_size=16),
    "v-sfl": VSFLConfig(update_interval=3, subsample_size=12),
}
CANDIDATES = {"sfl": 24, "v-sfl": 12}


def build(method, config=None, callbacks=CALLBACKS):
    curriculum = make_curriculum(method, config or SMALL_CONFIGS[method], level_source=None if method.startswith("v-")
                                 else random_source, pool=POOL, mutator=shift_mutator)
    step = jax.jit(lambda state, runner, key: curriculum.step(state, runner, key, callbacks))
    return curriculum, step


def run(method, iterations, seed=0, config=None, callbacks=CALLBACKS, built=None):
    curriculum, step = built or build(method, config, callbacks)
    key = jax.random.key(seed)
    state = curriculum.init(jax.random.fold_in(key, 10_000))
    runner = new_runner(CANDIDATES.get(method, 1))
    history = []
    for i in range(iterations):
        state, runner, metrics = step(state, runner, jax.random.fold_in(key, i))
        history.append(jax.tree.map(np.asarray, metrics))
    return state, runner, history


def in_pool(levels):
    return np.isin(np.asarray(levels.ball[:, 0]), np.asarray(POOL.ball[:, 0]))


@pytest.mark.parametrize("method", [pytest.param(m, marks=pytest.mark.slow) if m in ("v-plr", "v-accel") else m
                                    for m in SMALL_CONFIGS])
def test_every_method_steps_under_jit_deterministically(method):
    built = build(method)
    state_a, runner_a, history_a = run(method, 4, seed=1, built=built)
    state_b, runner_b, history_b = run(method, 4, seed=1, built=build(method))
    for a, b in zip(jax.tree.leaves((state_a, runner_a)), jax.tree.leaves((state_b, runner_b)), strict=True):
        np.testing.assert_array_equal(a, b)
    for ma, mb in zip(history_a, history_b, strict=True):
        assert ma.keys() == mb.keys()
        for k in ma:
            np.testing.assert_array_equal(ma[k], mb[k])
    _, runner_c, _ = run(method, 4, seed=2, built=built)
    assert not np.array_equal(runner_a["train_levels"].ball, runner_c["train_levels"].ball)
    metrics = history_a[-1]
    assert all(k.startswith(("curriculum/", "losses/")) for k in metrics), sorted(metrics)
    assert any(k.startswith("curriculum/") for k in metrics)
    trains = int(runner_a["train_calls"])
    if method in ("plr", "accel", "v-plr", "v-accel"):
        replays = sum(float(m["curriculum/replay"]) for m in history_a)
        assert trains == replays  # train=True exactly once per replay iteration, never otherwise
    else:
        assert trains == 4  # one training rollout per iteration


@pytest.mark.parametrize("method", ["dr", "v-uniform"])
def test_dr_trains_every_iteration_with_a_fresh_level_per_episode(method):
    _, runner, history = run(method, 3)
    assert int(runner["train_calls"]) == 3 and int(runner["score_calls"]) == 0
    assert bool(runner["resampled"])
    assert all(float(m["losses/stub"]) == 1.0 for m in history)
    if method == "v-uniform":
        assert in_pool(runner["train_levels"]).all()
    _, runner, _ = run(method, 1, config=DRConfig(resample_per_episode=False))
    assert not bool(runner["resampled"])


def test_plr_new_level_branch_never_trains():
    state, runner, history = run("plr", 6, config=PLRConfig(buffer_size=16, replay_prob=0.0))
    assert int(runner["train_calls"]) == 0 and int(runner["score_calls"]) == 6
    assert all(float(m["curriculum/replay"]) == 0.0 for m in history)
    assert all(np.isnan(m["losses/stub"]) for m in history)  # no training metrics ever came back
    assert all(int(m["curriculum/train_episodes_finished"]) == 0 for m in history)
    # 48 levels offered to 16 slots: the buffer keeps high scorers (score = x / 600)
    assert bool(state.buffer.filled.all())
    offered_median = 300.0 / 600.0
    assert float(level_buffer.mean_score(state.buffer)) > offered_median


def test_plr_replays_buffer_levels_once_filled():
    config = PLRConfig(buffer_size=16, replay_prob=1.0, min_fill_ratio=0.5)
    state, runner, history = run("plr", 2, config=config)
    # iteration 0: empty buffer -> new levels (8 of 16 = the minimum fill); iteration 1: replay
    assert [float(m["curriculum/replay"]) for m in history] == [0.0, 1.0]
    assert int(runner["train_calls"]) == 1 and int(runner["score_calls"]) == 1
    trained = np.asarray(runner["train_levels"].ball[:, 0])
    in_buffer = np.asarray(state.buffer.levels.ball[:, 0])[np.asarray(state.buffer.filled)]
    assert np.isin(trained, in_buffer).all()
    assert history[1]["curriculum/replay_fraction"] == pytest.approx(0.5)


def test_accel_edits_exactly_the_replayed_levels():
    config = ACCELConfig(buffer_size=16, replay_prob=1.0, min_fill_ratio=0.5, num_edits=2)
    state, runner, history = run("accel", 2, config=config)
    assert float(history[1]["curriculum/replay"]) == 1.0 and float(history[1]["curriculum/edited"]) == 1.0
    parents = np.asarray(runner["train_levels"].ball[:, 0])
    children = np.asarray(runner["score_levels"].ball[:, 0])  # the last train=False rollout
    np.testing.assert_allclose(children, parents + 2 * EDIT_SHIFT, rtol=1e-6)
    assert len(np.unique(parents)) > 1  # parents are the replayed levels, not slot 0 repeated
    # children score higher (x / 600) than the lowest-probability slots: they entered the buffer
    assert int(history[1]["curriculum/children_inserted"]) > 0
    buffered = np.asarray(state.buffer.levels.ball[:, 0])[np.asarray(state.buffer.filled)]
    assert np.isin(children, buffered).any()
    assert int(runner["train_calls"]) == 1 and int(runner["score_calls"]) == 2


def test_accel_without_edits_is_plr():
    config = ACCELConfig(buffer_size=16, replay_prob=1.0, min_fill_ratio=0.5, edit_prob=0.0)
    _, runner, history = run("accel", 2, config=config)
    assert float(history[1]["curriculum/edited"]) == 0.0
    assert int(runner["score_calls"]) == 1


def test_sfl_reevaluates_every_interval_and_trains_on_the_top_k():
    config = SFLConfig(update_interval=3, num_candidates=24, buffer_size=6, num_buffer_envs=4)
    state, runner, history = run("sfl", 7, config=config)
    assert int(runner["estimate_calls"]) == 3  # iterations 0, 3, 6
    assert [float(m["curriculum/sfl_refreshed"]) for m in history] == [1, 0, 0, 1, 0, 0, 1]
    assert int(runner["train_calls"]) == 7
    # the buffer is the top-K of the last evaluation, never-finished candidates (x < 200) excluded
    candidates = runner["estimate_levels"]
    _, p, finished = estimate_success(new_runner(), None, candidates)
    indices, _, _valid = sfl_top_k(p, finished, 6)
    np.testing.assert_array_equal(state.levels.ball, candidates.ball[indices])
    top_x = np.asarray(state.levels.ball[:, 0])[np.asarray(state.valid)]
    assert (top_x >= 200.0).all()
    # the first num_buffer_envs training levels come from the valid top K, the rest are fresh
    trained = np.asarray(runner["train_levels"].ball[:, 0])
    assert np.isin(trained[:4], top_x).all()
    assert not np.isin(trained[4:], top_x).all()
    assert history[-1]["curriculum/sfl_buffer_env_fraction"] == pytest.approx(0.5)
    assert 0.0 < float(history[-1]["curriculum/sfl_top_k_mean_learnability"]) <= 0.25


def test_sfl_trains_on_fresh_levels_when_no_candidate_finished():
    callbacks = CALLBACKS._replace(estimate_success=estimate_nothing_finishes)
    _, runner, history = run("sfl", 2, callbacks=callbacks)
    assert float(history[-1]["curriculum/sfl_buffer_env_fraction"]) == 0.0
    assert float(history[-1]["curriculum/sfl_top_k_valid_fraction"]) == 0.0
    assert int(runner["train_calls"]) == 2


def test_sfl_refuses_more_buffer_envs_than_envs():
    with pytest.raises(UserError, match="num_buffer_envs"):
        run("sfl", 1, config=SFLConfig(num_candidates=24, buffer_size=6, num_buffer_envs=NUM_ENVS + 1))


def test_vsfl_trains_on_pool_levels_weighted_by_success():
    config = VSFLConfig(update_interval=3, subsample_size=12, uniform_prob=0.0, alpha=0.3)
    state, runner, history = run("v-sfl", 4, config=config)
    assert int(runner["estimate_calls"]) == 2  # iterations 0 and 3
    assert int(runner["train_calls"]) == 4
    subsample = np.asarray(runner["estimate_levels"].ball[:, 0])
    np.testing.assert_array_equal(np.sort(subsample), np.sort(np.asarray(POOL.ball[state.buffer_indices, 0])))
    assert len(np.unique(state.buffer_indices)) == 12  # without replacement
    weights = np.asarray(state.weights)
    positive = subsample[weights > 0]
    assert (positive >= 200.0).all()  # never-finished levels get no weight
    trained = np.asarray(runner["train_levels"].ball[:, 0])
    assert np.isin(trained, positive).all()  # rho = 0: only weighted draws from B
    assert float(history[-1]["curriculum/vsfl_uniform_fraction"]) == 0.0


def test_vsfl_mixes_uniform_pool_draws_with_probability_rho():
    buffer_indices = jnp.array([5, 6, 7])
    weights = jnp.array([0.0, 1.0, 0.0])
    key = jax.random.key(4)
    indices, uniform = sample_pool_indices(key, weights, buffer_indices, 1000, 0.1, 20000)
    indices, uniform = np.asarray(indices), np.asarray(uniform)
    assert uniform.mean() == pytest.approx(0.1, abs=0.01)
    assert (indices[~uniform] == 6).all()  # weighted draws: only the level with weight
    assert len(np.unique(indices[uniform])) > 800  # uniform draws spread over the whole pool
    only_weighted, _ = sample_pool_indices(key, weights, buffer_indices, 1000, 0.0, 500)
    assert (np.asarray(only_weighted) == 6).all()
    _, all_uniform = sample_pool_indices(key, weights, buffer_indices, 1000, 1.0, 500)
    assert np.asarray(all_uniform).all()


def test_vsfl_sampling_is_proportional_to_the_weights():
    weights = jnp.array([1.0, 3.0, 0.0, 4.0])
    indices, _ = sample_pool_indices(jax.random.key(5), weights, jnp.arange(4), 4, 0.0, 40000)
    frequency = np.bincount(np.asarray(indices), minlength=4) / 40000
    np.testing.assert_allclose(frequency, [1 / 8, 3 / 8, 0.0, 4 / 8], atol=0.01)
    # all weights 0 (the policy solves all or none of B): uniform over B
    indices, _ = sample_pool_indices(jax.random.key(5), jnp.zeros(4), jnp.arange(4), 4, 0.0, 40000)
    np.testing.assert_allclose(np.bincount(np.asarray(indices), minlength=4) / 40000, [0.25] * 4, atol=0.01)


@pytest.mark.parametrize("method", ["v-plr", "v-accel"])
def test_pool_variants_draw_new_levels_from_the_pool(method):
    config = SMALL_CONFIGS[method].__class__(buffer_size=16, replay_prob=0.0)
    state, runner, _ = run(method, 2, config=config)
    assert in_pool(runner["score_levels"]).all()
    assert in_pool(state.buffer.levels)[np.asarray(state.buffer.filled)].all()


@pytest.mark.parametrize("method", ["plr", "sfl", "v-sfl"])
def test_steps_vmap_over_seeds(method):
    curriculum, _ = build(method)
    keys = jax.random.split(jax.random.key(0), 2)
    states = jax.vmap(curriculum.init)(keys)
    runners = jax.vmap(lambda _: new_runner(CANDIDATES.get(method, 1)))(keys)
    step = jax.jit(jax.vmap(lambda s, r, k: curriculum.step(s, r, k, CALLBACKS)))
    states, runners, metrics = step(states, runners, keys)
    assert runners["train_calls"].shape == (2,)
    played = jnp.concatenate([runners["train_levels"].ball, runners["score_levels"].ball], axis=1)
    assert not np.array_equal(played[0], played[1])  # the seeds played different levels
    assert all(v.shape[0] == 2 for v in metrics.values())


def test_default_generator_and_mutator_run():
    # the real random generator and ACCEL editor from vsfl.generators
    curriculum = make_curriculum("accel", ACCELConfig(buffer_size=16, replay_prob=1.0, min_fill_ratio=0.5))
    step = jax.jit(lambda s, r, k: curriculum.step(s, r, k, CALLBACKS))
    state, runner = curriculum.init(jax.random.key(0)), new_runner()
    for i in range(2):
        state, runner, metrics = step(state, runner, jax.random.key(i + 1))
    assert float(metrics["curriculum/edited"]) == 1.0
    children, parents = jax.tree.leaves(runner["score_levels"]), jax.tree.leaves(runner["train_levels"])
    assert not all(np.array_equal(c, p) for c, p in zip(children, parents, strict=True))


def test_registry_rejects_bad_requests():
    with pytest.raises(UserError, match="unknown curriculum method"):
        make_curriculum("plr++")
    with pytest.raises(UserError, match="needs a level pool"):
        make_curriculum("v-sfl", VSFLConfig())
    with pytest.raises(UserError, match="takes a PLRConfig"):
        make_curriculum("plr", ACCELConfig(), level_source=random_source)
    with pytest.raises(UserError, match="temperature"):
        PLRConfig(temperature=0.0)
    with pytest.raises(UserError, match="alpha"):
        VSFLConfig(alpha=1.0)
    with pytest.raises(UserError, match="score_function"):
        PLRConfig(score_function="regret")
    with pytest.raises(UserError, match="buffer_size"):
        SFLConfig(num_candidates=10, buffer_size=20)


@pytest.mark.parametrize("method", ["sfl", "v-sfl"])
def test_reevaluation_follows_a_given_iteration_and_stays_a_branch_under_vmap(method):
    curriculum, _ = build(method)  # update_interval 3
    key = jax.random.key(0)
    state, runner = curriculum.init(key), new_runner(CANDIDATES[method])
    step = jax.jit(lambda s, r, k, i: curriculum.step(s, r, k, CALLBACKS, iteration=i))
    _, runner, _ = step(state, runner, key, jnp.int32(5))
    assert int(runner["estimate_calls"]) == 0  # 5 % 3 != 0, whatever the state's own counter says
    _, runner, _ = step(state, runner, key, jnp.int32(6))
    assert int(runner["estimate_calls"]) == 1

    keys = jax.random.split(key, 2)
    states = jax.vmap(curriculum.init)(keys)
    runners = jax.vmap(lambda _: new_runner(CANDIDATES[method]))(keys)

    def vmapped(iteration_axis):
        return jax.vmap(lambda s, r, k, i: curriculum.step(s, r, k, CALLBACKS, iteration=i),
                        in_axes=(0, 0, 0, iteration_axis))

    shared = jax.make_jaxpr(vmapped(None))(states, runners, keys, jnp.int32(0))
    per_seed = jax.make_jaxpr(vmapped(0))(states, runners, keys, jnp.zeros(2, jnp.int32))
    # an unbatched iteration keeps the re-evaluation a real conditional; a batched one does not
    assert "cond[" in str(shared) and "cond[" not in str(per_seed)


def test_fixed_curricula_train_every_iteration_on_their_levels_and_add_no_metrics():
    from vsfl.curriculum.fixed import make_lane_level_curriculum, make_level_source_curriculum

    source = make_level_source_curriculum(random_source)
    assert source.init(jax.random.key(0)) is None
    state, runner, metrics = jax.jit(lambda r, k: source.step(None, r, k, CALLBACKS))(new_runner(), jax.random.key(1))
    assert state is None and int(runner["train_calls"]) == 1 and bool(runner["resampled"])
    assert sorted(metrics) == ["losses/stub"]
    assert len(set(np.asarray(runner["train_levels"].ball[:, 0]).tolist())) == NUM_ENVS  # a fresh level per env

    lane = make_lane_level_curriculum()
    with pytest.raises(ValueError, match="no level of its own"):
        lane.init(jax.random.key(0))
    levels = jax.vmap(with_ball_x)(jnp.asarray([150.0, 350.0]))  # two lanes, one level each
    step = jax.jit(jax.vmap(lambda s, r, k: lane.step(s, r, k, CALLBACKS), in_axes=(0, 0, None)))
    runners = jax.vmap(lambda _: new_runner())(jnp.arange(2))
    states, runners, metrics = step(levels, runners, jax.random.key(2))
    np.testing.assert_array_equal(np.asarray(states.ball), np.asarray(levels.ball))
    np.testing.assert_array_equal(np.asarray(runners["train_levels"].ball[:, :, 0]), [[150.0] * NUM_ENVS,
                                                                                      [350.0] * NUM_ENVS])
    assert not bool(runners["resampled"].any()) and sorted(metrics) == ["losses/stub"]
    assert make_lane_level_curriculum(levels).init(jax.random.key(0)) is levels
