"""The update: all epochs run without a KL target; the remaining epochs are skipped once an
epoch's approximate KL exceeds it; Adam's count and the gradient-step counter agree."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsfl.ppo.config import PPOConfig
from vsfl.ppo.networks import make_networks
from vsfl.ppo.runner import init_runner
from vsfl.ppo.update import UPDATE_METRIC_KEYS, Batch, make_update

BASE = PPOConfig(num_envs=8, num_steps=16, num_minibatches=2, update_epochs=6, total_timesteps=8 * 16 * 10)


def batch(seed=0, size=128):
    rng = np.random.default_rng(seed)
    obs = rng.uniform(0, 1, size=(size, 122)).astype(np.float32)
    obs[:, 40:108] = 0.0
    return Batch(obs=jnp.asarray(obs), actions=jnp.asarray(rng.integers(0, 7, size), jnp.int32),
                 log_probs=jnp.full((size,), np.log(1 / 7), jnp.float32),
                 advantages=jnp.asarray(rng.normal(size=size), jnp.float32),
                 returns=jnp.asarray(rng.normal(size=size), jnp.float32), values=jnp.zeros((size,), jnp.float32))


def run(config):
    networks = make_networks(config)
    runner = init_runner(config, networks, jax.random.PRNGKey(0))
    runner = runner.replace(train_iterations=jnp.int32(3))
    return jax.jit(make_update(config, networks))(runner, jax.random.PRNGKey(1), batch())


def adam_count(runner):
    return int(runner.opt_state[1].count)


def test_all_epochs_run_when_the_kl_stays_under_the_target():
    runner, metrics = run(BASE.replace(target_kl=10.0, learning_rate=1e-5))
    assert set(metrics) == set(UPDATE_METRIC_KEYS)
    assert float(metrics["losses/epochs_run"]) == 6
    assert int(runner.gradient_steps) == 12 == adam_count(runner)
    # iteration 3 of 10, 12 slots per iteration: the schedule is at slot 36 of 120
    assert float(metrics["charts/learning_rate"]) == pytest.approx(1e-5 * (1 - 36 / 120), rel=1e-5)


def test_kl_stop_skips_the_remaining_epochs():
    runner, metrics = run(BASE.replace(target_kl=1e-9, learning_rate=1e-2))
    # Epoch 1's second minibatch sees the policy moved by the first: KL > 1e-9, stop after epoch 1.
    assert float(metrics["losses/epochs_run"]) == 1
    assert int(runner.gradient_steps) == 2 == adam_count(runner)
    assert float(metrics["losses/approx_kl"]) > 1e-9


def test_shuffled_indices_are_a_permutation_and_depend_on_the_key():
    from vsfl.ppo.update import shuffled_indices

    first = np.asarray(shuffled_indices(jax.random.PRNGKey(0), 5000))
    np.testing.assert_array_equal(np.sort(first), np.arange(5000))
    second = np.asarray(shuffled_indices(jax.random.PRNGKey(1), 5000))
    assert not np.array_equal(first, second)
    np.testing.assert_array_equal(first, shuffled_indices(jax.random.PRNGKey(0), 5000))  # deterministic
    # Uniform positions: every index lands in each half about equally often over many keys.
    keys = jax.random.split(jax.random.PRNGKey(2), 400)
    perms = np.asarray(jax.vmap(lambda k: shuffled_indices(k, 10))(keys))
    first_half = (perms[:, :5] == 0).any(axis=1).mean()
    assert 0.4 < first_half < 0.6


def test_shuffled_indices_place_every_index_anywhere_equally_often():
    """Over 16,000 keys, indices 0 and 15 of range(16) land in each of the 16 positions ~1,000
    times (within 5 standard deviations), and i + 1 follows i as often as chance allows."""
    from vsfl.ppo.update import shuffled_indices

    perms = np.asarray(jax.vmap(lambda k: shuffled_indices(k, 16))(jax.random.split(jax.random.PRNGKey(3), 16000)))
    for index in (0, 15):
        counts = np.bincount(np.argmax(perms == index, axis=1), minlength=16)
        assert np.all(np.abs(counts - 1000) < 5 * np.sqrt(1000 * 15 / 16)), counts
    long = np.asarray(jax.vmap(lambda k: shuffled_indices(k, 1000))(jax.random.split(jax.random.PRNGKey(4), 200)))
    assert np.mean(long[:, 1:] == long[:, :-1] + 1) < 3 / 1000


def test_the_shuffle_hash_is_a_bijection():
    from vsfl.ppo.update import _fmix32, _unfmix32

    x = jnp.asarray(np.random.default_rng(5).integers(0, 2**32, 100_000, dtype=np.uint64).astype(np.uint32))
    np.testing.assert_array_equal(_unfmix32(_fmix32(x)), x)
    np.testing.assert_array_equal(_fmix32(_unfmix32(x)), x)


def test_the_update_orders_minibatches_by_the_permutation_it_was_made_with():
    """The permutation is chosen once, by make_update: the default is shuffled_indices (the same
    bits as naming it); another permutation gives another update, and it is what is called."""
    from vsfl.ppo.update import shuffled_indices

    config = BASE.replace(target_kl=None, learning_rate=1e-3, update_epochs=2)
    networks = make_networks(config, kernel="xla")
    runner = init_runner(config, networks, jax.random.PRNGKey(0))
    calls = []

    def reversed_order(key, n):
        calls.append(n)
        return jnp.arange(n - 1, -1, -1, dtype=jnp.int32)

    def params_after(*permutation):
        update = jax.jit(make_update(config, networks, *permutation))
        return jax.tree.leaves(update(runner, jax.random.PRNGKey(1), batch())[0].params)

    default, named, other = params_after(), params_after(shuffled_indices), params_after(reversed_order)
    assert calls == [128]  # traced once, inside the epoch scan, on the whole batch
    for a, b in zip(default, named, strict=True):
        np.testing.assert_array_equal(a, b)
    assert any(not np.array_equal(a, b) for a, b in zip(default, other, strict=True))
