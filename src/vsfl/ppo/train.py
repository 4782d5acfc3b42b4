"""The training loop, PureJaxRL style: one training iteration is a pure function, a chunk of
iterations is a `lax.scan` of it, and the whole run is a scan of all iterations, so

    train = make_train(config)            # plain PPO on the template
    state, metrics = jax.jit(train)(key)  # or jax.jit(jax.vmap(train))(keys) for several seeds

Host code that logs and checkpoints (`vsfl.ppo.driver`) runs `Trainer.run_chunk` instead, one
jitted chunk of `iterations_per_chunk` iterations at a time.

An iteration either asks the curriculum (`Curriculum.step`, which calls `rollout_and_score` with
train=True exactly once) or, with no curriculum, trains on one rollout in which every episode
starts on a fresh level of the level source (a constant source is single-level PPO).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
from flax import struct

from vsfl.curriculum.types import Callbacks, Curriculum, LevelSource
from vsfl.ppo.config import PPOConfig
from vsfl.ppo.networks import Networks, make_networks
from vsfl.ppo.runner import Runner, init_runner
from vsfl.ppo.scoring import make_estimate_success, make_rollout_and_score


@struct.dataclass
class TrainState:
    """Everything a run carries between iterations (and all a resume needs besides the config):
    the learner, the curriculum's pytree (None without a curriculum) and the PRNG key."""

    runner: Runner
    curriculum_state: Any
    key: jax.Array


class Trainer(NamedTuple):
    """init: key -> TrainState. run_chunk: (state, num_iterations: static int) -> (state, metrics
    with a leading [num_iterations] axis). train: key -> (state, metrics [num_iterations]) for the
    whole run. All pure, jittable and vmappable over seeds."""

    config: PPOConfig
    networks: Networks
    init: Any
    run_chunk: Any
    train: Any


def constant_level_source(level) -> LevelSource:
    """A level source that always gives `level` (a LevelArrays or a Level)."""
    from vsfl.game.level_arrays import LevelArrays, from_level

    arrays = level if isinstance(level, LevelArrays) else from_level(level)
    return lambda key: arrays


def template_level_source() -> LevelSource:
    """The thesis template (`vsfl.game.builtin.template()`), as a constant level source."""
    from vsfl.game.builtin import template

    return constant_level_source(template())


def make_trainer(config: PPOConfig, curriculum: Curriculum | None = None, level_source: LevelSource | None = None,
                 env_params=None, env=None) -> Trainer:
    """A `Trainer` for `config`. Without a curriculum, `level_source` (default: the template)
    gives each episode's level. `env_params` defaults to `config.env_params()`; `env` to
    `vsfl.game.env`."""
    if curriculum is not None and level_source is not None:
        raise ValueError("give a curriculum (which owns its level source) or a level source, not both")
    networks = make_networks(config)
    env_params = config.env_params() if env_params is None else env_params
    rollout_and_score = make_rollout_and_score(config, env_params, networks, env=env)
    estimate_success = make_estimate_success(config, env_params, networks, env=env)
    callbacks = Callbacks(rollout_and_score=rollout_and_score, estimate_success=estimate_success,
                          num_envs=config.num_envs)
    if curriculum is None and level_source is None:
        level_source = template_level_source()

    def init(key: jax.Array) -> TrainState:
        params_key, curriculum_key, run_key = jax.random.split(key, 3)
        curriculum_state = None if curriculum is None else curriculum.init(curriculum_key)
        return TrainState(runner=init_runner(config, networks, params_key), curriculum_state=curriculum_state,
                          key=run_key)

    def iteration(state: TrainState, _unused=None):
        key, iteration_key = jax.random.split(state.key)
        if curriculum is None:
            level_key, rollout_key = jax.random.split(iteration_key)
            levels = jax.vmap(level_source)(jax.random.split(level_key, config.num_envs))
            runner, _, metrics = rollout_and_score(state.runner, rollout_key, levels, True, resample=level_source)
            curriculum_state = None
        else:
            curriculum_state, runner, metrics = curriculum.step(state.curriculum_state, state.runner, iteration_key,
                                                                callbacks)
        metrics = {**metrics, "charts/train_iterations": runner.train_iterations}
        return TrainState(runner=runner, curriculum_state=curriculum_state, key=key), metrics

    def run_chunk(state: TrainState, num_iterations: int):
        return jax.lax.scan(iteration, state, None, length=num_iterations)

    def train(key: jax.Array):
        return run_chunk(init(key), config.num_iterations)

    return Trainer(config=config, networks=networks, init=init, run_chunk=run_chunk, train=train)


def make_train(config: PPOConfig, curriculum: Curriculum | None = None, level_source: LevelSource | None = None,
               env_params=None, env=None):
    """`train(key) -> (TrainState, metrics)`: the whole run as one pure function (see module
    docstring)."""
    return make_trainer(config, curriculum, level_source, env_params, env).train
