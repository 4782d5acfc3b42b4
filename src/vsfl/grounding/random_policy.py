"""The uniform random policy on many levels at once: a work queue of episodes on all devices.

A *job* is one episode, numbered ``job = level_index * rollouts + rollout``. Its actions are a
function of (seed, level index, rollout index) alone: decision ``d`` takes
``randint(fold_in(job_key, d), 0, 7)`` with ``job_key = fold_in(fold_in(PRNGKey(seed),
level_index), rollout)``, whatever the batch size, the number of devices or the order in which
jobs run.

One decision is one call of the training env's `vsfl.game.env.step` with default `EnvParams`:
the click of the action, then 24 physics frames (0.4 s at 60 fps); 15 s is 38 decisions, the
last one 12 frames. `_decide` is that step without the observation and reward (the tests check
it against `env.step`). An episode stops as soon as it is decided (`early_stop`).

Work queue: each device runs a fixed batch of lanes, each lane plays episodes back to back.
Every iteration advances every lane by one decision; lanes whose episode was decided write its
outcome into the per-job output array and take the next jobs of their device's list at once
(list positions allocated with a cumulative sum over the finished lanes), so no lane idles
while work remains. Jobs are dealt to devices round-robin
(list position ``p`` to device ``p % devices``), which spreads each level's rollouts over all
devices. The host runs one jitted chunk of `QueueSettings.iterations_per_call` iterations at a
time on all devices (`jax.pmap`) and reports progress between chunks.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vsfl import constants as C
from vsfl.game import env as E
from vsfl.game.level_arrays import LevelArrays
from vsfl.grounding import early_stop

PENDING, SOLVED, FALLING_OUT, TIME_LIMIT, SETTLED, COASTING, FALLING_LATE = range(7)
OUTCOMES = {
    PENDING: "pending",
    SOLVED: "solved",
    FALLING_OUT: "falling out (solved early)",
    TIME_LIMIT: "time limit",
    SETTLED: "settled (failed early)",
    COASTING: "coasting (failed early)",
    FALLING_LATE: "falling too late (failed early)",
}
"""Per-episode outcome codes (int8); `early_stop` says when each early decision is taken."""
SUCCESS_CODES = (SOLVED, FALLING_OUT)


def job_key(seed: int | jnp.ndarray, level_index: jnp.ndarray | int, rollout: jnp.ndarray | int) -> jax.Array:
    """The PRNG key (raw uint32[2]) of episode (`level_index`, `rollout`) under `seed`."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), level_index), rollout)


def random_action(key: jax.Array, decision: jnp.ndarray | int) -> jnp.ndarray:
    """The uniform random action (int32 in [0, 7)) of decision `decision` of the episode of `key`."""
    return jax.random.randint(jax.random.fold_in(key, decision), (), 0, C.NUM_ACTIONS)


@dataclasses.dataclass(frozen=True)
class QueueSettings:
    """Settings of the queue. rollouts and seed are traced; the others fix the compiled program
    (one compilation per distinct value).

    rollouts: episodes per level (fixes the job numbering); seed: the action seed;
    lanes_per_device: episodes in flight per device; iterations_per_call: iterations per
    jitted call (progress is reported between calls); early_stop: stop decided episodes early
    (False plays every unsolved episode to its time limit)."""

    rollouts: int = 500
    seed: int = 0
    lanes_per_device: int = 2048
    iterations_per_call: int = 16
    early_stop: bool = True


@struct.dataclass
class Lane:
    """One lane (shapes for one lane; the queue stacks them).

    slot: () int32 position of its job in the device's job list, -1 when idle; key: the
    episode's PRNG key; env: the episode's `EnvState`; probe: its `early_stop.RestProbe`."""

    slot: jnp.ndarray
    key: jnp.ndarray
    env: E.EnvState
    probe: early_stop.RestProbe


