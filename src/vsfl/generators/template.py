"""The template generator: always the thesis sample game (``hole_hard``, Appendix B)."""

from __future__ import annotations

from collections.abc import Callable
from functools import cache

import jax
import jax.numpy as jnp

from vsfl.game.builtin import template
from vsfl.game.level import Level
from vsfl.game.level_arrays import LevelArrays, from_level

Generator = Callable[[jax.Array], LevelArrays]
"""A generator maps a PRNG key to one padded level; `jax.vmap` over keys gives a batch."""


@cache
def template_arrays() -> LevelArrays:
    """The template as `LevelArrays` (host arrays, built once)."""
    return from_level(template())


def source_arrays(source: Level | LevelArrays | None) -> LevelArrays:
    """`source` as `LevelArrays`; None means the template."""
    if source is None:
        return template_arrays()
    if isinstance(source, Level):
        return from_level(source)
    return source


def make_template_generator(source: Level | LevelArrays | None = None) -> Generator:
    """A generator that ignores its key and returns `source` (default: the template)."""
    level = source_arrays(source)

    def generate(key: jax.Array) -> LevelArrays:
        del key
        return jax.tree.map(jnp.asarray, level)

    return generate
