"""Domain randomisation (DR), and V-Uniform when the source draws from a pool (thesis §5.2).

Every iteration trains on fresh levels from the source; with `resample_per_episode` each env
also draws a fresh level at every episode reset (`rollout_and_score(..., resample=source)`), so
the training scores describe only the first episode of each env.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from vsfl.curriculum.common import sample_levels, training_metrics
from vsfl.curriculum.config import DRConfig
from vsfl.curriculum.types import Callbacks, Curriculum, LevelSource


@struct.dataclass
class DRState:
    iteration: jnp.ndarray  # i32[] PPO iterations done


def make_dr(config: DRConfig, level_source: LevelSource, name: str = "dr") -> Curriculum:
    """DR over `level_source` (`key -> LevelArrays`)."""

    def init(key):
        return DRState(iteration=jnp.zeros((), jnp.int32))

    def step(state: DRState, runner, key, callbacks: Callbacks, iteration=None):
        level_key, rollout_key = jax.random.split(key)
        levels = sample_levels(level_source, level_key, callbacks.num_envs)
        resample = level_source if config.resample_per_episode else None
        runner, scores, rollout_metrics = callbacks.rollout_and_score(runner, rollout_key, levels, True,
                                                                      resample=resample)
        metrics = {**rollout_metrics, **training_metrics(scores)}
        return DRState(iteration=state.iteration + 1), runner, metrics

    return Curriculum(name=name, init=init, step=step)
