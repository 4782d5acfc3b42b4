"""Generalised advantage estimation over a rollout, with time-limit truncation handled right.

An episode ends in one of two ways. Termination (the ball fell out: solved) has no future:
nothing is bootstrapped. Truncation (the 15 s limit) is not an end of the task: the return
continues past it, so the step bootstraps with the critic's value of the truncated episode's
final observation (`truncation_values`, computed by the rollout before the auto-reset replaced
that observation). Either way the advantage recursion stops at the boundary: the next step
belongs to a fresh episode.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def next_state_values(values: jnp.ndarray, truncated: jnp.ndarray, truncation_values: jnp.ndarray,
                      last_value: jnp.ndarray) -> jnp.ndarray:
    """V(s_{t+1}) of each step [T, N]: the value of the next step's observation, the value of the
    final observation where the step was truncated, and `last_value` [N] after the last step."""
    following = jnp.concatenate([values[1:], last_value[None]], axis=0)
    return jnp.where(truncated, truncation_values, following)


def gae(rewards: jnp.ndarray, values: jnp.ndarray, terminated: jnp.ndarray, truncated: jnp.ndarray,
        truncation_values: jnp.ndarray, last_value: jnp.ndarray, gamma: float, gae_lambda: float
        ) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Advantages and value targets of a rollout.

    rewards, values, truncation_values: f32 [T, N]; terminated, truncated: bool [T, N] (the step
    t -> t+1 ended its episode that way; both may be true, termination wins); last_value: f32 [N],
    the value of the observation after the last step. truncation_values is read only where
    truncated.

        delta_t = r_t + gamma (1 - terminated_t) V(s_{t+1}) - V(s_t)
        A_t     = delta_t + gamma lambda (1 - done_t) A_{t+1},   done = terminated | truncated

    Returns (advantages, returns = advantages + values), both f32 [T, N].
    """
    next_values = next_state_values(values, truncated, truncation_values, last_value)
    alive = 1.0 - terminated.astype(values.dtype)
    deltas = rewards + gamma * alive * next_values - values
    continues = 1.0 - jnp.logical_or(terminated, truncated).astype(values.dtype)

    def backward(advantage_next, step):
        delta, cont = step
        advantage = delta + gamma * gae_lambda * cont * advantage_next
        return advantage, advantage

    _, advantages = jax.lax.scan(backward, jnp.zeros_like(last_value), (deltas, continues), reverse=True)
    return advantages, advantages + values
