"""The game's rules on padded levels, as pure jittable functions: where each action clicks,
which block a click removes, the observation, success.

All functions act on one level (`LevelArrays` without a batch axis); batch with `jax.vmap`.
They mirror I-PHYRE 0.2.3 (`iphyre.simulator.IPHYRE`) and its on-the-fly RL wrapper.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vsfl import constants as C
from vsfl.game.level_arrays import MAX_BLOCKS, LevelArrays


def block_centres(level: LevelArrays) -> jnp.ndarray:
    """(MAX_BLOCKS, 2) centre of each block slot (padding slots give (0, 0))."""
    return (level.block_a + level.block_b) * 0.5


def action_points(level: LevelArrays) -> jnp.ndarray:
    """(NUM_ACTIONS, 2) click positions in pixels: row 0 is the no-op (0, 0), row k the centre
    of the k-th eliminable block in config order, padding rows (0, 0) -- I-PHYRE's action list."""
    eliminable = level.eliminable & level.block_exists
    rank = jnp.cumsum(eliminable.astype(jnp.int32))  # 1-based action index of each eliminable block
    slot = jnp.arange(1, C.NUM_ACTIONS)[:, None] == rank[None, :]  # (6, MAX_BLOCKS)
    chosen = slot & eliminable[None, :]
    centres = block_centres(level)
    points = jnp.sum(jnp.where(chosen[:, :, None], centres[None, :, :], 0.0), axis=1)
    return jnp.concatenate([jnp.zeros((1, 2), jnp.float32), points], axis=0)


def clicked_block(level: LevelArrays, block_active: jnp.ndarray, point: jnp.ndarray) -> jnp.ndarray:
    """I-PHYRE's elimination rule: the index of the first block (in config order) that is still
    present, eliminable, and whose rectangle (end caps excluded) strictly contains `point`;
    -1 when none does or when `point` is (0, 0) (I-PHYRE's no-op)."""
    centre = block_centres(level)
    along = level.block_a - level.block_b
    length = jnp.sqrt(jnp.sum(along * along, axis=-1))
    unit = along / jnp.where(length > 0, length, 1.0)[:, None]
    rel = point[None, :] - centre
    dot = jnp.abs(jnp.sum(rel * unit, axis=-1))
    cross = jnp.abs(rel[:, 0] * unit[:, 1] - rel[:, 1] * unit[:, 0])
    hit = block_active & level.eliminable & (dot < length / 2) & (cross < C.BLOCK_RADIUS)
    is_click = jnp.any(point != 0.0)
    first = jnp.argmax(hit)
    return jnp.where(is_click & jnp.any(hit), first, -1).astype(jnp.int32)


def object_rows(level: LevelArrays, block_active: jnp.ndarray, ball_xy: jnp.ndarray) -> jnp.ndarray:
    """(MAX_OBJECTS, 9) raw I-PHYRE object rows [x1, y1, x2, y2, r, eli, dynamic, joint, spring]
    in pixels: blocks in their slots (zero rows once eliminated), the ball in slot `num_blocks`,
    padding zero."""
    block_rows = jnp.concatenate(
        [
            level.block_a,
            level.block_b,
            jnp.full((MAX_BLOCKS, 1), C.BLOCK_RADIUS, jnp.float32),
            level.eliminable[:, None].astype(jnp.float32),
            jnp.zeros((MAX_BLOCKS, 3), jnp.float32),
        ],
        axis=1,
    )
    block_rows = jnp.where(block_active[:, None], block_rows, 0.0)
    block_rows = jnp.concatenate([block_rows, jnp.zeros((1, C.OBJECT_FEATURES), jnp.float32)], axis=0)
    x, y, r = ball_xy[0], ball_xy[1], level.ball[2]
    ball_row = jnp.stack([x, y, x, y, r, 0.0, 1.0, 0.0, 0.0]).astype(jnp.float32)
    is_ball_slot = jnp.arange(C.MAX_OBJECTS) == level.num_blocks
    return jnp.where(is_ball_slot[:, None], ball_row[None, :], block_rows)


def _divide_exactly(x: jnp.ndarray, divisor: jnp.ndarray) -> jnp.ndarray:
    """IEEE division. XLA rewrites division by a constant (or a broadcast scalar) as a
    multiplication by its reciprocal, one ulp off; a full-shape divisor behind a barrier keeps
    true division, bit-identical to the wrapper's numpy."""
    return x / jax.lax.optimization_barrier(divisor)


def observation(level: LevelArrays, block_active: jnp.ndarray, ball_xy: jnp.ndarray) -> jnp.ndarray:
    """(122,) float32: the on-the-fly wrapper's observation. Object rows with columns 0-4
    divided by 600, everything clipped to [0, 1], flattened, then the 7 action points / 600."""
    rows = object_rows(level, block_active, ball_xy)
    scale = jnp.broadcast_to(jnp.array([C.WORLD_SIZE] * 5 + [1.0] * 4, jnp.float32), rows.shape)
    rows = jnp.clip(_divide_exactly(rows, scale), 0.0, 1.0)
    points = action_points(level)
    actions = _divide_exactly(points, jnp.full(points.shape, C.WORLD_SIZE, jnp.float32))
    return jnp.concatenate([rows.reshape(-1), actions.reshape(-1)])


def solved(ball_xy: jnp.ndarray) -> jnp.ndarray:
    """Success: the ball centre is below the bottom of the world (y > 600)."""
    return ball_xy[1] > C.WORLD_SIZE
