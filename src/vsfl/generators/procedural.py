"""Procedural Shift and Rotate test environments, exactly as thesis Appendix B.

Both start from the template, whose first two blocks are the ramp (block 0) and the stopper
(block 1); "the first two blocks" below are those. All draws are uniform.

Shift:
  * ``offset_x`` in [-100, 400] and ``offset_y`` in [-100, 300] are added to the x and y of
    both end points of blocks 0 and 1;
  * ONE ``offset_other_x`` in [-100, 100] and ONE ``offset_other_y`` in
    [-100 + offset_y, min(100 + offset_y, 180)] are added to every other block (the lower
    structure moves as a unit). For offset_y > 280 that interval is reversed
    (low > high); it is drawn as ``low + (high - low) * u``, u in [0, 1), which is what
    Python's ``random.uniform`` and NumPy's ``uniform`` do, i.e. uniformly between the two
    bounds;
  * the ball's x gets a draw from [-30, 200] and its y a draw from [-100, 0].

Rotate:
  * the blocks are shifted as in Shift, but the ball is not given its own draws; it is moved
    by (offset_x, offset_y), with blocks 0 and 1;
  * ``angle`` in [-pi/4, pi/4] radians; blocks 0 and 1 (both end points) and the ball centre
    are rotated by it about the centre of block 0 (after the shift), with
    `vsfl.generators.geometry.rotate_points` (positive = clockwise on screen, y down).

Exclusion (thesis): a level whose ball x or y is below 20 or above 580 is excluded.
Exclusion (vsfl, needed for validity): a level with a block end point outside the world
[0, 600] is excluded too (``Level.validate`` rejects it; Shift's offset_x reaches 400, which
pushes the ramp's right end, at x = 330, up to 730).

An excluded draw is replaced by a fresh one (rejection sampling with the next key from a
chain split off the generator's key), so the generator's output is Appendix B's distribution
conditioned on both exclusion rules. After `MAX_TRIES` excluded draws in a row (acceptance is
about 0.74 for Shift and 0.72 for Rotate, so this never happens on the template) the source
level itself is returned, so the output is valid by construction.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from vsfl.constants import WORLD_SIZE
from vsfl.game.level import Level
from vsfl.game.level_arrays import MAX_BLOCKS, LevelArrays
from vsfl.generators.geometry import in_world, rotate_points
from vsfl.generators.template import Generator, source_arrays

UPPER_X = (-100.0, 400.0)
UPPER_Y = (-100.0, 300.0)
OTHER_X = (-100.0, 100.0)
OTHER_Y_SPAN = 100.0
OTHER_Y_CAP = 180.0
BALL_X = (-30.0, 200.0)
BALL_Y = (-100.0, 0.0)
ANGLE = (-math.pi / 4, math.pi / 4)
BALL_MARGIN = 20.0
"""A ball centre closer than this to an edge of the world excludes the level (Appendix B)."""
MAX_TRIES = 256
NUM_UPPER_BLOCKS = 2
"""Blocks 0 (ramp) and 1 (stopper) get the upper offsets."""


def _uniform(key: jax.Array, low, high) -> jnp.ndarray:
    """low + (high - low) * u, u ~ U[0, 1): Python's random.uniform, also for low > high."""
    return low + (high - low) * jax.random.uniform(key, ())


def shift_blocks(key: jax.Array, level: LevelArrays) -> tuple[LevelArrays, jnp.ndarray]:
    """Shift the blocks as Appendix B does. Returns (level, upper offset (2,) = (offset_x, offset_y))."""
    kx, ky, kox, koy = jax.random.split(key, 4)
    offset_x = _uniform(kx, *UPPER_X)
    offset_y = _uniform(ky, *UPPER_Y)
    other_x = _uniform(kox, *OTHER_X)
    other_y = _uniform(koy, -OTHER_Y_SPAN + offset_y, jnp.minimum(OTHER_Y_SPAN + offset_y, OTHER_Y_CAP))
    upper = jnp.stack([offset_x, offset_y])
    other = jnp.stack([other_x, other_y])
    is_upper = (jnp.arange(MAX_BLOCKS) < NUM_UPPER_BLOCKS)[:, None]
    offsets = jnp.where(is_upper, upper, other)
    offsets = jnp.where(level.block_exists[:, None], offsets, 0.0)
    return level.replace(block_a=level.block_a + offsets, block_b=level.block_b + offsets), upper


def shift_once(key: jax.Array, level: LevelArrays) -> LevelArrays:
    """One Procedural Shift draw, before the exclusion rules."""
    block_key, bx_key, by_key = jax.random.split(key, 3)
    shifted, _ = shift_blocks(block_key, level)
    ball_offset = jnp.stack([_uniform(bx_key, *BALL_X), _uniform(by_key, *BALL_Y)])
    return shifted.replace(ball=shifted.ball.at[:2].add(ball_offset))


def rotate_once(key: jax.Array, level: LevelArrays) -> LevelArrays:
    """One Procedural Rotate draw, before the exclusion rules."""
    block_key, angle_key = jax.random.split(key)
    shifted, upper = shift_blocks(block_key, level)
    ball_xy = shifted.ball[:2] + upper
    angle = _uniform(angle_key, *ANGLE)
    centre = (shifted.block_a[0] + shifted.block_b[0]) / 2.0
    is_upper = (jnp.arange(MAX_BLOCKS) < NUM_UPPER_BLOCKS)[:, None] & shifted.block_exists[:, None]
    block_a = jnp.where(is_upper, rotate_points(shifted.block_a, centre, angle), shifted.block_a)
    block_b = jnp.where(is_upper, rotate_points(shifted.block_b, centre, angle), shifted.block_b)
    ball = shifted.ball.at[:2].set(rotate_points(ball_xy, centre, angle))
    return shifted.replace(block_a=block_a, block_b=block_b, ball=ball)


def ball_included(level: LevelArrays) -> jnp.ndarray:
    """() bool: Appendix B keeps the level (ball x and y both in [20, 580])."""
    xy = level.ball[:2]
    return jnp.all((xy >= BALL_MARGIN) & (xy <= WORLD_SIZE - BALL_MARGIN))


def accepted(level: LevelArrays) -> jnp.ndarray:
    """() bool: the draw passes both exclusion rules (see the module docstring)."""
    return ball_included(level) & in_world(level)


def _with_rejection(draw, source: Level | LevelArrays | None, max_tries: int) -> Generator:
    base = source_arrays(source)

    def generate(key: jax.Array) -> LevelArrays:
        level0 = jax.tree.map(jnp.asarray, base)

        def cond(carry):
            _, _, ok, tries = carry
            return ~ok & (tries < max_tries)

        def body(carry):
            chain, _, _, tries = carry
            chain, sub = jax.random.split(chain)
            candidate = draw(sub, level0)
            return chain, candidate, accepted(candidate), tries + 1

        init = (key, level0, jnp.asarray(False), jnp.asarray(0, jnp.int32))
        _, level, ok, _ = jax.lax.while_loop(cond, body, init)
        return jax.tree.map(lambda new, old: jnp.where(ok, new, old), level, level0)

    return generate


def make_procedural_shift(source: Level | LevelArrays | None = None, max_tries: int = MAX_TRIES) -> Generator:
    """Procedural Shift over `source` (default: the template), with both exclusion rules."""
    return _with_rejection(shift_once, source, max_tries)


def make_procedural_rotate(source: Level | LevelArrays | None = None, max_tries: int = MAX_TRIES) -> Generator:
    """Procedural Rotate over `source` (default: the template), with both exclusion rules."""
    return _with_rejection(rotate_once, source, max_tries)
