"""The §5.1 random generator: probability 0.3 per object, one offset in [-100, 100]^2 each."""

import jax
import numpy as np

from vsfl.game.level import Level
from vsfl.game.level_arrays import MAX_BLOCKS, from_level
from vsfl.generators import make_random_generator, sample_arrays, template_arrays
from vsfl.generators.geometry import in_world
from vsfl.generators.random_offsets import random_offsets

N = 4000


def _displacements(batch, base):
    """(N, 9, 2) displacement of every template object (8 blocks, ball), and rigidity."""
    da = np.asarray(batch.block_a)[:, :8] - np.asarray(base.block_a)[:8]
    db = np.asarray(batch.block_b)[:, :8] - np.asarray(base.block_b)[:8]
    np.testing.assert_allclose(da, db, atol=1e-4)  # both end points move together: a translation
    dball = np.asarray(batch.ball)[:, None, :2] - np.asarray(base.ball)[:2]
    return np.concatenate([da, dball], axis=1)


def test_fraction_moved_and_offset_range():
    base = template_arrays()
    batch = sample_arrays("random", 0, N)
    disp = _displacements(batch, base)
    moved = np.any(np.abs(disp) > 1e-4, axis=-1)  # (N, 9)
    # 36,000 Bernoulli(0.3) draws: standard error 0.0024
    assert abs(moved.mean() - 0.3) < 0.012
    # every object separately, 4000 draws each: standard error 0.0072
    assert np.all(np.abs(moved.mean(axis=0) - 0.3) < 0.04)
    offsets = disp[moved]
    assert np.all(np.abs(offsets) <= 100.0 + 1e-3)
    # uniform on [-100, 100]: mean 0, standard deviation 100 / sqrt(3) = 57.7
    assert np.all(np.abs(offsets.mean(axis=0)) < 3.0)
    np.testing.assert_allclose(offsets.std(axis=0), 100 / np.sqrt(3), rtol=0.03)
    # unchanged: radius, eliminable flags, number of blocks
    assert np.all(np.asarray(batch.ball)[:, 2] == 20.0)
    assert np.all(np.asarray(batch.eliminable) == np.asarray(base.eliminable))
    assert np.all(np.asarray(batch.num_blocks) == 8)


def test_template_offsets_never_clipped():
    """For the template the world clip never acts: the level equals template + raw offset."""
    base = template_arrays()
    keys = jax.random.split(jax.random.key(3), 500)
    generate = jax.vmap(make_random_generator())
    batch = generate(keys)
    _, offsets = jax.vmap(random_offsets, (0, None))(keys, base)
    np.testing.assert_allclose(_displacements(batch, base), np.asarray(offsets)[:, list(range(8)) + [MAX_BLOCKS]],
                               atol=1e-4)


def test_objects_near_the_edge_are_clipped_into_the_world():
    source = Level(blocks=(((500.0, 590.0), (595.0, 590.0)), ((5.0, 10.0), (5.0, 60.0))),
                   balls=((595.0, 5.0, 20.0),), eli=(1, 0, 0), dynamic=(0, 0, 1))
    generate = jax.vmap(make_random_generator(source, move_prob=1.0))
    batch = generate(jax.random.split(jax.random.key(0), 2000))
    assert bool(np.all(jax.vmap(in_world)(batch)))
    length = np.linalg.norm(np.asarray(batch.block_b - batch.block_a)[:, 0], axis=-1)
    np.testing.assert_allclose(length, 95.0, atol=1e-3)  # clipping keeps the block rigid
    # the clip is active: some x offsets of block 0 would have gone past 600 (block ends at 595)
    assert np.max(np.asarray(batch.block_b)[:, 0, 0]) <= 600.0
    assert np.mean(np.isclose(np.asarray(batch.block_b)[:, 0, 0], 600.0)) > 0.4


def test_move_probability_is_a_parameter():
    source = from_level(Level(blocks=(((100.0, 100.0), (200.0, 100.0)),), balls=((300.0, 300.0, 20.0),),
                              eli=(0, 0), dynamic=(0, 1)))
    batch = jax.vmap(make_random_generator(source, move_prob=0.0))(jax.random.split(jax.random.key(0), 50))
    np.testing.assert_array_equal(np.asarray(batch.ball)[:, :2], 300.0)
