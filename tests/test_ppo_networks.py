"""The Appendix C networks: object order does not matter, action order does, no shared params.
Every test runs on both encoder kernels (xla, and native where it builds)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tests.native_required import built_or_skip

from vsfl.constants import MAX_OBJECTS, NUM_ACTIONS, OBJECT_FEATURES, OBSERVATION_SIZE
from vsfl.ppo import native
from vsfl.ppo.config import PPOConfig
from vsfl.ppo.networks import make_networks

OBJECT_PART = MAX_OBJECTS * OBJECT_FEATURES
PARAMS = make_networks(PPOConfig(), kernel="xla").init(jax.random.PRNGKey(0))
NETWORKS = None


@pytest.fixture(params=["xla", "native"], autouse=True)
def kernel(request):
    """Runs each test with NETWORKS on one kernel."""
    global NETWORKS
    if request.param == "native":
        built_or_skip(native, "the native network kernel")
    NETWORKS = make_networks(PPOConfig(), kernel=request.param)
    yield request.param
    NETWORKS = None


def observation(num_objects: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    objects = np.zeros((MAX_OBJECTS, OBJECT_FEATURES), np.float32)
    objects[:num_objects] = rng.uniform(0.05, 1.0, size=(num_objects, OBJECT_FEATURES))
    actions = rng.uniform(0.05, 1.0, size=(NUM_ACTIONS, 2)).astype(np.float32)
    actions[0] = 0.0  # the no-op
    return np.concatenate([objects.ravel(), actions.ravel()])


def with_objects(obs: np.ndarray, order: np.ndarray) -> np.ndarray:
    objects = obs[:OBJECT_PART].reshape(MAX_OBJECTS, OBJECT_FEATURES)[order]
    return np.concatenate([objects.ravel(), obs[OBJECT_PART:]])


def outputs(obs):
    obs = jnp.asarray(obs)
    return np.asarray(NETWORKS.logits(PARAMS, obs)), np.asarray(NETWORKS.value(PARAMS, obs))


def test_output_shapes():
    logits, value = outputs(np.stack([observation(5, 0), observation(9, 1)]))
    assert logits.shape == (2, NUM_ACTIONS) and value.shape == (2,)


def test_permuting_object_rows_changes_nothing():
    rng = np.random.default_rng(1)
    for seed, count in [(2, 3), (3, 9), (4, 12)]:
        obs = observation(count, seed)
        base_logits, base_value = outputs(obs)
        for _ in range(5):
            order = rng.permutation(MAX_OBJECTS)  # padding rows move too
            logits, value = outputs(with_objects(obs, order))
            np.testing.assert_allclose(logits, base_logits, rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(value, base_value, rtol=1e-5, atol=1e-6)


def test_zero_rows_are_ignored_but_real_rows_count():
    obs = observation(4, 5)
    _base_logits, base_value = outputs(obs)
    # Removing an object (zeroing its row, as elimination does) changes the output...
    removed = obs.copy()
    removed[OBJECT_FEATURES:2 * OBJECT_FEATURES] = 0.0
    assert not np.allclose(outputs(removed)[1], base_value)
    # ...while an all-zero scene pools to zeros and still gives finite outputs.
    empty = obs.copy()
    empty[:OBJECT_PART] = 0.0
    assert np.all(np.isfinite(outputs(empty)[0]))


def test_action_order_matters():
    obs = observation(6, 6)
    base_logits, base_value = outputs(obs)
    actions = obs[OBJECT_PART:].reshape(NUM_ACTIONS, 2).copy()
    actions[[1, 2]] = actions[[2, 1]]
    swapped = np.concatenate([obs[:OBJECT_PART], actions.ravel()])
    logits, value = outputs(swapped)
    assert not np.allclose(logits, base_logits, atol=1e-7)
    assert not np.allclose(value, base_value, atol=1e-7)


def test_actor_and_critic_share_no_parameters():
    actor_leaves = jax.tree.leaves(PARAMS["actor"])
    critic_leaves = jax.tree.leaves(PARAMS["critic"])
    assert len(actor_leaves) == len(critic_leaves)  # same shape of tower...
    assert all(a.shape == c.shape or a.shape[-1] == NUM_ACTIONS for a, c in zip(actor_leaves, critic_leaves))
    obs = jnp.asarray(observation(5, 7))[None]
    grads = jax.grad(lambda p: NETWORKS.logits(p, obs).sum())(PARAMS)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(grads["critic"]))  # ...no shared leaf
    assert any(float(jnp.abs(g).max()) > 0.0 for g in jax.tree.leaves(grads["actor"]))
    assert OBSERVATION_SIZE == obs.shape[-1]


def test_row_by_row_and_single_product_forms_agree():
    """Batches at or above ROW_BY_ROW_MIN_SAMPLES take the row-by-row path; the same samples
    padded below it take the single-product path. Both must give the same outputs and gradients."""
    from vsfl.ppo.network_kernel import ROW_BY_ROW_MIN_SAMPLES

    big = np.stack([observation(1 + i % MAX_OBJECTS, i) for i in range(ROW_BY_ROW_MIN_SAMPLES)])
    big[3, :OBJECT_PART] = 0.0  # an empty scene pools to zeros on both paths
    small = big[:8]
    logits_big, value_big = outputs(big)
    logits_small, value_small = outputs(small)
    np.testing.assert_allclose(logits_big[:8], logits_small, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(value_big[:8], value_small, rtol=1e-5, atol=1e-6)

    def loss(params, obs):
        return jnp.sum(NETWORKS.logits(params, obs)[:8] ** 2) + jnp.sum(NETWORKS.value(params, obs)[:8] ** 2)

    grad_big = jax.grad(loss)(PARAMS, jnp.asarray(big))
    grad_small = jax.grad(loss)(PARAMS, jnp.asarray(small))
    for a, b in zip(jax.tree.leaves(grad_big), jax.tree.leaves(grad_small), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("outputs_", [7, 1])
def test_narrow_affine_has_the_gradients_of_a_dense_layer(outputs_):
    """The heads' affine map with its own VJP: value and all three gradients equal those of
    x @ kernel + bias differentiated by JAX, with leading batch dims and under vmap."""
    from vsfl.ppo.networks import narrow_affine

    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.normal(size=(2, 5, 6, 32)).astype(np.float32))
    kernel = jnp.asarray(rng.normal(size=(2, 32, outputs_)).astype(np.float32))
    bias = jnp.asarray(rng.normal(size=(2, outputs_)).astype(np.float32))
    weights = jnp.asarray(rng.normal(size=(5, 6, outputs_)).astype(np.float32))

    def loss(affine, x, kernel, bias):
        return jnp.sum(jnp.tanh(affine(x, kernel, bias)) * weights)

    plain = lambda x, k, b: jnp.dot(x, k) + b
    for affine in (narrow_affine, plain):
        assert affine(x[0], kernel[0], bias[0]).shape == (5, 6, outputs_)
    want = jax.vmap(jax.value_and_grad(lambda *a: loss(plain, *a), argnums=(0, 1, 2)))(x, kernel, bias)
    got = jax.vmap(jax.value_and_grad(lambda *a: loss(narrow_affine, *a), argnums=(0, 1, 2)))(x, kernel, bias)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
