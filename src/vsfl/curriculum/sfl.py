"""Sampling For Learnability (SFL, Rutherford et al.), counts as in the thesis' §5.2 text.

Every `update_interval` iterations (starting at iteration 0): draw `num_candidates` fresh levels,
estimate each one's success rate p with the current stochastic policy (`estimate_success`, no
gradients, counted as scoring steps by PPO), and keep the `buffer_size` (K) of highest
learnability p(1 - p); a candidate with no finished episode is excluded (`scores.sfl_top_k`).
Every iteration trains (`train=True`, no per-episode resampling) on `num_buffer_envs` levels drawn
uniformly with replacement from the valid top-K levels plus fresh levels for the other envs
(all fresh when no candidate finished an episode).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from vsfl.curriculum.buffer import take_levels
from vsfl.curriculum.common import cond_with_metrics, sample_levels, training_metrics, where_levels
from vsfl.curriculum.config import SFLConfig
from vsfl.curriculum.scores import learnability, sfl_top_k
from vsfl.curriculum.types import Callbacks, Curriculum, LevelSource
from vsfl.errors import UserError
from vsfl.game.level_arrays import LevelArrays


@struct.dataclass
class SFLState:
    levels: LevelArrays  # [K] the top-K levels of the last evaluation
    learnability: jnp.ndarray  # f32[K] their p (1 - p)
    valid: jnp.ndarray  # bool[K] the slot holds a level that finished an episode
    iteration: jnp.ndarray  # i32[] PPO iterations done
    refreshes: jnp.ndarray  # i32[] learnability evaluations done


def make_sfl(config: SFLConfig, level_source: LevelSource, name: str = "sfl") -> Curriculum:
    """SFL over `level_source` (`key -> LevelArrays`); see the module docstring."""

    def init(key):
        placeholder = sample_levels(level_source, key, config.buffer_size)
        return SFLState(levels=placeholder, learnability=jnp.zeros(config.buffer_size, jnp.float32),
                        valid=jnp.zeros(config.buffer_size, bool), iteration=jnp.zeros((), jnp.int32),
                        refreshes=jnp.zeros((), jnp.int32))

    def step(state: SFLState, runner, key, callbacks: Callbacks, iteration=None):
        if config.num_buffer_envs > callbacks.num_envs:
            raise UserError(f"sfl num_buffer_envs={config.num_buffer_envs} exceeds the "
                            f"{callbacks.num_envs} training envs")
        refresh_key, pick_key, fresh_key, rollout_key = jax.random.split(key, 4)

        def refresh(state, runner):
            candidate_key, estimate_key = jax.random.split(refresh_key)
            candidates = sample_levels(level_source, candidate_key, config.num_candidates)
            runner, success_rate, finished = callbacks.estimate_success(runner, estimate_key, candidates)
            indices, top_learnability, valid = sfl_top_k(success_rate, finished, config.buffer_size)
            state = state.replace(levels=take_levels(candidates, indices), learnability=top_learnability,
                                  valid=valid, refreshes=state.refreshes + 1)
            counted = finished > 0
            success = jnp.where(counted, success_rate, 0.0)
            num_counted = jnp.maximum(counted.sum(), 1)
            return state, runner, {
                "curriculum/sfl_refreshed": jnp.asarray(1.0, jnp.float32),
                "curriculum/sfl_candidates_mean_learnability": jnp.where(counted, learnability(success), 0.0).sum()
                / num_counted,
                "curriculum/sfl_candidates_finished_fraction": counted.mean(),
                "curriculum/sfl_candidates_mean_success": success.sum() / num_counted,
            }

        def keep(state, runner):
            return state, runner, {"curriculum/sfl_refreshed": jnp.asarray(0.0, jnp.float32)}

        due = (state.iteration if iteration is None else iteration) % config.update_interval == 0
        state, runner, metrics = cond_with_metrics(due, refresh, keep, state, runner)

        num_envs = callbacks.num_envs
        has_valid = state.valid.any()
        weights = jnp.where(has_valid, state.valid.astype(jnp.float32), 1.0)
        picks = jax.random.choice(pick_key, config.buffer_size, (num_envs,), p=weights / weights.sum())
        from_buffer = (jnp.arange(num_envs) < config.num_buffer_envs) & has_valid
        levels = where_levels(from_buffer, take_levels(state.levels, picks),
                              sample_levels(level_source, fresh_key, num_envs))
        runner, scores, rollout_metrics = callbacks.rollout_and_score(runner, rollout_key, levels, True)

        valid_count = jnp.maximum(state.valid.sum(), 1)
        metrics = {**rollout_metrics, **metrics, **training_metrics(scores),
                   "curriculum/sfl_top_k_mean_learnability": jnp.where(state.valid, state.learnability, 0.0).sum()
                   / valid_count,
                   "curriculum/sfl_top_k_valid_fraction": state.valid.mean(),
                   "curriculum/sfl_buffer_env_fraction": from_buffer.mean(),
                   "curriculum/sfl_refreshes": state.refreshes}
        return state.replace(iteration=state.iteration + 1), runner, metrics

    return Curriculum(name=name, init=init, step=step)
