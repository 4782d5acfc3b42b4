"""The PLR level buffer and its replay sampler: pure functions over a `LevelBuffer` pytree.

A buffer of capacity N holds levels (a `LevelArrays` with leading axis N), one score per slot,
the staleness timestamp of each slot, which slots are filled, and a global counter.

Counter semantics (the staleness clock). `counter` starts at 0 and ticks once every time a
level is *seen*: once per `insert` call (accepted or not) and once per level drawn by
`sample_replay`. The slot that was inserted, or refreshed or drawn, gets `timestamps[i] =
counter` (the value after the tick). Staleness of slot i is therefore ``counter - timestamps[i]``:
0 for the level seen last, growing by one for every level seen since.

Replay distribution (Jiang et al., "Prioritized Level Replay"; docs/references.md §4), over filled
slots only::

    h_i   = rank_i ** (-1 / temperature)       rank 1 = highest score (ties: lower slot first)
    P_S,i = h_i / sum_j h_j
    P_C,i = (counter - timestamps_i) / sum_j (counter - timestamps_j)
    P_i   = (1 - staleness_coef) * P_S,i + staleness_coef * P_C,i

Guards: when every filled slot has staleness 0 (one level, or all just refreshed) P_C is uniform
over the filled slots; an empty buffer gives the uniform distribution over all slots (finite, so
that a `lax.cond` branch that is traced, or run under vmap, on an empty buffer is harmless; the
strategies never replay from an empty buffer).

Insertion: a new level goes to the first free slot; when the buffer is full it replaces the slot
with the lowest replay probability, only if its score is strictly higher than that slot's score.
With `duplicate_check`, a level equal (every leaf) to a filled slot's level refreshes that slot's
score and timestamp instead of taking a second slot (matters for finite pools). Non-finite
scores are never inserted.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from vsfl.game.level_arrays import LevelArrays


@struct.dataclass
class LevelBuffer:
    """A fixed-capacity level buffer (N = capacity).

    levels:     LevelArrays with leading axis N (unfilled slots hold zeros).
    scores:     f32[N] the slot's last score (0 on unfilled slots).
    timestamps: i32[N] the counter value when the slot was last inserted, refreshed or drawn.
    filled:     bool[N] the slot holds a level.
    counter:    i32[] the global staleness clock (see the module docstring).
    """

    levels: LevelArrays
    scores: jnp.ndarray
    timestamps: jnp.ndarray
    filled: jnp.ndarray
    counter: jnp.ndarray

    @property
    def capacity(self) -> int:
        return int(self.scores.shape[-1])


def empty_buffer(example_level: LevelArrays, capacity: int) -> LevelBuffer:
    """An empty buffer of `capacity` slots shaped like `example_level` (one unbatched level)."""
    if capacity < 1:
        raise ValueError(f"buffer capacity must be at least 1, got {capacity}")
    levels = jax.tree.map(lambda x: jnp.zeros((capacity, *jnp.shape(x)), jnp.asarray(x).dtype), example_level)
    return LevelBuffer(
        levels=levels,
        scores=jnp.zeros(capacity, jnp.float32),
        timestamps=jnp.zeros(capacity, jnp.int32),
        filled=jnp.zeros(capacity, bool),
        counter=jnp.zeros((), jnp.int32),
    )


def take_levels(levels: LevelArrays, index: jnp.ndarray) -> LevelArrays:
    """`levels[index]` on every leaf (index a scalar or an int array)."""
    return jax.tree.map(lambda x: x[index], levels)


def num_filled(buffer: LevelBuffer) -> jnp.ndarray:
    """i32[] the number of filled slots."""
    return buffer.filled.sum().astype(jnp.int32)


def mean_score(buffer: LevelBuffer) -> jnp.ndarray:
    """f32[] the mean score over filled slots (0 when empty)."""
    count = jnp.maximum(buffer.filled.sum(), 1)
    return jnp.where(buffer.filled, buffer.scores, 0.0).sum() / count


def max_score(buffer: LevelBuffer) -> jnp.ndarray:
    """f32[] the highest score over filled slots (0 when empty)."""
    return jnp.where(buffer.filled.any(), jnp.where(buffer.filled, buffer.scores, -jnp.inf).max(), 0.0)


def rank_weights(scores: jnp.ndarray, filled: jnp.ndarray, temperature: float) -> jnp.ndarray:
    """f32[N] P_S: rank prioritisation h_i = rank_i ** (-1/temperature) normalised over filled
    slots (rank 1 = highest score; ties broken by lower slot). Unfilled slots get 0; all zeros
    when nothing is filled."""
    masked = jnp.where(filled, scores, -jnp.inf)
    order = jnp.argsort(-masked, stable=True)
    ranks = jnp.zeros_like(order).at[order].set(jnp.arange(1, order.shape[0] + 1, dtype=order.dtype))
    # The temperature is a power on the rank (not a division of the scores): the anchors' bug.
    h = jnp.where(filled, jnp.power(ranks.astype(jnp.float32), -1.0 / temperature), 0.0)
    return h / jnp.maximum(h.sum(), jnp.finfo(jnp.float32).tiny)


def staleness_weights(timestamps: jnp.ndarray, filled: jnp.ndarray, counter: jnp.ndarray) -> jnp.ndarray:
    """f32[N] P_C: (counter - timestamps_i) normalised over filled slots; uniform over filled
    slots when every staleness is 0; all zeros when nothing is filled."""
    staleness = jnp.where(filled, (counter - timestamps).astype(jnp.float32), 0.0)
    total = staleness.sum()
    uniform = filled.astype(jnp.float32) / jnp.maximum(filled.sum(), 1)
    return jnp.where(total > 0, staleness / jnp.maximum(total, 1.0), uniform)


def replay_distribution(buffer: LevelBuffer, temperature: float, staleness_coef: float) -> jnp.ndarray:
    """f32[N] the replay probabilities P = (1 - rho) P_S + rho P_C over filled slots (sums to 1;
    uniform over all slots for an empty buffer)."""
    p_score = rank_weights(buffer.scores, buffer.filled, temperature)
    p_stale = staleness_weights(buffer.timestamps, buffer.filled, buffer.counter)
    p = (1.0 - staleness_coef) * p_score + staleness_coef * p_stale
    uniform = jnp.full_like(p, 1.0 / p.shape[0])
    return jnp.where(buffer.filled.any(), p, uniform)


def _set_slot(buffer: LevelBuffer, slot: jnp.ndarray, level: LevelArrays, score: jnp.ndarray) -> LevelBuffer:
    return buffer.replace(
        levels=jax.tree.map(lambda all_, one: all_.at[slot].set(one), buffer.levels, level),
        scores=buffer.scores.at[slot].set(score),
        timestamps=buffer.timestamps.at[slot].set(buffer.counter),
        filled=buffer.filled.at[slot].set(True),
    )


def find_level(buffer: LevelBuffer, level: LevelArrays) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(found bool[], slot i32[]): whether a filled slot holds exactly `level`, and the first one."""
    leaves = jax.tree.leaves(jax.tree.map(lambda all_, one: (all_ == one).reshape(all_.shape[0], -1).all(-1),
                                          buffer.levels, level))
    same = buffer.filled & jnp.stack(leaves).all(0)
    return same.any(), jnp.argmax(same).astype(jnp.int32)


