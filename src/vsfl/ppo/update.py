"""The PPO update of one rollout: `update_epochs` passes over the batch in `num_minibatches`
shuffled minibatches, stopping early (the remaining epochs skipped under `lax.cond`, which is a
mask under a vmap over seeds) once an epoch's mean approximate KL exceeds `target_kl`.

The minibatch permutation is a function chosen once, when the update is made
(`make_update(..., permutation=...)`; `shuffled_indices` unless another is given), as the
networks' kernel is chosen once when they are made."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from vsfl.ppo.config import PPOConfig
from vsfl.ppo.losses import LossTerms, ppo_loss
from vsfl.ppo.networks import Networks
from vsfl.ppo.runner import Runner, learning_rate_at, make_optimizer

UPDATE_METRIC_KEYS = (
    "losses/total", "losses/policy", "losses/value", "losses/entropy", "losses/approx_kl",
    "losses/last_epoch_approx_kl", "losses/clip_fraction", "losses/grad_norm", "losses/explained_variance",
    "losses/epochs_run", "charts/learning_rate",
)
"""The metrics `update` returns, in order."""


@struct.dataclass
class Batch:
    """Flattened training samples, every leaf [B] (obs [B, 122])."""

    obs: jnp.ndarray
    actions: jnp.ndarray
    log_probs: jnp.ndarray
    advantages: jnp.ndarray
    returns: jnp.ndarray
    values: jnp.ndarray


_FMIX_MULTIPLIERS = (0x85EBCA6B, 0xC2B2AE35)
_FMIX_INVERSES = (0xA5CB9243, 0x7ED1B41D)  # their inverses modulo 2**32


def _fmix32(h: jnp.ndarray) -> jnp.ndarray:
    """MurmurHash3's 32-bit finaliser: a bijection of uint32 with full avalanche."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(_FMIX_MULTIPLIERS[0])
    h = h ^ (h >> 13)
    h = h * jnp.uint32(_FMIX_MULTIPLIERS[1])
    return h ^ (h >> 16)


def _unfmix32(h: jnp.ndarray) -> jnp.ndarray:
    """The inverse of `_fmix32`."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(_FMIX_INVERSES[1])
    h = h ^ (h >> 13) ^ (h >> 26)
    h = h * jnp.uint32(_FMIX_INVERSES[0])
    return h ^ (h >> 16)


def shuffled_indices(key: jax.Array, n: int) -> jnp.ndarray:
    """A random permutation of range(n) (n < 2**31): the indices in the order of a keyed bijective
    hash of them (two MurmurHash3 finaliser rounds around two random 32-bit keys). The hashes are
    distinct, so one plain sort of them, inverted back to indices, is a permutation; XLA:CPU sorts
    one uint32 array faster than it argsorts random keys, which the update does once per epoch
    (benchmarks/RESULTS.md)."""
    k = jax.random.bits(key, (2,), jnp.uint32)
    hashed = _fmix32(_fmix32(jnp.arange(n, dtype=jnp.uint32) ^ k[0]) ^ k[1])
    return (_unfmix32(_unfmix32(jnp.sort(hashed)) ^ k[1]) ^ k[0]).astype(jnp.int32)


Permutation = Callable[[jax.Array, int], jnp.ndarray]
"""(key, n) -> a permutation of range(n), int32 [n]: the order of an epoch's samples."""


