"""Types shared by the curriculum strategies and the PPO layer that drives them.

Curriculum code never imports `vsfl.ppo`; PPO hands it these callables (all jittable, pure):

rollout_and_score(runner, key, levels: LevelArrays[B], train: bool, resample=None)
    -> (runner, LevelScores[B], metrics: dict[str, scalar])
    Resets env b to levels[b], runs `num_steps` policy steps with auto-reset to the SAME level
    (or, if `resample` is a jittable key -> LevelArrays function, to a fresh level per episode;
    then the scores refer to the initial levels only for the first episode), computes GAE and
    the scores; if `train` is True (a Python bool, static) it also does the PPO update on this
    rollout and counts the steps as training steps, otherwise as scoring steps (reported apart).
    B may differ from the number of training envs only when train=False.

estimate_success(runner, key, levels: LevelArrays[N]) -> (runner, success_rate f32[N], finished i32[N])
    Plays each level with the current stochastic policy for a fixed step budget (no gradients),
    counting those steps as scoring steps.

`runner` is a pytree owned by PPO (params, optimiser state, step counters); curricula pass it
through untouched.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax.numpy as jnp
from flax import struct

from vsfl.game.level_arrays import LevelArrays

PRNGKey = jnp.ndarray
Runner = Any
"""A pytree owned by PPO (params, optimiser state, step counters), passed through untouched."""
CurriculumState = Any
"""A pytree owned by the strategy (level buffer, counters, keys)."""
LevelSource = Callable[[PRNGKey], LevelArrays]
"""A jittable `key -> LevelArrays` (one unbatched level): the random generator or a pool sampler."""
Mutator = Callable[[PRNGKey, LevelArrays, int], LevelArrays]
"""A jittable `(key, level, n_edits) -> level` editor (ACCEL)."""


@struct.dataclass
class LevelScores:
    """Per-level statistics of one rollout on a batch of B levels (every leaf has shape [B])."""

    positive_value_loss: jnp.ndarray  # mean over the level's episodes of mean_t max(A_t, 0)
    l1_value_loss: jnp.ndarray  # same with |A_t|
    max_mc: jnp.ndarray  # mean_t (R_max - V_t), R_max = best discounted return seen on the level
    success_rate: jnp.ndarray  # solved episodes / finished episodes (0 when none finished)
    episodes_finished: jnp.ndarray  # int32: episodes that ended (solved or timed out) in the rollout
    mean_return: jnp.ndarray  # mean undiscounted (scaled) return of finished episodes


class Callbacks(NamedTuple):
    """What the PPO layer hands to `Curriculum.step`.

    rollout_and_score: see the module docstring.
    estimate_success:  see the module docstring.
    num_envs:          the number of training envs (a Python int): the batch size B of every
                       `rollout_and_score(..., train=True)` call.
    """

    rollout_and_score: Callable[..., tuple[Runner, LevelScores, dict]]
    estimate_success: Callable[..., tuple[Runner, jnp.ndarray, jnp.ndarray]]
    num_envs: int


class Curriculum(NamedTuple):
    """A curriculum strategy.

    name: the method name (`dr`, `plr`, `accel`, `sfl`, `v-uniform`, `v-plr`, `v-accel`, `v-sfl`).
    init: `key -> CurriculumState`, a pytree (buffer etc.).
    step: `(state, runner, key, callbacks, iteration=None) -> (state, runner, metrics)`, one PPO
          iteration's worth of curriculum; training branches call `rollout_and_score(...,
          train=True)` exactly once (PLR⊥'s new-level branch only scores); metrics are scalars,
          the curriculum's namespaced `curriculum/...` plus the training rollout's own. Jittable
          (callbacks are closed over statically).
          `iteration` (optional, i32[]): the PPO iteration index. SFL and V-SFL then schedule
          their re-evaluations on it instead of their own counter; pass it unbatched (vmap
          in_axes None) when vmapping over seeds, so that the re-evaluation stays a real
          `lax.cond` branch (a batched predicate makes vmap run both branches every iteration).
    """

    name: str
    init: Callable[[PRNGKey], CurriculumState]
    step: Callable[..., tuple[CurriculumState, Runner, dict]]
