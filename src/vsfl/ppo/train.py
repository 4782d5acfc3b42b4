"""The one training path, PureJaxRL style: a training iteration is a pure function
`step(state, iteration) -> (state, metrics)`, and a whole run is a `lax.scan` of it, so

    train = make_train(config)            # plain PPO on the template
    state, metrics = jax.jit(train)(key)  # or jax.jit(jax.vmap(train))(keys) for several seeds

Every iteration asks a curriculum (`Curriculum.step`, which calls `rollout_and_score` with
train=True at most once and gets the iteration index). Without one, it is
`vsfl.curriculum.fixed.make_level_source_curriculum(level_source)`: one rollout in which every
episode starts on a fresh level of the level source (a constant source, the default template, is
single-level PPO).

The host loop of `vsfl train` and `vsfl finetune` (`vsfl.experiments.loop.run_loop`: metrics,
checkpoints, evaluation, resume) runs the same `step` in jitted chunks over a lane axis, with the
iteration index unbatched, starting from `Train.init_lanes` (fresh lanes, one per seed) or
`Train.start_lanes` (given parameters: fine-tuning).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from vsfl.curriculum.fixed import make_level_source_curriculum
from vsfl.curriculum.types import Callbacks, Curriculum, LevelSource
from vsfl.ppo.config import PPOConfig
from vsfl.ppo.networks import Networks, make_networks
from vsfl.ppo.runner import Runner, init_runner, runners_from_params
from vsfl.ppo.scoring import make_estimate_success, make_rollout_and_score


@struct.dataclass
class TrainState:
    """Everything a run carries between iterations (and all a resume needs besides the config):
    the learner, the curriculum's pytree (None for a level source) and the PRNG key."""

    runner: Runner
    curriculum_state: Any
    key: jax.Array


@dataclasses.dataclass(frozen=True, eq=False)
class Train:
    """What `make_train` returns. Calling it is `train`.

    config:   the PPO config.
    networks: the actor and critic (`make_networks(config)`), for evaluating the state's params.
    init:     key -> TrainState: fresh parameters, curriculum state and run key, split from `key`.
    step:     (TrainState, iteration i32[]) -> (TrainState, metrics of scalars): one iteration.
              The iteration index goes to `Curriculum.step(..., iteration=index)`; pass it
              unbatched (vmap in_axes None) when vmapping over seeds, so that SFL's and V-SFL's
              re-evaluation stays a real `lax.cond`. Metrics hold the curriculum's and the
              training rollout's, and `charts/train_iterations`.
    train:    key -> (TrainState, metrics [num_iterations]): `init` then `config.num_iterations`
              steps (iteration 0, 1, ...) in one `lax.scan`.
    init_lanes: host function, keys [L] -> TrainState [L]: `jax.vmap(init)(keys)`, computed as
              two jitted programs, the runner's (the same for every curriculum, so a persistent
              compilation cache serves every method) and the curriculum's.
    start_lanes: host function, (params [L], keys [L], curriculum_state [L] = None) ->
              TrainState [L]: lanes that start from given parameters (a checkpoint's, to
              fine-tune; `ppo.runner.runners_from_params`: a fresh optimiser, counters at 0),
              `keys` as their run keys and `curriculum_state` as given (None: none).

    init, step and train are pure, jittable and vmappable.
    """

    config: PPOConfig
    networks: Networks
    init: Callable[[jax.Array], TrainState]
    step: Callable[[TrainState, jax.Array], tuple[TrainState, dict]]
    train: Callable[[jax.Array], tuple[TrainState, dict]]
    init_lanes: Callable[[jax.Array], TrainState]
    start_lanes: Callable[..., TrainState]

    def __call__(self, key: jax.Array) -> tuple[TrainState, dict]:
        return self.train(key)


def seed_keys(seeds) -> jax.Array:
    """The PRNG keys [len(seeds)] of integer seeds, `jax.random.PRNGKey(seed)` each."""
    return jnp.stack([jax.random.PRNGKey(s) for s in seeds])


def constant_level_source(level) -> LevelSource:
    """A level source that always gives `level` (a LevelArrays or a Level)."""
    from vsfl.game.level_arrays import LevelArrays, from_level

    arrays = level if isinstance(level, LevelArrays) else from_level(level)
    return lambda key: arrays


def template_level_source() -> LevelSource:
    """The thesis template (`vsfl.game.builtin.template()`), as a constant level source."""
    from vsfl.game.builtin import template

    return constant_level_source(template())


def make_train(config: PPOConfig, curriculum: Curriculum | None = None, level_source: LevelSource | None = None,
               env_params=None, env=None) -> Train:
    """The `Train` of `config` driven by `curriculum`, or, without one, by fresh levels of
    `level_source` for every episode (default: the template). `env_params` defaults to
    `config.env_params()`; `env` to `vsfl.game.env`."""
    if curriculum is not None and level_source is not None:
        raise ValueError("give a curriculum (which owns its level source) or a level source, not both")
    if curriculum is None:
        curriculum = make_level_source_curriculum(template_level_source() if level_source is None else level_source)
    networks = make_networks(config)
    env_params = config.env_params() if env_params is None else env_params
    callbacks = Callbacks(rollout_and_score=make_rollout_and_score(config, env_params, networks, env=env),
                          estimate_success=make_estimate_success(config, env_params, networks, env=env),
                          num_envs=config.num_envs)

    def init(key: jax.Array) -> TrainState:
        params_key, curriculum_key, run_key = jax.random.split(key, 3)
        return TrainState(runner=init_runner(config, networks, params_key),
                          curriculum_state=curriculum.init(curriculum_key), key=run_key)

    def init_lanes(keys: jax.Array) -> TrainState:
        params_keys, curriculum_keys, run_keys = jnp.moveaxis(jax.vmap(lambda k: jax.random.split(k, 3))(keys), 1, 0)
        runner = jax.jit(jax.vmap(lambda k: init_runner(config, networks, k)))(params_keys)
        return TrainState(runner=runner, curriculum_state=jax.jit(jax.vmap(curriculum.init))(curriculum_keys),
                          key=run_keys)

    def start_lanes(params, keys: jax.Array, curriculum_state=None) -> TrainState:
        return TrainState(runner=runners_from_params(config, params), curriculum_state=curriculum_state, key=keys)

    def step(state: TrainState, iteration: jax.Array) -> tuple[TrainState, dict]:
        key, iteration_key = jax.random.split(state.key)
        curriculum_state, runner, metrics = curriculum.step(state.curriculum_state, state.runner, iteration_key,
                                                            callbacks, iteration=iteration)
        metrics = {**metrics, "charts/train_iterations": runner.train_iterations}
        return TrainState(runner=runner, curriculum_state=curriculum_state, key=key), metrics

    def train(key: jax.Array):
        return jax.lax.scan(step, init(key), jnp.arange(config.num_iterations, dtype=jnp.int32))

    return Train(config=config, networks=networks, init=init, step=step, train=train, init_lanes=init_lanes,
                 start_lanes=start_lanes)
