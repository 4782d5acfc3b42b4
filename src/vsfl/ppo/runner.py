"""`Runner`: the PPO learner's state that travels through the jitted loop (and through a
curriculum, untouched), and the optimiser that updates it."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax
from flax import struct

from vsfl.ppo.config import PPOConfig
from vsfl.ppo.networks import Networks


@struct.dataclass
class Runner:
    """Parameters, optimiser state and step counters (all int32 scalars, or [S] under a vmap
    over seeds).

    train_iterations: rollouts trained on so far (the learning-rate schedule's clock).
    train_steps:      agent-steps of those rollouts.
    score_steps:      agent-steps spent only to score levels (no gradients), reported apart.
    gradient_steps:   optimiser steps applied (fewer than the slots when the KL stop fires).
    """

    params: dict
    opt_state: optax.OptState
    train_iterations: jnp.ndarray
    train_steps: jnp.ndarray
    score_steps: jnp.ndarray
    gradient_steps: jnp.ndarray


def make_optimizer(config: PPOConfig) -> optax.GradientTransformation:
    """Global-norm clip then Adam's moment scaling; the (annealed) learning rate is applied by
    the update itself (`learning_rate_at`), so its clock is the training iteration, not the
    optimiser's own step count."""
    return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.scale_by_adam(eps=config.adam_eps))


def learning_rate_at(config: PPOConfig, slot: jnp.ndarray) -> jnp.ndarray:
    """The learning rate of gradient-step slot `slot` = iteration x (epochs x minibatches) +
    epoch x minibatches + minibatch: linear from `learning_rate` at slot 0 to 0 after the run's
    last slot (constant when `anneal_lr` is off)."""
    if not config.anneal_lr:
        return jnp.asarray(config.learning_rate, jnp.float32)
    total = config.num_iterations * config.gradient_steps_per_iteration
    fraction = 1.0 - slot.astype(jnp.float32) / total
    return config.learning_rate * jnp.clip(fraction, 0.0, 1.0)


def init_runner(config: PPOConfig, networks: Networks, key: jax.Array) -> Runner:
    """Fresh parameters and optimiser state, counters at 0."""
    params = networks.init(key)
    zero = jnp.zeros((), jnp.int32)
    return Runner(params=params, opt_state=make_optimizer(config).init(params), train_iterations=zero,
                  train_steps=zero, score_steps=zero, gradient_steps=zero)


def runners_from_params(config: PPOConfig, params: dict) -> Runner:
    """Host function: learners [L] that start from `params` (leading lane axis; a checkpoint's,
    to fine-tune), with fresh optimiser states (one jitted program) and counters at 0. The
    params are kept as given, arrays and shardings, not copied through a jit."""
    zero = jnp.zeros((int(jax.tree.leaves(params)[0].shape[0]),), jnp.int32)
    return Runner(params=params, opt_state=jax.jit(jax.vmap(make_optimizer(config).init))(params),
                  train_iterations=zero, train_steps=zero, score_steps=zero, gradient_steps=zero)
