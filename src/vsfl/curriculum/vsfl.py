"""V-SFL (thesis §4.3): learnability-weighted sampling from a pre-generated level pool.

Every `update_interval` (I) iterations, starting at iteration 0: subsample the pool without
replacement to a buffer B of `subsample_size` (N') levels, estimate each one's success rate p
with the current stochastic policy (`estimate_success`, no gradients, scoring steps), and weight
it by p^alpha (1 - p)^(1 - alpha) (`scores.vsfl_weight`; a level with no finished episode gets
weight 0). Every iteration trains (`train=True`) on `num_envs` levels, each drawn from B in
proportion to the weights, or, with probability `uniform_prob` (rho), uniformly from the whole
pool instead. While every weight in B is 0 (the policy solves all or none of them), B is
sampled uniformly.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from vsfl.curriculum.buffer import take_levels
from vsfl.curriculum.common import cond_with_metrics, pool_size, training_metrics
from vsfl.curriculum.config import VSFLConfig
from vsfl.curriculum.scores import vsfl_weight
from vsfl.curriculum.types import Callbacks, Curriculum
from vsfl.game.level_arrays import LevelArrays

LEARNABLE_BAND = 0.2
"""A level counts as learnable when its success estimate is within this distance of alpha."""


@struct.dataclass
class VSFLState:
    buffer_indices: jnp.ndarray  # i32[N'] pool indices of the buffer B
    weights: jnp.ndarray  # f32[N'] p^alpha (1 - p)^(1 - alpha), 0 for never-finished levels
    success_rate: jnp.ndarray  # f32[N'] the estimates p
    iteration: jnp.ndarray  # i32[] PPO iterations done
    refreshes: jnp.ndarray  # i32[] evaluations done


@struct.dataclass
class OnlineVSFLState(VSFLState):
    """`VSFLState` with the pool in it (online V-SFL, see the module docstring)."""

    pool: LevelArrays  # LevelArrays[C]: the first pool_count levels are real, the rest padding
    pool_count: jnp.ndarray  # i32[] levels in the pool
    consumed: jnp.ndarray  # i32[] entries of the accepted-levels file taken up by the host


def subsample_indices(key: jnp.ndarray, count: jnp.ndarray, capacity: int, num: int) -> jnp.ndarray:
    """`num` distinct indices drawn uniformly without replacement from [0, count) (count a
    traced i32[] with num <= count <= capacity): the first `num` of a random order of the
    capacity slots in which every slot at or past `count` comes last."""
    order = jnp.where(jnp.arange(capacity) < count, jax.random.uniform(key, (capacity,)), 2.0)
    return jax.lax.top_k(-order, num)[1].astype(jnp.int32)


def learnable_share(success_rate: jnp.ndarray, weights: jnp.ndarray, alpha: float,
                    mask: jnp.ndarray | None = None) -> jnp.ndarray:
    """The share of levels (of those where `mask`, NaN when none) with weight > 0 and success
    within `LEARNABLE_BAND` of alpha."""
    learnable = (weights > 0) & (jnp.abs(success_rate - alpha) <= LEARNABLE_BAND)
    mask = jnp.ones_like(learnable) if mask is None else mask
    total = mask.sum()
    return jnp.where(total > 0, (learnable & mask).sum() / jnp.maximum(total, 1), jnp.nan).astype(jnp.float32)


def sample_pool_indices(key: jnp.ndarray, weights: jnp.ndarray, buffer_indices: jnp.ndarray, pool_size: int,
                        uniform_prob: float, num: int) -> tuple[jnp.ndarray, jnp.ndarray]:
    """`num` pool indices: each, with probability `uniform_prob`, uniform over [0, pool_size),
    otherwise `buffer_indices[j]` with j drawn in proportion to `weights` (uniformly when all
    weights are 0). Returns (indices i32[num], uniform bool[num] which ones were uniform)."""
    mix_key, weighted_key, uniform_key = jax.random.split(key, 3)
    uniform = jax.random.bernoulli(mix_key, uniform_prob, (num,))
    total = weights.sum()
    p = jnp.where(total > 0, weights / jnp.maximum(total, jnp.finfo(jnp.float32).tiny), 1.0 / weights.shape[0])
    weighted = buffer_indices[jax.random.choice(weighted_key, weights.shape[0], (num,), p=p)]
    anywhere = jax.random.randint(uniform_key, (num,), 0, pool_size)
    return jnp.where(uniform, anywhere, weighted).astype(jnp.int32), uniform


def padded_pool(pool: LevelArrays, capacity: int) -> LevelArrays:
    """`pool` (leading axis P <= capacity) padded to `capacity` with copies of its first level."""
    size = pool_size(pool)
    if capacity < size:
        raise ValueError(f"an online pool's capacity ({capacity}) must hold its {size} initial levels")
    return jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[:1], capacity - size, axis=0)]), pool)


def make_vsfl(config: VSFLConfig, pool: LevelArrays, name: str = "v-sfl", capacity: int | None = None) -> Curriculum:
    """V-SFL over a stacked `pool` (leading axis P); see the module docstring. `capacity`:
    online V-SFL, the pool held in the state (`OnlineVSFLState`) padded to `capacity` levels,
    `pool_count` starting at P."""
    size = pool_size(pool)
    subsample = min(config.subsample_size, size)
    online = capacity is not None
    initial_pool = padded_pool(pool, capacity) if online else None

    def init(key):
        fields = dict(buffer_indices=jnp.zeros(subsample, jnp.int32), weights=jnp.zeros(subsample, jnp.float32),
                      success_rate=jnp.zeros(subsample, jnp.float32), iteration=jnp.zeros((), jnp.int32),
                      refreshes=jnp.zeros((), jnp.int32))
        if not online:
            return VSFLState(**fields)
        return OnlineVSFLState(**fields, pool=initial_pool, pool_count=jnp.asarray(size, jnp.int32),
                               consumed=jnp.zeros((), jnp.int32))

    def pool_of(state):
        return state.pool if online else pool

    def count_of(state):
        return state.pool_count if online else size

    def step(state: VSFLState, runner, key, callbacks: Callbacks, iteration=None):
        refresh_key, pick_key, rollout_key = jax.random.split(key, 3)

        def refresh(state, runner):
            subsample_key, estimate_key = jax.random.split(refresh_key)
            if online:
                indices = subsample_indices(subsample_key, state.pool_count, capacity, subsample)
            else:
                indices = jax.random.choice(subsample_key, size, (subsample,), replace=False).astype(jnp.int32)
            candidates = take_levels(pool_of(state), indices)
            runner, success_rate, finished = callbacks.estimate_success(runner, estimate_key, candidates)
            weights = jnp.where(finished > 0, vsfl_weight(success_rate, config.alpha), 0.0)
            state = state.replace(buffer_indices=indices, weights=weights.astype(jnp.float32),
                                  success_rate=jnp.where(finished > 0, success_rate, 0.0).astype(jnp.float32),
                                  refreshes=state.refreshes + 1)
            return state, runner, {"curriculum/vsfl_refreshed": jnp.asarray(1.0, jnp.float32),
                                   "curriculum/vsfl_finished_fraction": (finished > 0).mean()}

        def keep(state, runner):
            return state, runner, {"curriculum/vsfl_refreshed": jnp.asarray(0.0, jnp.float32)}

        due = (state.iteration if iteration is None else iteration) % config.update_interval == 0
        state, runner, metrics = cond_with_metrics(due, refresh, keep, state, runner)

        indices, uniform = sample_pool_indices(pick_key, state.weights, state.buffer_indices, count_of(state),
                                               config.uniform_prob, callbacks.num_envs)
        levels = take_levels(pool_of(state), indices)
        runner, scores, rollout_metrics = callbacks.rollout_and_score(runner, rollout_key, levels, True)

        total = jnp.maximum(state.weights.sum(), jnp.finfo(jnp.float32).tiny)
        metrics = {**rollout_metrics, **metrics, **training_metrics(scores),
                   "curriculum/vsfl_buffer_mean_weight": state.weights.mean(),
                   "curriculum/vsfl_buffer_mean_success": state.success_rate.mean(),
                   # the weighted mean success of B: where the sampler's mass sits
                   "curriculum/vsfl_sampled_mean_success": (state.weights * state.success_rate).sum() / total,
                   "curriculum/vsfl_uniform_fraction": uniform.mean(),
                   "curriculum/vsfl_refreshes": state.refreshes,
                   "curriculum/vsfl_learnable_share": learnable_share(state.success_rate, state.weights, config.alpha)}
        if online:
            added = state.buffer_indices >= size  # B's levels that the online generator added
            metrics.update({"curriculum/vsfl_pool_size": state.pool_count,
                            "curriculum/vsfl_buffer_online_share": added.mean(),
                            "curriculum/vsfl_online_learnable_share":
                                learnable_share(state.success_rate, state.weights, config.alpha, added)})
        return state.replace(iteration=state.iteration + 1), runner, metrics

    return Curriculum(name=name, init=init, step=step)