def make_update(config: PPOConfig, networks: Networks, permutation: Permutation = shuffled_indices):
    """Build `update(runner, key, batch) -> (runner, metrics)`: the gradient steps of one training
    iteration (the runner's `train_iterations` is this iteration's index; the caller increments
    it). metrics: `losses/...` scalars averaged over the minibatches of the epochs that ran.
    `permutation` orders each epoch's samples before they are cut into minibatches."""
    optimizer = make_optimizer(config)
    num_minibatches, minibatch_size = config.num_minibatches, config.minibatch_size

    def loss_fn(params, minibatch: Batch):
        logits = networks.logits(params, minibatch.obs)
        values = networks.value(params, minibatch.obs)
        advantages = minibatch.advantages
        if config.normalize_advantages:
            advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        terms = ppo_loss(logits, values, minibatch.actions, minibatch.log_probs, advantages, minibatch.returns,
                         config.clip_coef, config.vf_coef, config.ent_coef)
        return terms.total, terms

    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)

    def update(runner: Runner, key: jax.Array, batch: Batch):
        first_slot = runner.train_iterations * config.gradient_steps_per_iteration

        def gradient_step(carry, minibatch_and_slot):
            params, opt_state = carry
            minibatch, slot = minibatch_and_slot
            (_, terms), grads = grad_fn(params, minibatch)
            updates, opt_state = optimizer.update(grads, opt_state, params)
            learning_rate = learning_rate_at(config, slot)
            params = jax.tree.map(lambda p, u: p - learning_rate * u, params, updates)
            return (params, opt_state), (terms, optax.tree.norm(grads))

        def run_epoch(params, opt_state, epoch_key, epoch):
            order = permutation(epoch_key, batch.actions.shape[0])
            minibatches = jax.tree.map(
                lambda x: jnp.take(x, order, axis=0).reshape((num_minibatches, minibatch_size) + x.shape[1:]), batch)
            slots = first_slot + epoch * num_minibatches + jnp.arange(num_minibatches)
            (params, opt_state), (terms, grad_norms) = jax.lax.scan(gradient_step, (params, opt_state),
                                                                   (minibatches, slots))
            return params, opt_state, jax.tree.map(jnp.mean, terms), jnp.mean(grad_norms)

        def skip_epoch(params, opt_state, epoch_key, epoch):
            nothing = LossTerms(*(jnp.zeros((), jnp.float32) for _ in LossTerms._fields))
            return params, opt_state, nothing, jnp.zeros((), jnp.float32)

        def epoch_body(carry, epoch_and_key):
            params, opt_state, stopped = carry
            epoch, epoch_key = epoch_and_key
            params, opt_state, terms, grad_norm = jax.lax.cond(stopped, skip_epoch, run_epoch, params, opt_state,
                                                               epoch_key, epoch)
            ran = jnp.logical_not(stopped)
            if config.target_kl is not None:
                stopped = jnp.logical_or(stopped, terms.approx_kl > config.target_kl)
            return (params, opt_state, stopped), (terms, grad_norm, ran)

        epochs = jnp.arange(config.update_epochs)
        carry = (runner.params, runner.opt_state, jnp.zeros((), bool))
        (params, opt_state, _), (terms, grad_norms, ran) = jax.lax.scan(
            epoch_body, carry, (epochs, jax.random.split(key, config.update_epochs)))

        epochs_run = jnp.sum(ran.astype(jnp.int32))
        weights = ran.astype(jnp.float32) / jnp.maximum(epochs_run, 1)
        mean_terms = jax.tree.map(lambda x: jnp.sum(x * weights), terms)
        last_kl = terms.approx_kl[jnp.maximum(epochs_run - 1, 0)]
        residual = batch.returns - batch.values
        explained_variance = 1.0 - jnp.var(residual) / jnp.maximum(jnp.var(batch.returns), 1e-12)
        metrics = {
            "losses/total": mean_terms.total,
            "losses/policy": mean_terms.policy,
            "losses/value": mean_terms.value,
            "losses/entropy": mean_terms.entropy,
            "losses/approx_kl": mean_terms.approx_kl,
            "losses/last_epoch_approx_kl": last_kl,
            "losses/clip_fraction": mean_terms.clip_fraction,
            "losses/grad_norm": jnp.sum(grad_norms * weights),
            "losses/explained_variance": explained_variance,
            "losses/epochs_run": epochs_run.astype(jnp.float32),
            "charts/learning_rate": learning_rate_at(config, first_slot),
        }
        assert tuple(metrics) == UPDATE_METRIC_KEYS
        runner = runner.replace(params=params, opt_state=opt_state,
                                gradient_steps=runner.gradient_steps + epochs_run * num_minibatches)
        return runner, metrics

    return update