@struct.dataclass
class DeviceQueue:
    """What one device carries between calls.

    levels: the level table (batched LevelArrays, L); level_ids: (L,) int32 the index each
    level's actions are keyed by; rollouts, seed: () int32; jobs: (J,) int32 global job ids of this
    device's list (-1 padding); n_jobs: () int32 real entries; next_slot: () int32 next list
    position to hand out; lanes: batched `Lane`; outcome, decisions: (J,) int8 per list
    position: the `OUTCOMES` code and the decisions played before the episode was decided."""

    levels: LevelArrays
    level_ids: jnp.ndarray
    rollouts: jnp.ndarray
    seed: jnp.ndarray
    jobs: jnp.ndarray
    n_jobs: jnp.ndarray
    next_slot: jnp.ndarray
    lanes: Lane
    outcome: jnp.ndarray
    decisions: jnp.ndarray


@dataclasses.dataclass
class PlayResult:
    """Per-episode results, each (levels, rollouts) int8: `outcome`, the `OUTCOMES` code (PENDING
    for jobs not asked for); `decisions`, the decisions played before the episode was decided
    (the work it cost). seconds: wall time of the run; first_call_seconds: of its first
    jitted call (compilation included); calls: jitted calls made."""

    outcome: np.ndarray
    decisions: np.ndarray
    seconds: float = 0.0
    first_call_seconds: float = 0.0
    calls: int = 0

    @property
    def compile_seconds(self) -> float:
        """Estimated compile time: the first call's time minus a typical call's."""
        if self.calls < 2:
            return self.first_call_seconds
        typical = (self.seconds - self.first_call_seconds) / (self.calls - 1)
        return max(0.0, self.first_call_seconds - typical)

    @property
    def solved(self) -> np.ndarray:
        return np.isin(self.outcome, SUCCESS_CODES)


# ------------------------------------------------------------------------------------ one lane
def _reset(level: LevelArrays) -> E.EnvState:
    """`vsfl.game.env.reset_to_level`'s state, without the observation."""
    return E.initial_state(level)


def _decide(state: E.EnvState, action: jnp.ndarray, params: E.EnvParams):
    """(state, terminated, truncated) of `vsfl.game.env.step` for one decision (`E.decide`: the
    observation and reward, which the random policy does not use, are not computed)."""
    new_state, terminated, truncated, _, _ = E.decide(state, action, params)
    return new_state, terminated, truncated


def _play_decision(lane: Lane, settings: QueueSettings, params: E.EnvParams):
    """Advance one lane by one decision. Returns (lane, decided, outcome code)."""
    active = lane.slot >= 0
    action = random_action(lane.key, lane.env.decisions)
    env, terminated, truncated = _decide(lane.env, action, params)
    probe = early_stop.update(lane.probe, env.physics)
    code = jnp.where(terminated, SOLVED, TIME_LIMIT)
    decided = terminated | truncated
    if settings.early_stop:
        running = ~decided
        physics_params = params.physics()
        frames_left = params.max_frames - env.frame
        clear = running & early_stop.clear_of_blocks(env.level, env.physics, physics_params)
        early = [
            (clear & early_stop.falls_out_in_time(env.physics, frames_left, physics_params), FALLING_OUT),
            (clear & early_stop.falls_out_too_late(env.physics, frames_left, physics_params), FALLING_LATE),
            (running & early_stop.settled(probe, env.level, env.physics), SETTLED),
            (
                running
                & early_stop.coasts_to_the_limit(lane.probe, env.level, env.physics, frames_left, physics_params),
                COASTING,
            ),
        ]
        for condition, outcome in reversed(early):  # the first true one wins
            code = jnp.where(condition, outcome, code)
            decided = decided | condition
    decided = active & decided
    code = code.astype(jnp.int8)
    return lane.replace(env=env, probe=probe), decided, code