def insert(buffer: LevelBuffer, level: LevelArrays, score: jnp.ndarray, temperature: float,
           staleness_coef: float, duplicate_check: bool = True) -> tuple[LevelBuffer, jnp.ndarray]:
    """Offer one level with its score; returns (buffer, accepted bool[]).

    Ticks the counter once (accepted or not). Accepted: a duplicate's slot (refreshed with the
    new score), else the first free slot, else the lowest-probability slot when `score` beats its
    score. See the module docstring."""
    score = jnp.asarray(score, jnp.float32)
    p = replay_distribution(buffer, temperature, staleness_coef)
    lowest = jnp.argmin(jnp.where(buffer.filled, p, jnp.inf)).astype(jnp.int32)
    has_free = ~buffer.filled.all()
    free = jnp.argmin(buffer.filled).astype(jnp.int32)
    if duplicate_check:
        is_duplicate, duplicate_slot = find_level(buffer, level)
    else:
        is_duplicate, duplicate_slot = jnp.asarray(False), jnp.asarray(0, jnp.int32)
    slot = jnp.where(is_duplicate, duplicate_slot, jnp.where(has_free, free, lowest))
    accepted = jnp.isfinite(score) & (is_duplicate | has_free | (score > buffer.scores[lowest]))
    buffer = buffer.replace(counter=buffer.counter + 1)
    updated = _set_slot(buffer, slot, level, score)
    return jax.tree.map(lambda new, old: jnp.where(accepted, new, old), updated, buffer), accepted


