"""The plain-flax reference towers (vsfl.ppo.reference_network) against the towers that train
(vsfl.ppo.networks on both kernels): the same parameters from the same key, the same logits and
values, the same gradients, on scenes with padded rows, empty scenes and both encoder forms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tests.native_required import built_or_skip

from vsfl.constants import MAX_OBJECTS, OBJECT_FEATURES, OBSERVATION_SIZE
from vsfl.ppo import native
from vsfl.ppo.config import PPOConfig
from vsfl.ppo.network_kernel import ROW_BY_ROW_MIN_SAMPLES
from vsfl.ppo.networks import make_networks
from vsfl.ppo.reference_network import reference_towers


@pytest.fixture(params=["xla", "native"])
def kernel(request):
    if request.param == "native":
        built_or_skip(native, "the native network kernel")
    return request.param


def observations(count: int, seed: int) -> jnp.ndarray:
    """Observations as the env gives them (features in [0, 1]), with padded (all-zero) object rows
    at random places, the first three scenes empty, and some click points at 0 (the no-op)."""
    rng = np.random.default_rng(seed)
    obs = rng.uniform(0.0, 1.0, (count, OBSERVATION_SIZE)).astype(np.float32)
    objects = obs[:, :MAX_OBJECTS * OBJECT_FEATURES].reshape(count, MAX_OBJECTS, OBJECT_FEATURES)
    objects[rng.uniform(size=(count, MAX_OBJECTS)) < 0.4] = 0.0
    objects[:3] = 0.0
    obs[:, MAX_OBJECTS * OBJECT_FEATURES:MAX_OBJECTS * OBJECT_FEATURES + 2] = 0.0
    return jnp.asarray(obs)


def trained(params: dict, scale: float = 3.0) -> dict:
    """Parameters larger than at initialisation (so every layer matters to the outputs) with
    non-zero biases."""
    leaves, tree = jax.tree.flatten(params)
    rng = np.random.default_rng(7)
    return jax.tree.unflatten(tree, [leaf * scale + 0.1 * rng.normal(size=leaf.shape).astype(np.float32)
                                     for leaf in leaves])


def reference_outputs(config, params, obs):
    towers = reference_towers(config)
    return (towers["actor"].apply({"params": params["actor"]}, obs),
            towers["critic"].apply({"params": params["critic"]}, obs)[..., 0])


@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_the_towers_initialise_the_reference_parameters(activation):
    """Same names, shapes, initialisers and keys: `Networks.init` equals the reference towers'
    init with the keys it splits, bit for bit."""
    config = PPOConfig(activation=activation)
    key = jax.random.PRNGKey(3)
    params = make_networks(config, kernel="xla").init(key)
    actor_key, critic_key = jax.random.split(key)
    dummy = jnp.zeros((1, OBSERVATION_SIZE), jnp.float32)
    towers = reference_towers(config)
    reference = {"actor": towers["actor"].init(actor_key, dummy)["params"],
                 "critic": towers["critic"].init(critic_key, dummy)["params"]}
    assert jax.tree.structure(params) == jax.tree.structure(reference)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(reference), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("count", [5, ROW_BY_ROW_MIN_SAMPLES])  # XLA's single-product and row-by-row forms
@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_the_towers_compute_the_reference_function(kernel, count, activation):
    config = PPOConfig(activation=activation)
    networks = make_networks(config, kernel=kernel)
    params = trained(networks.init(jax.random.PRNGKey(0)))
    obs = observations(count, 1)
    want_logits, want_value = reference_outputs(config, params, obs)
    scale = float(jnp.max(jnp.abs(want_logits)))
    for logits, value in [(networks.logits(params, obs), networks.value(params, obs)),
                          (networks.inference_logits(params, obs), networks.inference_value(params, obs))]:
        np.testing.assert_allclose(logits, want_logits, rtol=0, atol=2e-5 * scale)
        np.testing.assert_allclose(value, want_value, rtol=0, atol=2e-5 * float(jnp.max(jnp.abs(want_value))))


@pytest.mark.parametrize("count", [300, ROW_BY_ROW_MIN_SAMPLES + 100])
def test_the_towers_have_the_reference_gradients(kernel, count):
    """d loss / d params of a loss over both towers, against the reference's (tanh's derivative
    near saturation amplifies float32 rounding of the native kernel's tanh: 1e-3 of each
    gradient's scale there, 1e-5 on XLA)."""
    config = PPOConfig()
    networks = make_networks(config, kernel=kernel)
    params = trained(networks.init(jax.random.PRNGKey(1)), scale=2.0)
    obs = observations(count, 2)
    weights = jnp.asarray(np.random.default_rng(3).normal(size=(count, 8)).astype(np.float32))

    def loss(outputs):
        logits, value = outputs
        return jnp.sum(jnp.tanh(logits) * weights[:, :7]) + jnp.sum(value * weights[:, 7])

    got = jax.grad(lambda p: loss((networks.logits(p, obs), networks.value(p, obs))))(params)
    want = jax.grad(lambda p: loss(reference_outputs(config, p, obs)))(params)
    tolerance = 1e-3 if kernel == "native" else 1e-5
    flat_got, flat_want = jax.tree_util.tree_flatten_with_path(got)[0], jax.tree.leaves(want)
    for (path, a), b in zip(flat_got, flat_want, strict=True):
        scale = float(jnp.max(jnp.abs(b)))
        assert scale > 0.0, path
        assert float(jnp.max(jnp.abs(a - b))) <= tolerance * scale, jax.tree_util.keystr(path)
