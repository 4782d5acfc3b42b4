"""Generator registry, seeded host-side sampling and the host validity check.

A generator is ``Callable[[PRNGKey], LevelArrays]`` made by a factory (JaxUED's ``make_*``
style). `GENERATOR_FACTORIES` maps a name to its zero-argument-callable factory; to add a
generator, write ``make_mine(...) -> Generator`` in its own module and call
``register_generator("mine", make_mine)`` (or add it to `GENERATOR_FACTORIES`), see
docs/generators.md.

Seeding: level ``i`` of a seed is ``generator(jax.random.fold_in(jax.random.key(seed), i))``,
so it does not depend on how many levels are asked for or in which chunks
(``sample_levels(name, seed, n)[i] == sample_levels(name, seed, 1, start=i)[0]``).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import cache

import jax
import jax.numpy as jnp
import numpy as np

from vsfl.errors import UserError
from vsfl.game.level import InvalidLevel, Level
from vsfl.game.level_arrays import LevelArrays, unstack
from vsfl.generators.procedural import make_procedural_rotate, make_procedural_shift
from vsfl.generators.random_offsets import make_random_generator
from vsfl.generators.template import Generator, make_template_generator

GENERATOR_FACTORIES: dict[str, Callable[..., Generator]] = {
    "template": make_template_generator,
    "random": make_random_generator,
    "procedural-shift": make_procedural_shift,
    "procedural-rotate": make_procedural_rotate,
}
"""Name -> factory. Every factory can be called with no arguments (defaults of the thesis)."""

SAMPLE_CHUNK = 4096
"""`sample_levels` draws at most this many levels per jitted call (bounded memory and shapes)."""
MIN_BUCKET = 64


def generator_names() -> list[str]:
    return list(GENERATOR_FACTORIES)


def register_generator(name: str, factory: Callable[..., Generator]) -> None:
    """Add a generator under `name` (replacing none: a taken name raises ValueError)."""
    if name in GENERATOR_FACTORIES:
        raise ValueError(f"a generator named {name!r} is already registered")
    GENERATOR_FACTORIES[name] = factory
    _batched.cache_clear()


def make_generator(name: str, **options) -> Generator:
    """The generator called `name`, built with `options` passed to its factory.

    Raises `UserError` naming the known generators when `name` is unknown."""
    try:
        factory = GENERATOR_FACTORIES[name]
    except KeyError:
        raise UserError(f"unknown generator {name!r}; known: {', '.join(GENERATOR_FACTORIES)}") from None
    return factory(**options)


def level_keys(seed: int, start: int, n: int) -> jax.Array:
    """(n,) keys: fold_in(key(seed), i) for i in [start, start + n)."""
    base = jax.random.key(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(start, start + n, dtype=jnp.uint32))


@cache
def _batched(name: str) -> Callable[[jax.Array], LevelArrays]:
    return jax.jit(jax.vmap(make_generator(name)))


def sample_arrays(name: str, seed: int, n: int, start: int = 0) -> LevelArrays:
    """A batch (leading axis n) of levels ``start .. start + n - 1`` of `name` for `seed`."""
    if n < 0 or start < 0:
        raise UserError(f"need n >= 0 and start >= 0, got n={n}, start={start}")
    if not 0 <= seed < 2**32:
        raise UserError(f"seed must be in [0, 2**32), got {seed}")
    generate = _batched(name) if name in GENERATOR_FACTORIES else make_generator(name)
    chunks = []
    for offset in range(start, max(start + n, start + 1), SAMPLE_CHUNK):
        size = min(SAMPLE_CHUNK, start + n - offset)
        # Draw a power-of-two batch (>= MIN_BUCKET) and keep the first `size`: one compile per
        # bucket instead of one per n; level i only depends on its own key, so this is exact.
        bucket = min(SAMPLE_CHUNK, max(MIN_BUCKET, 1 << max(size - 1, 0).bit_length()))
        batch = generate(level_keys(seed, offset, bucket))
        chunks.append(jax.tree.map(lambda x, size=size: np.asarray(x)[:size], batch))
    return jax.tree.map(lambda *xs: np.concatenate(xs), *chunks)


def check_levels(batch: LevelArrays, source: str = "generator") -> list[Level]:
    """The `Level`s of a batch, each validated on the host with `Level.check`.

    Raises `InvalidLevel` naming the first invalid level (a generator bug: outputs are valid by
    construction)."""
    levels = unstack(batch) if batch.batch_shape and batch.batch_shape[0] > 0 else []
    for i, level in enumerate(levels):
        try:
            level.check()
        except InvalidLevel as exc:
            raise InvalidLevel(exc.problems, f"{source} level {i}") from None
    return levels


def sample_levels(name: str, seed: int, n: int, start: int = 0) -> list[Level]:
    """`n` valid levels of generator `name` ("template", "random", "procedural-shift",
    "procedural-rotate", or a registered one) for `seed`, levels ``start`` onwards.

    Same (name, seed, start, n) gives the same levels in any process. Unknown names raise
    `UserError`."""
    return check_levels(sample_arrays(name, seed, n, start), source=f"{name} seed {seed}")
