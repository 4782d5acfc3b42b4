"""Registry, seeding, validity and the template generator."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsfl.errors import UserError
from vsfl.game.builtin import template
from vsfl.game.level import InvalidLevel, Level
from vsfl.game.level_arrays import from_level, stack
from vsfl.generators import (
    GENERATOR_FACTORIES,
    check_levels,
    generator_names,
    is_valid,
    make_generator,
    register_generator,
    sample_arrays,
    sample_levels,
)

NAMES = ["template", "random", "procedural-shift", "procedural-rotate"]


def test_registry_names():
    assert generator_names()[:4] == NAMES


@pytest.mark.parametrize("name", NAMES)
def test_same_seed_same_levels_and_prefix_stable(name):
    a = sample_levels(name, 7, 12)
    b = sample_levels(name, 7, 12)
    assert [lv.to_dict() for lv in a] == [lv.to_dict() for lv in b]
    # level i depends only on (seed, i), not on n or on where the draw starts
    assert [lv.to_dict() for lv in sample_levels(name, 7, 5)] == [lv.to_dict() for lv in a[:5]]
    assert [lv.to_dict() for lv in sample_levels(name, 7, 4, start=8)] == [lv.to_dict() for lv in a[8:]]


@pytest.mark.parametrize("name", NAMES[1:])
def test_different_seeds_differ(name):
    a = {lv.stable_hash() for lv in sample_levels(name, 1, 20)}
    b = {lv.stable_hash() for lv in sample_levels(name, 2, 20)}
    assert len(a) == 20 and not a & b


def test_template_generator_is_the_template():
    levels = sample_levels("template", 0, 3)
    assert all(lv == template() for lv in levels)


@pytest.mark.parametrize("name", NAMES)
def test_many_samples_are_valid(name):
    batch = sample_arrays(name, 3, 3000)
    assert bool(jnp.all(jax.vmap(is_valid)(batch)))
    levels = check_levels(batch)  # host-side Level.check on every one
    assert len(levels) == 3000


def test_generator_is_jittable_and_vmappable():
    generate = make_generator("random")
    key = jax.random.key(5)
    one = jax.jit(generate)(key)
    many = jax.jit(jax.vmap(generate))(jax.random.split(key, 4))
    assert many.ball.shape == (4, 3) and one.ball.shape == (3,)
    # old-style uint32 keys work too
    assert make_generator("procedural-rotate")(jax.random.PRNGKey(0)).ball.shape == (3,)


def test_unknown_generator_is_a_user_error():
    with pytest.raises(UserError, match="unknown generator 'nope'.*random"):
        make_generator("nope")
    with pytest.raises(UserError):
        sample_levels("nope", 0, 1)


def test_bad_sampling_arguments():
    with pytest.raises(UserError, match="n >= 0"):
        sample_levels("random", 0, -1)
    with pytest.raises(UserError, match="seed"):
        sample_levels("random", -3, 1)
    assert sample_levels("random", 0, 0) == []


def test_register_generator():
    def make_fixed_ball_x():
        base = from_level(template())

        def generate(key):
            return base.replace(ball=base.ball.at[0].set(jax.random.uniform(key, (), minval=50.0, maxval=60.0)))

        return generate

    register_generator("test-fixed-ball-x", make_fixed_ball_x)
    try:
        levels = sample_levels("test-fixed-ball-x", 0, 10)
        assert all(50.0 <= lv.balls[0][0] <= 60.0 for lv in levels)
        with pytest.raises(ValueError, match="already registered"):
            register_generator("test-fixed-ball-x", make_fixed_ball_x)
    finally:
        del GENERATOR_FACTORIES["test-fixed-ball-x"]


def _broken(**changes):
    arrays = from_level(template())
    return arrays.replace(**changes)


@pytest.mark.parametrize(
    "arrays",
    [
        _broken(ball=jnp.array([700.0, 100.0, 20.0])),
        _broken(ball=jnp.array([100.0, 100.0, 0.0])),
        _broken(block_a=from_level(template()).block_a.at[2, 0].set(-1.0)),
        _broken(block_b=from_level(template()).block_b.at[1].set(from_level(template()).block_a[1])),
        _broken(eliminable=jnp.arange(11) < 8),  # 7 existing eliminable blocks + padding
        _broken(ball=jnp.array([jnp.nan, 100.0, 20.0])),
    ],
)
def test_is_valid_agrees_with_level_validate_on_broken_levels(arrays):
    assert not bool(is_valid(arrays))
    with pytest.raises(InvalidLevel, match="generator level 0"):
        check_levels(stack([arrays]))


def test_is_valid_on_the_template_and_iphyre_like_level():
    assert bool(is_valid(from_level(template())))
    level = Level(blocks=(((0.0, 600.0), (600.0, 0.0)),), balls=((0.0, 600.0, 300.0),), eli=(1, 0), dynamic=(0, 1))
    assert bool(is_valid(from_level(level)))


def test_sample_arrays_matches_sample_levels():
    batch = sample_arrays("procedural-shift", 11, 6)
    levels = sample_levels("procedural-shift", 11, 6)
    np.testing.assert_allclose(batch.ball[:, :2], np.array([lv.balls[0][:2] for lv in levels]), rtol=1e-6)