def _fresh_lane(queue: DeviceQueue, slot: jnp.ndarray) -> Lane:
    """The lane that starts the job at list position `slot` (-1: an idle lane on level 0)."""
    job = jnp.where(slot >= 0, queue.jobs[jnp.maximum(slot, 0)], -1)
    idle = job < 0
    level_index = jnp.where(idle, 0, job // queue.rollouts)
    level = jax.tree.map(lambda x: x[level_index], queue.levels)
    env = _reset(level)
    key = job_key(queue.seed, queue.level_ids[level_index], jnp.where(idle, 0, job % queue.rollouts))
    return Lane(slot=jnp.where(idle, -1, slot), key=key, env=env, probe=early_stop.probe_of(env.physics))


# ------------------------------------------------------------------------------------ one device
def _iteration(queue: DeviceQueue, settings: QueueSettings, params: E.EnvParams) -> DeviceQueue:
    """One decision on every lane of one device, then refill the lanes that finished."""
    lanes, decided, code = jax.vmap(lambda lane: _play_decision(lane, settings, params))(queue.lanes)
    write_at = jnp.where(decided, lanes.slot, queue.outcome.shape[0])  # out of range: dropped
    outcome = queue.outcome.at[write_at].set(code, mode="drop")
    decisions = queue.decisions.at[write_at].set(lanes.env.decisions.astype(jnp.int8), mode="drop")

    # Refill: finished (and idle) lanes take the next list positions, in lane order.
    wants = decided | (lanes.slot < 0)
    slot = queue.next_slot + jnp.cumsum(wants.astype(jnp.int32)) - 1
    takes = wants & (slot < queue.n_jobs)
    fresh = jax.vmap(lambda s: _fresh_lane(queue, s))(jnp.where(takes, slot, -1))
    lanes = jax.tree.map(
        lambda f, old: jnp.where(wants.reshape(wants.shape + (1,) * (f.ndim - 1)), f, old), fresh, lanes
    )
    next_slot = jnp.minimum(queue.next_slot + jnp.sum(wants.astype(jnp.int32)), queue.n_jobs)
    return queue.replace(lanes=lanes, outcome=outcome, decisions=decisions, next_slot=next_slot)


def _initial_queue(
    levels: LevelArrays,
    level_ids: jnp.ndarray,
    rollouts: jnp.ndarray,
    seed: jnp.ndarray,
    jobs: jnp.ndarray,
    n_jobs: jnp.ndarray,
    settings: QueueSettings,
) -> DeviceQueue:
    size = jobs.shape[0]
    queue = DeviceQueue(
        levels=levels,
        level_ids=level_ids,
        rollouts=rollouts,
        seed=seed,
        jobs=jobs,
        n_jobs=n_jobs,
        next_slot=jnp.minimum(jnp.int32(settings.lanes_per_device), n_jobs),
        lanes=None,
        outcome=jnp.zeros(size, jnp.int8),
        decisions=jnp.zeros(size, jnp.int8),
    )
    slots = jnp.arange(settings.lanes_per_device, dtype=jnp.int32)
    lanes = jax.vmap(lambda s: _fresh_lane(queue, jnp.where(s < n_jobs, s, -1)))(slots)
    return queue.replace(lanes=lanes)


def _run_chunk(queue: DeviceQueue, settings: QueueSettings, params: E.EnvParams) -> tuple[DeviceQueue, jnp.ndarray]:
    """`iterations_per_call` iterations; also returns the number of episodes decided so far."""
    queue, _ = jax.lax.scan(
        lambda q, _: (_iteration(q, settings, params), None), queue, None, length=settings.iterations_per_call
    )
    return queue, jnp.sum((queue.outcome != PENDING).astype(jnp.int32))


@functools.cache
def _compiled(settings: QueueSettings, params: E.EnvParams, devices: int):
    """(init, chunk) for `devices` devices: pmapped, or jitted when there is one."""
    init = functools.partial(_initial_queue, settings=settings)
    chunk = functools.partial(_run_chunk, settings=settings, params=params)
    if devices == 1:
        return jax.jit(init), jax.jit(chunk, donate_argnums=0)
    return jax.pmap(init), jax.pmap(chunk, donate_argnums=0)


def bucket(n: int, minimum: int = 1024) -> int:
    """The power of two >= max(n, minimum): padded sizes that repeated calls share compilations for."""
    return max(minimum, 1 << max(0, (n - 1).bit_length()))


def pad_levels(levels: LevelArrays, size: int) -> LevelArrays:
    """`levels` (batched) padded to `size` with copies of the first level (host numpy)."""
    n = int(levels.ball.shape[0])
    return jax.tree.map(
        lambda x: np.concatenate([np.asarray(x), np.repeat(np.asarray(x)[:1], size - n, axis=0)]), levels
    )


# ------------------------------------------------------------------------------------ host driver
def play_random_policy(
    levels: LevelArrays,
    settings: QueueSettings = QueueSettings(),
    jobs: np.ndarray | None = None,
    level_ids: np.ndarray | None = None,
    params: E.EnvParams | None = None,
    progress: Callable[[int], None] | None = None,
    devices: int | None = None,
) -> PlayResult:
    """Play the uniform random policy on `levels` (batched LevelArrays, L levels),
    `settings.rollouts` episodes each.

    jobs: global job ids to play (default all ``L * rollouts``); the others come back PENDING
    (a resumed run passes those still pending). level_ids: (L,) the level index each level's
    actions are keyed by (default 0..L-1; a pool with skipped levels passes their positions in
    the pool). progress(n) is called after each chunk with
    the episodes decided since the previous call. devices: local devices to use (default all).
    """
    params = E.EnvParams() if params is None else params
    n_levels = int(levels.ball.shape[0])
    total = n_levels * settings.rollouts
    if total >= 2**31:
        raise ValueError(f"{total} episodes do not fit int32 job ids")
    wanted = np.arange(total, dtype=np.int64) if jobs is None else np.unique(np.asarray(jobs, np.int64))
    if wanted.size and (wanted[0] < 0 or wanted[-1] >= total):
        raise ValueError(f"job ids must lie in [0, {total})")
    result = PlayResult(*(np.zeros((n_levels, settings.rollouts), np.int8) for _ in range(2)))
    if wanted.size == 0:
        return result

    n_dev = devices or jax.local_device_count()
    lists = [wanted[d::n_dev] for d in range(n_dev)]
    size = bucket(max(len(x) for x in lists))
    table = np.full((n_dev, size), -1, np.int32)
    counts = np.array([len(x) for x in lists], np.int32)
    for d, ids in enumerate(lists):
        table[d, : len(ids)] = ids
    padded = bucket(n_levels, minimum=64)
    level_table = pad_levels(levels, padded)
    ids = np.arange(n_levels) if level_ids is None else np.asarray(level_ids)
    if ids.shape != (n_levels,):
        raise ValueError(f"level_ids: expected shape ({n_levels},), got {ids.shape}")
    ids = np.concatenate([ids, np.zeros(padded - n_levels, ids.dtype)]).astype(np.int32)

    start = time.perf_counter()
    init, chunk = _compiled(dataclasses.replace(settings, rollouts=0, seed=0), params, n_dev)
    traced = (np.int32(settings.rollouts), np.int32(settings.seed))
    if n_dev == 1:
        queue = init(level_table, ids, *traced, table[0], counts[0])
    else:
        replicated = jax.tree.map(lambda x: np.broadcast_to(x, (n_dev,) + np.shape(x)), (level_table, ids, *traced))
        queue = init(*replicated, table, counts)
    reported = 0
    while reported < wanted.size:
        queue, decided = chunk(queue)
        decided = int(np.sum(np.asarray(decided)))
        result.calls += 1
        if result.calls == 1:
            result.first_call_seconds = time.perf_counter() - start
        if progress is not None and decided > reported:
            progress(decided - reported)
        reported = decided

    flat = [np.asarray(a).reshape(n_dev, size) for a in (queue.outcome, queue.decisions)]
    for d in range(n_dev):
        ids = table[d, : counts[d]]
        for out, got in zip((result.outcome, result.decisions), flat):
            out.reshape(-1)[ids] = got[d, : counts[d]]
    result.seconds = time.perf_counter() - start
    return result
