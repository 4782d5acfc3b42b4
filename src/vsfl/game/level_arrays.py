"""`LevelArrays`: a level as fixed-size JAX arrays, the form the batched simulator, the
generators that run under jit and the curriculum buffers use.

Only levels the fast backend can run fit this form: one dynamic ball and up to
`MAX_BLOCKS` static blocks. Slot i < `num_blocks` holds block i of the config, in config order;
the other slots are padding (`block_exists` False, coordinates 0). The ball's observation row is
slot `num_blocks`, as in I-PHYRE.

A batch of levels is the same struct with a leading batch axis on every leaf (`stack`).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np
from flax import struct

from vsfl.constants import MAX_OBJECTS
from vsfl.game.level import Level, fast_backend_refusal

MAX_BLOCKS = MAX_OBJECTS - 1
"""Blocks the fast backend holds: one observation row is the ball's."""


class UnsupportedLevel(ValueError):
    """The level is valid but the fast (JAX) backend cannot simulate it."""


@struct.dataclass
class LevelArrays:
    """A padded level. Shapes are for one level; batches add a leading axis.

    block_a, block_b: (MAX_BLOCKS, 2) float32 end points in pixels, as written in the config.
    block_exists:     (MAX_BLOCKS,) bool, True for the first `num_blocks` slots.
    eliminable:       (MAX_BLOCKS,) bool, the config's `eli` flag (False on padding).
    ball:             (3,) float32 [x, y, radius].
    num_blocks:       () int32.
    """

    block_a: jnp.ndarray
    block_b: jnp.ndarray
    block_exists: jnp.ndarray
    eliminable: jnp.ndarray
    ball: jnp.ndarray
    num_blocks: jnp.ndarray

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.ball.shape[:-1])


def _padded(level: Level) -> dict[str, np.ndarray]:
    level.check()
    reason = fast_backend_refusal(level)
    if reason:
        raise UnsupportedLevel(reason)
    n = level.num_blocks
    a = np.zeros((MAX_BLOCKS, 2), np.float32)
    b = np.zeros((MAX_BLOCKS, 2), np.float32)
    for i, (pa, pb) in enumerate(level.blocks):
        a[i], b[i] = pa, pb
    eliminable = np.zeros(MAX_BLOCKS, bool)
    eliminable[:n] = np.asarray(level.eli[:n], bool)
    return {
        "block_a": a,
        "block_b": b,
        "block_exists": np.arange(MAX_BLOCKS) < n,
        "eliminable": eliminable,
        "ball": np.asarray(level.balls[0], np.float32),
        "num_blocks": np.asarray(n, np.int32),
    }


def from_level(level: Level) -> LevelArrays:
    """Pad a valid level. Raises `UnsupportedLevel` (one line) when the fast backend cannot
    run it and `InvalidLevel` when it is not valid."""
    return LevelArrays(**{k: jnp.asarray(v) for k, v in _padded(level).items()})


def _short(value: np.float32) -> float:
    return float(str(np.float32(value)))


def to_level(arrays: LevelArrays) -> Level:
    """The `Level` of one (unbatched) padded level. Each float32 coordinate becomes the shortest
    decimal that reads back as the same float32 (so `from_level(to_level(x))` equals x)."""
    if arrays.batch_shape:
        raise ValueError(f"to_level takes one level, got a batch of shape {arrays.batch_shape}")
    n = int(arrays.num_blocks)
    a, b = np.asarray(arrays.block_a, np.float32), np.asarray(arrays.block_b, np.float32)
    blocks = tuple(((_short(a[i, 0]), _short(a[i, 1])), (_short(b[i, 0]), _short(b[i, 1]))) for i in range(n))
    eli = tuple(int(v) for v in np.asarray(arrays.eliminable)[:n]) + (0,)
    ball = tuple(_short(v) for v in np.asarray(arrays.ball, np.float32))
    return Level(blocks=blocks, balls=(ball,), eli=eli, dynamic=(0,) * n + (1,))


def stack(levels: Sequence[LevelArrays | Level]) -> LevelArrays:
    """Stack levels (Level or LevelArrays) into a batch with a leading axis."""
    if not levels:
        raise ValueError("stack needs at least one level")
    # Stack on the host: jnp.stack of thousands of arrays compiles one huge concatenate.
    fields = LevelArrays.__dataclass_fields__
    host = [_padded(lv) if isinstance(lv, Level) else {f: np.asarray(getattr(lv, f)) for f in fields} for lv in levels]
    return LevelArrays(**{f: jnp.asarray(np.stack([h[f] for h in host])) for f in fields})


def unstack(batch: LevelArrays) -> list[Level]:
    """The `Level`s of a batch with one leading axis."""
    n = batch.ball.shape[0]
    host = LevelArrays(*(np.asarray(getattr(batch, f)) for f in LevelArrays.__dataclass_fields__))
    return [to_level(LevelArrays(*(getattr(host, f)[i] for f in LevelArrays.__dataclass_fields__))) for i in range(n)]
