"""Jittable geometry on `LevelArrays`: translating one object, rotating points, the validity mask.

Object indices run over blocks first, then the ball, as in I-PHYRE: object ``i < num_blocks``
is block ``i``, object ``num_blocks`` is the ball. Every function here works on one level;
`jax.vmap` batches them.
"""

from __future__ import annotations

import jax.numpy as jnp

from vsfl.constants import MAX_ELIMINABLE, WORLD_SIZE
from vsfl.game.level import MAX_BALL_RADIUS, MIN_BALL_RADIUS, MIN_BLOCK_LENGTH
from vsfl.game.level_arrays import MAX_BLOCKS, LevelArrays

NUM_SLOTS = MAX_BLOCKS + 1
"""Object slots of a padded level: MAX_BLOCKS blocks, then the ball (slot MAX_BLOCKS)."""


def clamp_block_offset(a: jnp.ndarray, b: jnp.ndarray, offset: jnp.ndarray) -> jnp.ndarray:
    """The offset (2,) clipped, per axis, so that a block with end points `a`, `b` (2,) that is
    inside the world stays inside [0, WORLD_SIZE] once translated by it."""
    low = -jnp.minimum(a, b)
    high = WORLD_SIZE - jnp.maximum(a, b)
    return jnp.clip(offset, low, high)


def clamp_point_offset(p: jnp.ndarray, offset: jnp.ndarray) -> jnp.ndarray:
    """The offset (2,) clipped, per axis, so that the point `p` (2,) stays in [0, WORLD_SIZE]."""
    return jnp.clip(offset, -p, WORLD_SIZE - p)


def translate_objects(level: LevelArrays, offsets: jnp.ndarray, clamp: bool = True) -> LevelArrays:
    """Translate every object slot by its own offset.

    offsets: (NUM_SLOTS, 2) pixels; rows 0..MAX_BLOCKS-1 move block slots (both end points, so
    the block keeps its length and angle), row MAX_BLOCKS moves the ball centre. Rows of padding
    slots are ignored. With `clamp`, each offset is first clipped per axis so that the object
    stays in the world (`clamp_block_offset`, `clamp_point_offset`).
    """
    block_offsets = offsets[:MAX_BLOCKS]
    ball_offset = offsets[MAX_BLOCKS]
    if clamp:
        low = -jnp.minimum(level.block_a, level.block_b)
        high = WORLD_SIZE - jnp.maximum(level.block_a, level.block_b)
        block_offsets = jnp.clip(block_offsets, low, high)
        ball_offset = clamp_point_offset(level.ball[:2], ball_offset)
    block_offsets = jnp.where(level.block_exists[:, None], block_offsets, 0.0)
    return level.replace(
        block_a=level.block_a + block_offsets,
        block_b=level.block_b + block_offsets,
        ball=level.ball.at[:2].add(ball_offset),
    )


def rotate_points(points: jnp.ndarray, centre: jnp.ndarray, angle: jnp.ndarray) -> jnp.ndarray:
    """Rotate points (..., 2) about `centre` (2,) by `angle` radians.

    Uses the standard matrix [[cos, -sin], [sin, cos]] in the world's coordinates; because y
    points down, a positive angle turns clockwise on screen.
    """
    cos, sin = jnp.cos(angle), jnp.sin(angle)
    d = points - centre
    return centre + jnp.stack([cos * d[..., 0] - sin * d[..., 1], sin * d[..., 0] + cos * d[..., 1]], axis=-1)


def block_centres(level: LevelArrays) -> jnp.ndarray:
    """(MAX_BLOCKS, 2) midpoints of the block slots (meaningless on padding)."""
    return (level.block_a + level.block_b) / 2.0


def num_eliminable(level: LevelArrays) -> jnp.ndarray:
    """() int32: eliminable blocks among the existing ones."""
    return jnp.sum(level.eliminable & level.block_exists).astype(jnp.int32)


def in_world(level: LevelArrays) -> jnp.ndarray:
    """() bool: every existing block end point and the ball centre lie in [0, WORLD_SIZE]^2."""
    ends = jnp.concatenate([level.block_a, level.block_b], axis=-1)  # (MAX_BLOCKS, 4)
    blocks_ok = jnp.all((ends >= 0.0) & (ends <= WORLD_SIZE), axis=-1) | ~level.block_exists
    ball_ok = jnp.all((level.ball[:2] >= 0.0) & (level.ball[:2] <= WORLD_SIZE))
    return jnp.all(blocks_ok) & ball_ok


def is_valid(level: LevelArrays) -> jnp.ndarray:
    """() bool, jittable: the padded level would pass `Level.validate`.

    The checks are those of `Level.validate` that a padded level can fail: end points and ball
    centre inside the world and finite, blocks at least MIN_BLOCK_LENGTH long, ball radius in
    [MIN_BALL_RADIUS, MAX_BALL_RADIUS],
    at most MAX_ELIMINABLE eliminable blocks, no eliminable padding slot, `num_blocks` consistent
    with `block_exists`. `check_levels` (host) is the authoritative check.
    """
    finite = jnp.all(jnp.isfinite(level.block_a)) & jnp.all(jnp.isfinite(level.block_b))
    finite = finite & jnp.all(jnp.isfinite(level.ball))
    along = level.block_a - level.block_b
    long_enough = jnp.any(level.block_a != level.block_b, axis=-1)
    long_enough &= jnp.sum(along * along, axis=-1) >= MIN_BLOCK_LENGTH * MIN_BLOCK_LENGTH
    long_enough |= ~level.block_exists
    radius = level.ball[2]
    radius_ok = (radius >= MIN_BALL_RADIUS) & (radius <= MAX_BALL_RADIUS)
    eli_ok = (num_eliminable(level) <= MAX_ELIMINABLE) & ~jnp.any(level.eliminable & ~level.block_exists)
    exists_ok = jnp.all(level.block_exists == (jnp.arange(MAX_BLOCKS) < level.num_blocks))
    return finite & in_world(level) & jnp.all(long_enough) & radius_ok & eli_ok & exists_ok
