"""Robust Prioritized Level Replay (PLR⊥, the thesis' PLR+), and V-PLR over a pool.

Each iteration either
- scores fresh levels (new branch): `num_envs` levels from the source are rolled out with
  `train=False` (no gradient update from fresh levels: the "robust" in robust PLR) and offered to
  the buffer with their score; or
- replays (replay branch, probability `replay_prob` once the buffer is `min_fill_ratio` full):
  `num_envs` levels drawn from the replay distribution are rolled out with `train=True`, and
  their slots get the new scores.

ACCEL reuses this driver through `after_replay` (see `vsfl.curriculum.accel`). MaxMC's R_max is
whatever `rollout_and_score` puts in `LevelScores.max_mc` (the buffer keeps no return history).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import struct

from vsfl.curriculum import buffer as level_buffer
from vsfl.curriculum.common import cond_with_metrics, no_training_metrics, sample_levels, training_metrics
from vsfl.curriculum.config import PLRConfig
from vsfl.curriculum.scores import select_score
from vsfl.curriculum.types import Callbacks, Curriculum, LevelSource

AfterReplay = Callable[..., tuple[level_buffer.LevelBuffer, object, dict]]
"""`(buffer, runner, key, replayed_levels, callbacks) -> (buffer, runner, metrics)`, run at the
end of a replay branch (ACCEL's editor)."""


@struct.dataclass
class PLRState:
    buffer: level_buffer.LevelBuffer
    iteration: jnp.ndarray  # i32[] PPO iterations done
    replays: jnp.ndarray  # i32[] of which replay iterations (those that trained)


def make_plr(config: PLRConfig, level_source: LevelSource, name: str = "plr",
             after_replay: AfterReplay | None = None) -> Curriculum:
    """PLR⊥ over `level_source` (`key -> LevelArrays`); see the module docstring."""

    def offer(buffer, levels, scores):
        return level_buffer.insert_batch(buffer, levels, select_score(scores, config.score_function),
                                         config.temperature, config.staleness_coef, config.duplicate_check)

    def init(key):
        example = level_source(key)
        buffer = level_buffer.empty_buffer(example, config.buffer_size)
        return PLRState(buffer=buffer, iteration=jnp.zeros((), jnp.int32), replays=jnp.zeros((), jnp.int32))

    def step(state: PLRState, runner, key, callbacks: Callbacks, iteration=None):
        decide_key, new_key, replay_key = jax.random.split(key, 3)
        replay = level_buffer.should_replay(state.buffer, decide_key, config.replay_prob, config.min_fill_ratio)

        def on_new(buffer, runner):
            level_key, rollout_key = jax.random.split(new_key)
            levels = sample_levels(level_source, level_key, callbacks.num_envs)
            runner, scores, _ = callbacks.rollout_and_score(runner, rollout_key, levels, False)
            buffer, accepted = offer(buffer, levels, scores)
            metrics = {**no_training_metrics(),
                       "curriculum/new_mean_score": select_score(scores, config.score_function).mean(),
                       "curriculum/levels_inserted": accepted.sum().astype(jnp.int32)}
            return buffer, runner, metrics

        def on_replay(buffer, runner):
            sample_key, rollout_key, after_key = jax.random.split(replay_key, 3)
            buffer, slots = level_buffer.sample_replay(buffer, sample_key, callbacks.num_envs,
                                                       config.temperature, config.staleness_coef)
            levels = level_buffer.take_levels(buffer.levels, slots)
            runner, scores, rollout_metrics = callbacks.rollout_and_score(runner, rollout_key, levels, True)
            buffer = level_buffer.update_scores(buffer, slots, select_score(scores, config.score_function))
            metrics = {**rollout_metrics, **training_metrics(scores),
                       "curriculum/replay_mean_score": select_score(scores, config.score_function).mean(),
                       "curriculum/levels_inserted": jnp.asarray(0, jnp.int32)}
            if after_replay is not None:
                buffer, runner, extra = after_replay(buffer, runner, after_key, levels, callbacks)
                metrics = {**metrics, **extra,
                           "curriculum/levels_inserted": metrics["curriculum/levels_inserted"]
                           + extra.get("curriculum/children_inserted", 0)}
            return buffer, runner, metrics

        buffer, runner, metrics = cond_with_metrics(replay, on_replay, on_new, state.buffer, runner)
        state = PLRState(buffer=buffer, iteration=state.iteration + 1, replays=state.replays + replay)
        metrics = {**metrics, **buffer_metrics(buffer),
                   "curriculum/replay": replay.astype(jnp.float32),
                   "curriculum/replay_fraction": state.replays / state.iteration}
        return state, runner, metrics

    return Curriculum(name=name, init=init, step=step)


def buffer_metrics(buffer: level_buffer.LevelBuffer) -> dict[str, jnp.ndarray]:
    """`curriculum/buffer_*` summaries of a level buffer."""
    return {
        "curriculum/buffer_mean_score": level_buffer.mean_score(buffer),
        "curriculum/buffer_max_score": level_buffer.max_score(buffer),
        "curriculum/buffer_fill": level_buffer.num_filled(buffer) / buffer.capacity,
    }
