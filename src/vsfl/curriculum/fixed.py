"""The two curricula that do not adapt: what plain PPO and fine-tuning (thesis §5.3) train on.

* `make_level_source_curriculum(source)`: every iteration trains on `num_envs` fresh levels of
  `source`, and every episode reset draws a fresh level too (`rollout_and_score(...,
  resample=source)`). A constant source is single-level PPO; a pool source is multi-task
  fine-tuning. Its state is None.
* `make_lane_level_curriculum(level)`: every env plays one level, every episode, every
  iteration (single-task fine-tuning). Its state IS that level (an unbatched `LevelArrays`),
  so the lanes of one vmapped program each hold their own: start each lane with its level as
  the curriculum state (`vsfl.ppo.train.Train.start_lanes`); `init` gives `level` to every lane.

Neither scores levels nor adds metrics of its own: an iteration's metrics are its training
rollout's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vsfl.curriculum.common import sample_levels
from vsfl.curriculum.types import Callbacks, Curriculum, LevelSource
from vsfl.game.level_arrays import LevelArrays


def make_level_source_curriculum(source: LevelSource, name: str = "level-source") -> Curriculum:
    """Fresh levels of `source` (`key -> LevelArrays`) for every env and every episode."""

    def init(key):
        return None

    def step(state, runner, key, callbacks: Callbacks, iteration=None):
        level_key, rollout_key = jax.random.split(key)
        levels = sample_levels(source, level_key, callbacks.num_envs)
        runner, _scores, metrics = callbacks.rollout_and_score(runner, rollout_key, levels, True, resample=source)
        return state, runner, metrics

    return Curriculum(name=name, init=init, step=step)


def make_lane_level_curriculum(level: LevelArrays | None = None, name: str = "lane-level") -> Curriculum:
    """Every env on the level held as the state. `level`: what `init` gives (None: the lanes'
    levels are given as their curriculum states, and `init` raises)."""

    def init(key):
        if level is None:
            raise ValueError("this lane-level curriculum has no level of its own: start each lane with its level "
                             "as the curriculum state")
        return level

    def step(state: LevelArrays, runner, key, callbacks: Callbacks, iteration=None):
        _level_key, rollout_key = jax.random.split(key)  # the key split of a level-source iteration
        levels = jax.tree.map(lambda x: jnp.broadcast_to(x, (callbacks.num_envs,) + x.shape), state)
        runner, _scores, metrics = callbacks.rollout_and_score(runner, rollout_key, levels, True)
        return state, runner, metrics

    return Curriculum(name=name, init=init, step=step)
