"""The functional env: observation identical to I-PHYRE's wrapper, actions, timing, reward,
termination vs truncation, auto-reset, determinism, single trace; and the Gymnasium env."""

import random

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsfl import constants as C
from vsfl.game import env as E
from vsfl.game import rules
from vsfl.game.builtin import iphyre_fast_games, template
from vsfl.game.level import Level
from vsfl.game.level_arrays import from_level
from vsfl.game.pymunk_env import PymunkEnv, wrapper_observation

PARAMS = E.EnvParams()
KEY = jax.random.PRNGKey(0)


def fast_levels():
    try:
        return {"hole_hard": template(), **iphyre_fast_games()}
    except ImportError:
        return {"hole_hard": template()}


def test_observation_equals_iphyre_wrapper_for_the_same_state():
    iphyre_sim = pytest.importorskip("iphyre.simulator")
    import iphyre.games as G

    observe = jax.jit(rules.observation)
    for name, level in fast_levels().items():
        G.PARAS.setdefault(name, level.to_dict())
        actions = iphyre_sim.IPHYRE(name, 60).get_action_space()
        reference = iphyre_sim.IPHYRE(name, 60)
        rows = reference.reset()
        arrays = from_level(level)
        rng = random.Random(name)
        for step in range(400):
            expected = wrapper_observation(rows, actions)  # I-PHYRE's on-the-fly wrapper processing
            ball = np.asarray(reference.space.bodies[-1].position, np.float32)
            active = np.zeros(11, bool)
            for slot in reference.eli_mask[:-1]:
                active[slot] = True
            got = np.asarray(observe(arrays, jnp.asarray(active), jnp.asarray(ball)))
            np.testing.assert_array_equal(got, expected, err_msg=f"{name} step {step}")
            click = actions[rng.randrange(7)] if rng.random() < 0.05 else [0.0, 0.0]
            rows, _, done = reference.step(click)
            if done:
                break


def test_action_points_are_the_eliminable_centres_in_config_order():
    points = np.asarray(rules.action_points(from_level(template())))
    assert points.shape == (7, 2)
    np.testing.assert_allclose(points[0], [0, 0])
    np.testing.assert_allclose(points[1], [215.0, 175.0])  # ramp
    np.testing.assert_allclose(points[2], [160.0, 115.0])  # stopper
    np.testing.assert_allclose(points[3:], 0.0)


def test_click_rule_first_overlapping_block_and_no_end_caps():
    level = Level.from_dict({
        "block": [[[100, 300], [300, 300]], [[200, 200], [200, 400]], [[400, 300], [500, 300]]],
        "ball": [[50, 50, 10]], "eli": [0, 1, 1, 0], "dynamic": [0, 0, 0, 1]})
    arrays = from_level(level)
    active = arrays.block_exists
    click = lambda p, act=active: int(rules.clicked_block(arrays, act, jnp.asarray(p, jnp.float32)))
    assert click((200.0, 300.0)) == 1  # block 0 is fixed; block 1 crosses there
    assert click((450.0, 300.0)) == 2
    assert click((505.0, 300.0)) == -1  # past the end: caps are not clickable
    assert click((450.0, 311.0)) == -1  # outside the 20 px thick rectangle
    assert click((0.0, 0.0)) == -1
    assert click((200.0, 300.0), active.at[1].set(False)) == -1


def test_step_reward_elimination_and_success():
    obs, state = E.reset_to_level(KEY, from_level(template()), PARAMS)
    step = jax.jit(lambda s, a: E.step(KEY, s, a, PARAMS))
    obs, state, reward, term, trunc, info = step(state, 2)  # click the stopper
    assert int(info["eliminations"]) == 1
    assert float(reward) == pytest.approx((-0.1 * 4 - 10.0) * C.REWARD_SCALE, rel=1e-6)
    assert np.all(np.asarray(obs)[9:18] == 0.0)  # the stopper's row (slot 1) is zeroed
    assert not bool(state.physics.block_active[1])
    obs, state, reward, *_ = step(state, 0)
    assert float(reward) == pytest.approx(-0.4 * C.REWARD_SCALE, rel=1e-6)
    # Wait for the ball to reach the ramp's end, then click the ramp away: it falls into the hole.
    for _ in range(7):
        obs, state, reward, term, trunc, info = step(state, 0)
    obs, state, reward, term, trunc, info = step(state, 1)
    total_solved = bool(term)
    for _ in range(30):
        if total_solved:
            break
        obs, state, reward, term, trunc, info = step(state, 0)
        total_solved = bool(term)
    assert total_solved and not bool(trunc)
    assert float(reward) > 0.9  # +1000 x 0.001 on the success step
    assert float(state.physics.position[1]) > 600.0
    # Stepping a finished episode changes nothing and pays nothing.
    _, after, reward, term, trunc, _ = step(state, 0)
    assert float(reward) == 0.0 and not bool(term) and not bool(trunc)
    assert int(after.frame) == int(state.frame)


