"""The ACCEL editor of thesis §5.2: small moves of one object and eliminable-flag flips.

One edit:

1. picks one object uniformly among the level's blocks and its ball
   (``num_blocks + 1`` choices);
2. translates it by (dx, dy), each drawn uniformly from [-max_offset, max_offset]
   (default 20 px: one block thickness, one ball radius of the template), clipped per axis
   so that it stays in the world (as in `vsfl.generators.random_offsets`); a block moves
   rigidly (both end points);
3. with probability `flip_prob` (0.5), when the chosen object is a block, flips its eliminable
   flag. The ball is never made eliminable. A flip that would make more than MAX_ELIMINABLE
   (6) blocks eliminable is skipped (the move still happens).

`mutate(key, level, n_edits)` applies `n_edits` edits in sequence (JaxUED's mutator
signature); `n_edits` may be a Python int or a traced int32. Valid in, valid out.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from vsfl.constants import MAX_ELIMINABLE
from vsfl.game.level_arrays import MAX_BLOCKS, LevelArrays
from vsfl.generators.geometry import NUM_SLOTS, num_eliminable, translate_objects

MAX_EDIT_OFFSET = 20.0
FLIP_PROBABILITY = 0.5

Mutator = Callable[[jax.Array, LevelArrays, int | jax.Array], LevelArrays]


def edit_once(key: jax.Array, level: LevelArrays, max_offset: float = MAX_EDIT_OFFSET,
              flip_prob: float = FLIP_PROBABILITY) -> tuple[LevelArrays, dict[str, jnp.ndarray]]:
    """One edit. Returns (edited level, record) where record holds ``slot`` (() int32, the object
    slot edited: a block index, or MAX_BLOCKS for the ball), ``offset`` ((2,) the offset drawn,
    before clipping) and ``flipped`` (() bool, the eliminable flag changed)."""
    pick_key, offset_key, flip_key = jax.random.split(key, 3)
    n_blocks = level.num_blocks.astype(jnp.int32)
    choice = jax.random.randint(pick_key, (), 0, n_blocks + 1)
    is_ball = choice == n_blocks
    slot = jnp.where(is_ball, MAX_BLOCKS, choice)
    offset = jax.random.uniform(offset_key, (2,), minval=-max_offset, maxval=max_offset)
    offsets = jnp.zeros((NUM_SLOTS, 2), jnp.float32).at[slot].set(offset)
    moved = translate_objects(level, offsets, clamp=True)

    block_slot = jnp.minimum(slot, MAX_BLOCKS - 1)
    currently = moved.eliminable[block_slot]
    room = num_eliminable(moved) < MAX_ELIMINABLE
    wants_flip = jax.random.bernoulli(flip_key, flip_prob)
    flipped = wants_flip & ~is_ball & (currently | room)
    eliminable = moved.eliminable.at[block_slot].set(jnp.where(flipped, ~currently, currently))
    return moved.replace(eliminable=eliminable), {"slot": slot, "offset": offset, "flipped": flipped}


def make_mutator(max_offset: float = MAX_EDIT_OFFSET, flip_prob: float = FLIP_PROBABILITY) -> Mutator:
    """An ACCEL mutator ``(key, level, n_edits) -> level``; see the module docstring."""

    def mutate(key: jax.Array, level: LevelArrays, n_edits: int | jax.Array = 1) -> LevelArrays:
        def body(i, carry):
            return edit_once(jax.random.fold_in(key, i), carry, max_offset, flip_prob)[0]

        return jax.lax.fori_loop(0, n_edits, body, level)

    return mutate


mutate_level: Mutator = make_mutator()
"""The default mutator: 20 px moves, flip probability 0.5."""