def insert_batch(buffer: LevelBuffer, levels: LevelArrays, scores: jnp.ndarray, temperature: float,
                 staleness_coef: float, duplicate_check: bool = True) -> tuple[LevelBuffer, jnp.ndarray]:
    """Offer B levels (leading axis B) in order, one `insert` each; returns (buffer, accepted bool[B])."""

    def one(buf, item):
        level, score = item
        return insert(buf, level, score, temperature, staleness_coef, duplicate_check)

    return jax.lax.scan(one, buffer, (levels, jnp.asarray(scores, jnp.float32)))


def sample_replay(buffer: LevelBuffer, key: jnp.ndarray, num: int, temperature: float,
                  staleness_coef: float) -> tuple[LevelBuffer, jnp.ndarray]:
    """Draw `num` slots one after another from the replay distribution (with replacement; each
    draw ticks the counter and resets the drawn slot's staleness, so the next draw sees it).

    Returns (buffer, slots i32[num]). Take the levels with `take_levels(buffer.levels, slots)`."""

    # Scores do not change while drawing: rank once, update only the staleness part per draw.
    p_score = rank_weights(buffer.scores, buffer.filled, temperature)
    uniform = jnp.full_like(p_score, 1.0 / p_score.shape[0])

    def draw(buf, draw_key):
        p_stale = staleness_weights(buf.timestamps, buf.filled, buf.counter)
        p = jnp.where(buf.filled.any(), (1.0 - staleness_coef) * p_score + staleness_coef * p_stale, uniform)
        slot = jax.random.choice(draw_key, p.shape[0], p=p).astype(jnp.int32)
        counter = buf.counter + 1
        return buf.replace(counter=counter, timestamps=buf.timestamps.at[slot].set(counter)), slot

    return jax.lax.scan(draw, buffer, jax.random.split(key, num))


def update_scores(buffer: LevelBuffer, slots: jnp.ndarray, scores: jnp.ndarray) -> LevelBuffer:
    """Set the scores of `slots` (i32[B]) to `scores` (f32[B]). A slot named several times gets
    the mean of its new scores (deterministic, unlike a scatter-set); non-finite scores and
    unfilled slots are left as they were. Timestamps are not touched (drawing set them)."""
    scores = jnp.asarray(scores, jnp.float32)
    finite = jnp.isfinite(scores)
    total = jnp.zeros_like(buffer.scores).at[slots].add(jnp.where(finite, scores, 0.0))
    count = jnp.zeros_like(buffer.scores).at[slots].add(finite.astype(jnp.float32))
    new = jnp.where((count > 0) & buffer.filled, total / jnp.maximum(count, 1.0), buffer.scores)
    return buffer.replace(scores=new)


def should_replay(buffer: LevelBuffer, key: jnp.ndarray, replay_prob: float, min_fill_ratio: float) -> jnp.ndarray:
    """bool[]: replay this iteration, when at least ceil(min_fill_ratio * N) slots (and at least
    one) are filled and a uniform draw falls below `replay_prob`."""
    needed = max(1, int(-(-min_fill_ratio * buffer.capacity // 1)))
    return (num_filled(buffer) >= needed) & (jax.random.uniform(key) < replay_prob)