def test_truncation_at_15_seconds_after_38_decisions():
    _obs, state = E.reset_to_level(KEY, from_level(template()), PARAMS)
    step = jax.jit(lambda s: E.step(KEY, s, 0, PARAMS))
    for decision in range(1, 39):
        _obs, state, reward, term, trunc, info = step(state)
        assert not bool(term)
        assert bool(trunc) == (decision == 38)
    assert int(state.frame) == 900
    assert float(info["time_s"]) == pytest.approx(15.0)
    # The 38th decision ran the last 12 frames: two env steps of -0.1.
    assert float(reward) == pytest.approx(-0.2 * C.REWARD_SCALE, rel=1e-6)
    assert PARAMS.max_decisions == 38


def test_auto_reset_starts_a_fresh_episode_on_the_given_level():
    level = from_level(template())
    _, state = E.reset_to_level(KEY, level, PARAMS)
    state = state.replace(frame=jnp.int32(888))
    obs, new_state, _reward, _term, trunc, _info = E.auto_reset_step(KEY, state, jnp.int32(0), PARAMS, level)
    assert bool(trunc)
    assert int(new_state.frame) == 0
    fresh_obs, _ = E.reset_to_level(KEY, level, PARAMS)
    np.testing.assert_array_equal(np.asarray(obs), np.asarray(fresh_obs))


def rollout(key, level, n=60):
    _, state = E.reset_to_level(key, level, PARAMS)

    def body(state, key):
        k1, k2 = jax.random.split(key)
        action = jax.random.randint(k1, (), 0, C.NUM_ACTIONS)
        obs, state, reward, term, trunc, _ = E.auto_reset_step(k2, state, action, PARAMS, level)
        return state, (obs, reward, term, trunc)

    return jax.lax.scan(body, state, jax.random.split(key, n))[1]


def test_same_key_same_rollout_and_batched_equals_single():
    level = from_level(template())
    run = jax.jit(rollout, static_argnums=2)
    a = run(jax.random.PRNGKey(3), level, 60)
    b = run(jax.random.PRNGKey(3), level, 60)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    keys = jax.random.split(jax.random.PRNGKey(4), 3)
    batched = jax.jit(jax.vmap(lambda k: rollout(k, level, 60)))(keys)
    single = run(keys[1], level, 60)
    np.testing.assert_allclose(np.asarray(batched[0][1]), np.asarray(single[0]), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(batched[2][1]), np.asarray(single[2]))


def test_jitted_batched_step_traces_once():
    traces = []

    @jax.jit
    def batched_step(keys, states, actions):
        traces.append(1)
        return jax.vmap(lambda k, s, a: E.step(k, s, a, PARAMS))(keys, states, actions)

    level = from_level(template())
    keys = jax.random.split(KEY, 8)
    _, states = jax.vmap(lambda k: E.reset_to_level(k, level, PARAMS))(keys)
    for i in range(4):
        _, states, *_ = batched_step(keys, states, jnp.full(8, i % 3, jnp.int32))
    assert len(traces) == 1


def test_jax_env_matches_pymunk_env_decision_by_decision():
    level = template()
    reference = PymunkEnv(level)
    obs_ref, _ = reference.reset()
    obs, state = E.reset_to_level(KEY, from_level(level), PARAMS)
    np.testing.assert_array_equal(np.asarray(obs), obs_ref)
    step = jax.jit(lambda s, a: E.step(KEY, s, a, PARAMS))
    actions = [0, 2, 0, 0, 0, 0, 0, 0, 0, 1] + [0] * 28
    for a in actions:
        obs, state, reward, term, trunc, _ = step(state, a)
        obs_ref, reward_ref, term_ref, trunc_ref, _ = reference.step(a)
        np.testing.assert_allclose(np.asarray(obs), obs_ref, atol=2e-5)
        assert float(reward) == pytest.approx(reward_ref, abs=1e-7)
        assert (bool(term), bool(trunc)) == (term_ref, trunc_ref)
        if term_ref or trunc_ref:
            break
    assert term_ref


@pytest.mark.parametrize("backend", ["jax", "pymunk"])
def test_gymnasium_env_passes_the_checker(backend):
    from gymnasium.utils.env_checker import check_env

    from vsfl.game.gym_env import VsflEnv

    env = VsflEnv(template(), backend=backend, render_mode="rgb_array")
    check_env(env, skip_render_check=False)
    obs, _ = env.reset(seed=1)
    assert obs.shape == (122,) and obs.dtype == np.float32
    assert env.render().shape == (600, 600, 3)
    with pytest.raises(ValueError, match="outside"):
        env.step(7)
