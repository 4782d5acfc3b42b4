"""Full-length random-policy rollouts straight on the training env, for checking the work queue.

Every episode runs all 38 decisions of `vsfl.game.env.step` (a finished episode's steps do
nothing), with the same action sequences as `random_policy` (keyed by seed, level index and
rollout index). No early stop, no queue: a plain `vmap` over episodes and `scan` over decisions.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from vsfl.game import env as E
from vsfl.game.level_arrays import LevelArrays
from vsfl.grounding.random_policy import bucket, job_key, random_action


@functools.cache
def _episodes(params: E.EnvParams):
    def episode(level: LevelArrays, key: jax.Array):
        _, state = E.reset_to_level(key, level, params)

        def body(carry, decision):
            state, solved = carry
            _, state, _, terminated, _, _ = E.step(key, state, random_action(key, decision), params)
            return (state, solved | terminated), None

        (_, solved), _ = jax.lax.scan(body, (state, jnp.zeros((), bool)), jnp.arange(params.max_decisions))
        return solved

    return jax.jit(jax.vmap(episode))


def full_length_solved(
    levels: LevelArrays,
    rollouts: int,
    seed: int = 0,
    level_ids: np.ndarray | None = None,
    params: E.EnvParams | None = None,
) -> np.ndarray:
    """(L, rollouts) bool: whether each episode of the uniform random policy solves its level
    within 15 s, on `levels` (batched LevelArrays, L) keyed by `level_ids` (default 0..L-1)."""
    params = E.EnvParams() if params is None else params
    n_levels = int(levels.ball.shape[0])
    ids = np.arange(n_levels) if level_ids is None else np.asarray(level_ids)
    episodes = n_levels * rollouts
    padded = bucket(episodes)  # a few compiled shapes for many calls
    level_of = np.concatenate([np.repeat(np.arange(n_levels), rollouts), np.zeros(padded - episodes, int)])
    rollout_of = np.concatenate([np.tile(np.arange(rollouts), n_levels), np.zeros(padded - episodes, int)])
    keys = jax.vmap(job_key, in_axes=(None, 0, 0))(seed, jnp.asarray(ids[level_of]), jnp.asarray(rollout_of))
    batch = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)[level_of]), levels)
    solved = np.asarray(_episodes(params)(batch, keys))[:episodes]
    return solved.reshape(n_levels, rollouts)
