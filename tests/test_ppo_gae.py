"""GAE: the lax.scan equals a plain Python loop, and truncation bootstraps (not terminates)."""

import jax.numpy as jnp
import numpy as np
import pytest

from vsfl.ppo.gae import gae

GAMMA, LAMBDA = 0.99, 0.995


def gae_loop(rewards, values, terminated, truncated, truncation_values, last_value, gamma, lam):
    """The textbook backward loop, one env at a time, written without arrays tricks."""
    T, N = rewards.shape
    advantages = np.zeros((T, N))
    for n in range(N):
        running = 0.0
        for t in reversed(range(T)):
            if terminated[t, n]:
                next_value = 0.0
            elif truncated[t, n]:
                next_value = truncation_values[t, n]
            elif t == T - 1:
                next_value = last_value[n]
            else:
                next_value = values[t + 1, n]
            delta = rewards[t, n] + gamma * next_value - values[t, n]
            if terminated[t, n] or truncated[t, n]:
                running = delta
            else:
                running = delta + gamma * lam * running
            advantages[t, n] = running
    return advantages


def test_scan_equals_python_loop_with_terminations_and_truncations():
    rng = np.random.default_rng(0)
    T, N = 64, 5
    rewards = rng.normal(size=(T, N)).astype(np.float32)
    values = rng.normal(size=(T, N)).astype(np.float32)
    truncation_values = rng.normal(size=(T, N)).astype(np.float32)
    last_value = rng.normal(size=N).astype(np.float32)
    terminated = rng.random((T, N)) < 0.08
    truncated = (rng.random((T, N)) < 0.08) & ~terminated
    truncated[-1, 0], terminated[-1, 1] = True, True  # boundaries on the last step too
    advantages, returns = gae(jnp.asarray(rewards), jnp.asarray(values), jnp.asarray(terminated),
                              jnp.asarray(truncated), jnp.asarray(truncation_values), jnp.asarray(last_value),
                              GAMMA, LAMBDA)
    expected = gae_loop(rewards, values, terminated, truncated, truncation_values, last_value, GAMMA, LAMBDA)
    np.testing.assert_allclose(np.asarray(advantages), expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(returns), expected + values, rtol=1e-5, atol=1e-5)


def test_truncation_bootstraps_from_the_final_observation_and_stops_the_recursion():
    # One env, 3 steps: the episode is truncated after step 1; a fresh one starts at step 2.
    rewards = jnp.array([[1.0], [2.0], [3.0]])
    values = jnp.array([[0.5], [0.25], [4.0]])
    truncated = jnp.array([[False], [True], [False]])
    terminated = jnp.zeros((3, 1), bool)
    truncation_values = jnp.array([[0.0], [10.0], [0.0]])  # V(final obs of the truncated episode)
    last_value = jnp.array([2.0])
    adv, _ = gae(rewards, values, terminated, truncated, truncation_values, last_value, 0.5, 0.5)
    # hand-computed: step 2: 3 + 0.5*2 - 4 = 0; step 1: 2 + 0.5*10 - 0.25 = 6.75 (no recursion past
    # the boundary); step 0: 1 + 0.5*0.25 - 0.5 + 0.25 * 6.75 = 2.3125
    np.testing.assert_allclose(np.asarray(adv[:, 0]), [2.3125, 6.75, 0.0], rtol=1e-6)


def test_termination_does_not_bootstrap_even_when_also_truncated():
    rewards = jnp.array([[1.0]])
    values = jnp.array([[0.25]])
    both = jnp.array([[True]])
    adv, ret = gae(rewards, values, both, both, jnp.array([[100.0]]), jnp.array([50.0]), 0.9, 0.9)
    assert float(adv[0, 0]) == pytest.approx(0.75)
    assert float(ret[0, 0]) == pytest.approx(1.0)
