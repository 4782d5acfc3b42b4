"""The random generator of thesis §5.1: perturb each object of the template with probability 0.3.

Reading of "for each object, with probability p, add an offset drawn from [-d, d]" used here:

* The objects are the source's blocks and its ball (the template: 8 blocks + 1 ball = 9).
* Each object independently is moved with probability `move_prob` (0.3).
* A moved object gets ONE offset (dx, dy) with dx and dy drawn independently and uniformly
  from [-max_offset, max_offset] (100 px). A block adds it to both end points, so it
  translates rigidly (length, angle and eliminable flag kept); the ball adds it to its
  centre (radius kept).
* World bounds: the offset is clipped per axis so that the object stays inside
  [0, 600] (every block end point, the ball centre). For the template this clip never acts:
  its blocks span x in [100, 500], y in [100, 400] and its ball sits at (120, 120), so any
  offset in [-100, 100] keeps them inside. Overlaps between objects are allowed, as in the
  thesis (the physics pushes an overlapping ball out).

The output is valid whenever the source is (clipping keeps every point in the world; nothing
else changes).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vsfl.game.level import Level
from vsfl.game.level_arrays import LevelArrays
from vsfl.generators.geometry import NUM_SLOTS, translate_objects
from vsfl.generators.template import Generator, source_arrays

MOVE_PROBABILITY = 0.3
MAX_OFFSET = 100.0


def random_offsets(key: jax.Array, level: LevelArrays, move_prob: float = MOVE_PROBABILITY,
                   max_offset: float = MAX_OFFSET) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The draw behind `make_random_generator`, before clipping.

    Returns (moved: bool (NUM_SLOTS,), offsets: float32 (NUM_SLOTS, 2)); slot MAX_BLOCKS is the
    ball; padding slots are never moved; unmoved slots have offset 0.
    """
    move_key, offset_key = jax.random.split(key)
    exists = jnp.concatenate([level.block_exists, jnp.ones((1,), bool)])
    moved = jax.random.bernoulli(move_key, move_prob, (NUM_SLOTS,)) & exists
    offsets = jax.random.uniform(offset_key, (NUM_SLOTS, 2), minval=-max_offset, maxval=max_offset)
    return moved, jnp.where(moved[:, None], offsets, 0.0)


def make_random_generator(source: Level | LevelArrays | None = None, move_prob: float = MOVE_PROBABILITY,
                          max_offset: float = MAX_OFFSET) -> Generator:
    """§5.1's random generator over `source` (default: the template); see the module docstring."""
    base = source_arrays(source)

    def generate(key: jax.Array) -> LevelArrays:
        level = jax.tree.map(jnp.asarray, base)
        _, offsets = random_offsets(key, level, move_prob, max_offset)
        return translate_objects(level, offsets, clamp=True)

    return generate

