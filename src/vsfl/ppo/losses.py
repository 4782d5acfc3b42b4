"""The PPO objective on one minibatch: clipped surrogate, MSE value loss (no value clipping),
entropy bonus, and the diagnostics the update logs and the KL stop reads."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class LossTerms(NamedTuple):
    """Scalars of one minibatch. `total` is what is minimised:
    total = policy - ent_coef * entropy + vf_coef * value."""

    total: jnp.ndarray
    policy: jnp.ndarray
    value: jnp.ndarray
    entropy: jnp.ndarray
    approx_kl: jnp.ndarray
    clip_fraction: jnp.ndarray


def action_log_probs(logits: jnp.ndarray, actions: jnp.ndarray) -> jnp.ndarray:
    """log pi(a | s) [...] of integer actions [...] under logits [..., A]."""
    log_probs = jax.nn.log_softmax(logits, axis=-1)
    return jnp.take_along_axis(log_probs, actions[..., None].astype(jnp.int32), axis=-1)[..., 0]


def entropy(logits: jnp.ndarray) -> jnp.ndarray:
    """Entropy (nats) [...] of the categorical distributions with logits [..., A]."""
    log_probs = jax.nn.log_softmax(logits, axis=-1)
    return -jnp.sum(jnp.exp(log_probs) * log_probs, axis=-1)


def ppo_loss(logits: jnp.ndarray, values: jnp.ndarray, actions: jnp.ndarray, old_log_probs: jnp.ndarray,
             advantages: jnp.ndarray, returns: jnp.ndarray, clip_coef: float, vf_coef: float, ent_coef: float
             ) -> LossTerms:
    """PPO's loss on a minibatch of B samples.

    logits [B, A] and values [B] come from the current parameters; actions [B] (int), old_log_probs
    [B], advantages [B] and returns [B] from the rollout. With r = exp(log pi - old log pi):

        policy   = mean(max(-A r, -A clip(r, 1 - clip_coef, 1 + clip_coef)))
        value    = 0.5 mean((V - R)^2)     (MSE in CleanRL's and dcd's form, no clipping)
        entropy  = mean(H[pi])
        approx_kl = mean((r - 1) - log r)  (Schulman's unbiased, non-negative estimator)
        clip_fraction = mean(|r - 1| > clip_coef)
    """
    new_log_probs = action_log_probs(logits, actions)
    log_ratio = new_log_probs - old_log_probs
    ratio = jnp.exp(log_ratio)
    unclipped = -advantages * ratio
    clipped = -advantages * jnp.clip(ratio, 1.0 - clip_coef, 1.0 + clip_coef)
    policy_loss = jnp.mean(jnp.maximum(unclipped, clipped))
    value_loss = 0.5 * jnp.mean(jnp.square(values - returns))
    mean_entropy = jnp.mean(entropy(logits))
    total = policy_loss - ent_coef * mean_entropy + vf_coef * value_loss
    approx_kl = jnp.mean((ratio - 1.0) - log_ratio)
    clip_fraction = jnp.mean((jnp.abs(ratio - 1.0) > clip_coef).astype(jnp.float32))
    return LossTerms(total, policy_loss, value_loss, mean_entropy, approx_kl, clip_fraction)
