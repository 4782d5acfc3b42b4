"""A tiny stand-in for `vsfl.game.env` with the same functions and an outcome that is known in
closed form, for the PPO tests that check bookkeeping (truncation bootstrap, auto-reset, score
arithmetic) exactly. The learning tests use the real env.

Rules: clicking action k >= 1 removes the k-th eliminable block (config order), reward -10; the
ball falls out -- success, +1000, terminated -- on the first decision after which no remaining
block lies under it (spans its x and is below it); each decision costs -0.4 (0.4 s at -1/s);
the episode is truncated after `max_decisions` decisions. Rewards are times `reward_scale`.
Observations follow the real env's layout (122 floats, removed blocks zero rows).
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from vsfl import constants as C
from vsfl.game.level_arrays import MAX_BLOCKS, LevelArrays


@struct.dataclass
class ToyParams:
    reward_scale: float = C.REWARD_SCALE
    max_decisions: int = struct.field(pytree_node=False, default=38)


@struct.dataclass
class ToyState:
    level: LevelArrays
    removed: jnp.ndarray
    decisions: jnp.ndarray


def eliminable_slots(level: LevelArrays) -> jnp.ndarray:
    """i32 [6]: block index of the k-th eliminable block (k = 1..6), -1 where there is none."""
    eli = jnp.logical_and(level.eliminable, level.block_exists)
    rank = jnp.cumsum(eli.astype(jnp.int32)) - 1
    slots = jnp.full((C.MAX_ELIMINABLE,), -1, jnp.int32)
    index = jnp.where(eli, rank, C.MAX_ELIMINABLE)  # out of range: dropped
    return slots.at[index].set(jnp.arange(MAX_BLOCKS, dtype=jnp.int32), mode="drop")


def observe(state: ToyState) -> jnp.ndarray:
    level = state.level
    present = jnp.logical_and(level.block_exists, ~state.removed)
    blocks = jnp.concatenate([level.block_a / 600, level.block_b / 600, jnp.full((MAX_BLOCKS, 1), 10 / 600),
                              level.eliminable[:, None].astype(jnp.float32), jnp.zeros((MAX_BLOCKS, 3))], axis=1)
    blocks = jnp.where(present[:, None], blocks, 0.0)
    x, y, r = level.ball
    ball_row = jnp.array([x, y, x, y, r]) / 600
    ball_row = jnp.concatenate([ball_row, jnp.array([0.0, 1.0, 0.0, 0.0])])
    rows = jnp.concatenate([blocks, jnp.zeros((1, 9))], axis=0)
    rows = rows.at[level.num_blocks].set(ball_row)
    slots = eliminable_slots(level)
    centres = (level.block_a + level.block_b) / 2 / 600
    points = jnp.where((slots >= 0)[:, None], centres[jnp.maximum(slots, 0)], 0.0)
    points = jnp.concatenate([jnp.zeros((1, 2)), points], axis=0)
    return jnp.clip(jnp.concatenate([rows.reshape(-1), points.reshape(-1)]), 0.0, 1.0).astype(jnp.float32)


def supported(state: ToyState) -> jnp.ndarray:
    level = state.level
    x, y, _ = level.ball
    lo = jnp.minimum(level.block_a[:, 0], level.block_b[:, 0])
    hi = jnp.maximum(level.block_a[:, 0], level.block_b[:, 0])
    below = jnp.minimum(level.block_a[:, 1], level.block_b[:, 1]) > y
    under = level.block_exists & ~state.removed & (lo <= x) & (x <= hi) & below
    return jnp.any(under)


def reset_to_level(key, level: LevelArrays, params: ToyParams):
    del key, params
    state = ToyState(level=level, removed=jnp.zeros((MAX_BLOCKS,), bool), decisions=jnp.zeros((), jnp.int32))
    return observe(state), state


def step(key, state: ToyState, action, params: ToyParams):
    del key
    slots = eliminable_slots(state.level)
    target = jnp.where(action >= 1, slots[jnp.maximum(action - 1, 0)], -1)
    hit = (target >= 0) & ~state.removed[jnp.maximum(target, 0)]
    removed = state.removed.at[jnp.maximum(target, 0)].set(state.removed[jnp.maximum(target, 0)] | hit)
    decisions = state.decisions + 1
    new_state = ToyState(level=state.level, removed=removed, decisions=decisions)
    solved = ~supported(new_state)
    terminated = solved
    truncated = ~solved & (decisions >= params.max_decisions)
    reward = (-0.4 - 10.0 * hit + 1000.0 * solved) * params.reward_scale
    info = {"solved": solved, "time_s": decisions * 0.4, "eliminations": hit.astype(jnp.int32)}
    return observe(new_state), new_state, reward.astype(jnp.float32), terminated, truncated, info


class ToyEnv:
    """The module-like object `vsfl.ppo` takes as `env`."""

    reset_to_level = staticmethod(reset_to_level)
    step = staticmethod(step)
