"""Pieces every strategy shares: level sources, branch selection with metrics, score summaries."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp

from vsfl.curriculum.types import LevelScores, LevelSource
from vsfl.game.level_arrays import LevelArrays


def sample_levels(source: LevelSource, key: jnp.ndarray, num: int) -> LevelArrays:
    """`num` levels (leading axis num) from a `key -> LevelArrays` source, one key each."""
    return jax.vmap(source)(jax.random.split(key, num))


def pool_size(pool: LevelArrays) -> int:
    """The number of levels in a stacked pool (its leading axis)."""
    return int(jax.tree.leaves(pool)[0].shape[0])


def make_pool_source(pool: LevelArrays) -> LevelSource:
    """A level source drawing uniformly from a stacked pool (leading axis P)."""
    size = pool_size(pool)
    if size < 1:
        raise ValueError("a level pool needs at least one level")

    def draw(key: jnp.ndarray) -> LevelArrays:
        index = jax.random.randint(key, (), 0, size)
        return jax.tree.map(lambda x: x[index], pool)

    return draw


def where_levels(condition: jnp.ndarray, when_true: LevelArrays, when_false: LevelArrays) -> LevelArrays:
    """Per-level select: condition bool[B] picks from `when_true` or `when_false` (both [B])."""

    def pick(a, b):
        return jnp.where(condition.reshape(condition.shape + (1,) * (a.ndim - 1)), a, b)

    return jax.tree.map(pick, when_true, when_false)


def switch_with_metrics(index: jnp.ndarray, branches: Sequence[Callable], *operands):
    """`jax.lax.switch(index, branches, *operands)` for branches returning ``(..., metrics)``,
    where the metrics dicts of different branches may hold different keys (PPO's `losses/...`
    exist only in branches that train).

    The result's metrics hold the union of the keys; a key a branch lacks reads NaN when that
    branch was taken (such keys, and keys whose dtypes differ between branches, become float32).
    Keys must have the same shape in every branch that has them."""
    shapes = [jax.eval_shape(branch, *operands)[-1] for branch in branches]
    specs: dict[str, jax.ShapeDtypeStruct] = {}
    for key in sorted(set().union(*shapes)):
        present = [s[key] for s in shapes if key in s]
        if len({p.shape for p in present}) > 1:
            raise ValueError(f"metric {key!r} has different shapes in different branches")
        same = len(present) == len(shapes) and len({p.dtype for p in present}) == 1
        specs[key] = jax.ShapeDtypeStruct(present[0].shape, present[0].dtype if same else jnp.float32)

    def padded(branch):
        def run(*ops):
            *rest, metrics = branch(*ops)
            full = {
                k: jnp.asarray(metrics[k]).astype(s.dtype) if k in metrics else jnp.full(s.shape, jnp.nan, s.dtype)
                for k, s in specs.items()
            }
            return (*rest, full)

        return run

    return jax.lax.switch(jnp.asarray(index, jnp.int32), [padded(b) for b in branches], *operands)


def cond_with_metrics(pred: jnp.ndarray, when_true: Callable, when_false: Callable, *operands):
    """`switch_with_metrics` for a boolean predicate."""
    return switch_with_metrics(jnp.asarray(pred, jnp.int32), (when_false, when_true), *operands)


def training_metrics(scores: LevelScores) -> dict[str, jnp.ndarray]:
    """Summaries of the levels a training rollout played: `curriculum/train_*`."""
    return {
        "curriculum/train_success_rate": scores.success_rate.mean(),
        "curriculum/train_mean_return": scores.mean_return.mean(),
        "curriculum/train_positive_value_loss": scores.positive_value_loss.mean(),
        "curriculum/train_episodes_finished": scores.episodes_finished.sum().astype(jnp.int32),
    }


def no_training_metrics() -> dict[str, jnp.ndarray]:
    """`training_metrics` keys for an iteration that trained on nothing (NaN, 0 episodes)."""
    nan = jnp.asarray(jnp.nan, jnp.float32)
    return {
        "curriculum/train_success_rate": nan,
        "curriculum/train_mean_return": nan,
        "curriculum/train_positive_value_loss": nan,
        "curriculum/train_episodes_finished": jnp.asarray(0, jnp.int32),
    }
