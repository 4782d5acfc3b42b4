"""Click plans: a list of ``[time_s, block_index]`` clicks, simulated frame by frame.

A click at ``time_s`` is applied on physics frame ``round(time_s * fps)`` (frame 0 is the first
step), before that frame is stepped; it clicks the centre of block ``block_index`` (an index
into the level's ``block`` list) with I-PHYRE's elimination rule. A plan is simulated for the
15 s time limit or until the ball is below y = 600.

`PlanResult` carries the solve time (the end of the frame on which every ball is below the
bottom) and the ball centre at t = 1, 2, 3 and 5 s (None once solved).

Two backends: `simulate_plans_jax` (one ball, static blocks; many plans as one batch) and
`simulate_plan_pymunk` (the reference; any level).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from vsfl import constants as C
from vsfl.errors import UserError
from vsfl.game import rules
from vsfl.game.level import Level
from vsfl.game.level_arrays import LevelArrays, UnsupportedLevel, from_level, stack
from vsfl.physics import jax_sim
from vsfl.physics.parallel import device_parallel
from vsfl.physics.pymunk_backend import PymunkGame

REPORT_TIMES_S = (1, 2, 3, 5)
"""Times at which results report the ball centre."""

Plan = Sequence[Sequence[float]]


@dataclasses.dataclass(frozen=True)
class PlanResult:
    solved: bool
    time_s: float | None
    ball_xy: dict[str, list[float] | None]

    def to_json(self) -> dict:
        return {"solved": self.solved, "time_s": self.time_s, "ball_xy": self.ball_xy}


def parse_plan(level: Level, plan: object, fps: int = C.PHYSICS_FPS) -> list[tuple[int, int]]:
    """Check a plan against `level` and turn it into sorted (frame, block_index) pairs.

    Raises `UserError` (one line) for a malformed plan, an unknown block, a block that is not
    eliminable, a negative or non-finite time, or a time past the limit.
    """
    if not isinstance(plan, (list, tuple)):
        raise UserError(f"plan: expected a list of [time_s, block_index] pairs, got {type(plan).__name__}")
    clicks = []
    for i, click in enumerate(plan):
        if not isinstance(click, (list, tuple)) or len(click) != 2:
            raise UserError(f"plan[{i}]: expected [time_s, block_index], got {click!r}")
        time_s, block = click
        if isinstance(time_s, bool) or not isinstance(time_s, (int, float)):
            raise UserError(f"plan[{i}]: time {time_s!r} is not a finite number of seconds")
        if isinstance(time_s, int) and time_s.bit_length() > 64:
            raise UserError(f"plan[{i}][0]: number out of range")
        if not math.isfinite(time_s):
            raise UserError(f"plan[{i}]: time {time_s!r} is not a finite number of seconds")
        if time_s < 0:
            raise UserError(f"plan[{i}]: time {time_s:g} s is negative")
        if time_s > C.TIME_LIMIT_S:
            raise UserError(f"plan[{i}]: time {time_s:g} s is past the {C.TIME_LIMIT_S:g} s limit")
        if isinstance(block, bool) or not isinstance(block, int) and not (isinstance(block, float) and block.is_integer()):
            raise UserError(f"plan[{i}]: block index {block!r} is not an integer")
        if isinstance(block, int) and block.bit_length() > 64:
            raise UserError(f"plan[{i}][1]: number out of range")
        block = int(block)
        if not 0 <= block < level.num_blocks:
            raise UserError(f"plan[{i}]: unknown block {block} (the level has blocks 0..{level.num_blocks - 1})")
        if level.eli[block] != 1:
            raise UserError(f"plan[{i}]: block {block} is fixed (not eliminable)")
        clicks.append((int(round(time_s * fps)), block))
    return sorted(clicks)


def _result(solve_frame: int | None, positions: dict[int, np.ndarray], fps: int) -> PlanResult:
    ball_xy: dict[str, list[float] | None] = {}
    for t in REPORT_TIMES_S:
        frame = t * fps
        if solve_frame is not None and solve_frame <= frame:
            ball_xy[str(t)] = None
        else:
            ball_xy[str(t)] = [round(float(v), 3) for v in positions[frame]]
    time_s = None if solve_frame is None else round(solve_frame / fps, 6)
    return PlanResult(solved=solve_frame is not None, time_s=time_s, ball_xy=ball_xy)


# ------------------------------------------------------------------------------------- pymunk
def simulate_plan_pymunk(level: Level, plan: Plan, fps: int = C.PHYSICS_FPS) -> PlanResult:
    """The reference: the plan on `PymunkGame` (any valid level), frame by frame."""
    level.check()
    clicks = parse_plan(level, plan, fps)
    game = PymunkGame(level.blocks, level.balls, level.eli, level.dynamic, level.joints, level.springs, fps)
    by_frame: dict[int, list[int]] = {}
    for frame, block in clicks:
        by_frame.setdefault(frame, []).append(block)
    positions: dict[int, np.ndarray] = {}
    max_frames = int(round(C.TIME_LIMIT_S * fps))
    for frame in range(max_frames):
        for block in by_frame.get(frame, [])[:-1]:
            game.click(level.block_centre(block))
        last = by_frame.get(frame, [])
        game.step(level.block_centre(last[-1]) if last else None)
        positions[frame + 1] = game.ball_positions()[0]
        if game.solved():
            return _result(frame + 1, positions, fps)
    return _result(None, positions, fps)


# ------------------------------------------------------------------------------------- jax
STEP_FRAMES = 24
"""Frames the JAX plan simulator runs per step; a scene stops early at its next event."""

CLICK_CHUNK = 16
"""Clicks the JAX plan simulator reads per call of its (fixed-shape) click pass."""

MAX_REMOVALS = C.MAX_ELIMINABLE
"""Blocks a plan can remove: each effective click removes a distinct eliminable block."""


@functools.cache
def _click_pass():
    """`_removals_chunk`, jitted (one compiled program for every plan length)."""
    return jax.jit(_removals_chunk)


def _removals_chunk(levels: LevelArrays, active, count, removed_frames, removed_blocks, click_frames, click_blocks):
    """Apply one chunk of clicks with I-PHYRE's elimination rule (`rules.clicked_block`).

    levels: batched LevelArrays (P); active: (P, MAX_BLOCKS) blocks still present; count: (P,)
    removals so far; removed_frames/removed_blocks: (P, MAX_REMOVALS) the frame and block of each
    removal so far (-1 = none); click_frames/click_blocks: (P, CLICK_CHUNK) int32 in plan order,
    -1 = no click. Which block a click removes depends only on the clicks before it (physics
    never changes which blocks are present), so this pass turns any plan into at most
    `MAX_REMOVALS` (frame, block) removals for the physics."""

    def one(level, active, count, rem_frames, rem_blocks, frames, blocks):
        centres = rules.block_centres(level)

        def click(carry, fb):
            active, count, rem_frames, rem_blocks = carry
            frame, block = fb
            point = jnp.where(block >= 0, centres[jnp.maximum(block, 0)], 0.0)
            hit = rules.clicked_block(level, active, point)
            removes = hit >= 0
            slot = jnp.arange(MAX_REMOVALS) == count
            rem_frames = jnp.where(removes & slot, frame, rem_frames)
            rem_blocks = jnp.where(removes & slot, hit, rem_blocks)
            active = active & ~(jnp.arange(active.shape[0]) == hit)
            return (active, count + removes.astype(jnp.int32), rem_frames, rem_blocks), None

        carry, _ = jax.lax.scan(click, (active, count, rem_frames, rem_blocks), (frames, blocks))
        return carry

    return jax.vmap(one)(levels, active, count, removed_frames, removed_blocks, click_frames, click_blocks)


def plan_removals(batch: LevelArrays, parsed: Sequence[Sequence[tuple[int, int]]]) -> tuple[np.ndarray, np.ndarray]:
    """The (frame, block) removals of each parsed plan on its level of `batch` (P levels, at
    least len(parsed)): two (P, MAX_REMOVALS) int32 arrays, -1 where a plan removes fewer
    blocks. Clicks are read `CLICK_CHUNK` at a time, so every plan length runs the same
    compiled program."""
    padded = batch.ball.shape[0]
    longest = max((len(p) for p in parsed), default=0)
    width = -(-longest // CLICK_CHUNK) * CLICK_CHUNK
    frames = np.full((padded, width), -1, np.int32)
    blocks = np.full((padded, width), -1, np.int32)
    for i, clicks in enumerate(parsed):
        if clicks:
            frames[i, :len(clicks)], blocks[i, :len(clicks)] = np.asarray(clicks, np.int32).T
    active = batch.block_exists
    count = jnp.zeros(padded, jnp.int32)
    rem_frames = jnp.full((padded, MAX_REMOVALS), -1, jnp.int32)
    rem_blocks = jnp.full((padded, MAX_REMOVALS), -1, jnp.int32)
    run = _click_pass()
    for start in range(0, width, CLICK_CHUNK):
        chunk = slice(start, start + CLICK_CHUNK)
        active, count, rem_frames, rem_blocks = run(batch, active, count, rem_frames, rem_blocks,
                                                    jnp.asarray(frames[:, chunk]), jnp.asarray(blocks[:, chunk]))
    return np.asarray(rem_frames), np.asarray(rem_blocks)


@functools.cache
def _batch_runner(max_frames: int, fps: int, solver_iterations: int, contact_slots: int):
    """`_simulate_batch` for these settings, jitted and split over all local devices."""
    return device_parallel(functools.partial(
        _simulate_batch, max_frames=max_frames, fps=fps, solver_iterations=solver_iterations,
        contact_slots=contact_slots))


def _simulate_batch(levels: LevelArrays, removed_frames, removed_blocks, max_frames, fps, solver_iterations, contact_slots):
    """levels: batched LevelArrays (P); removed_frames/removed_blocks: (P, MAX_REMOVALS) int32
    from `plan_removals`, -1 = none. Returns solve frame (P,) (-1 if unsolved) and ball
    positions (P, len(REPORT_TIMES_S), 2).

    Each scene advances from event to event (a removal frame, a report frame, the time limit)
    in runs of up to `STEP_FRAMES` frames, so the physics runs many frames per call; the loop
    ends when every scene of the batch is solved or at the time limit."""
    params = jax_sim.PhysicsParams(dt=1.0 / fps, solver_iterations=solver_iterations, contact_slots=contact_slots)
    report = jnp.array([t * fps for t in REPORT_TIMES_S], jnp.int32)
    n_steps = -(-max_frames // STEP_FRAMES) + MAX_REMOVALS + len(REPORT_TIMES_S) + 1

    def one(level, frames, blocks):
        scene = jax_sim.Scene(level.block_a, level.block_b, level.ball[2])
        state = jax_sim.initial_state(level.ball[:2], level.block_exists)
        events = jnp.concatenate([jnp.where(blocks >= 0, frames, max_frames), report, jnp.array([max_frames])])

        def step(carry):
            state, frame, solve_frame, reported, k = carry
            running = solve_frame < 0
            for m in range(MAX_REMOVALS):
                due = running & (frames[m] == frame) & (blocks[m] >= 0)
                state = jax_sim.eliminate(state, jnp.where(due, blocks[m], -1))
            next_event = jnp.min(jnp.where(events > frame, events, max_frames))
            budget = jnp.where(running, next_event - frame, 0)
            state, ran = jax_sim.run_frames(state, scene, params, STEP_FRAMES, budget, floor_y=C.WORLD_SIZE)
            frame = frame + ran
            solve_frame = jnp.where(running & rules.solved(state.position), frame, solve_frame)
            reported = jnp.where((report == frame)[:, None] & running, state.position[None, :], reported)
            return state, frame, solve_frame, reported, k + 1

        def more(carry):
            _, frame, solve_frame, _, k = carry
            return (k < n_steps) & (solve_frame < 0) & (frame < max_frames)

        init = (state, jnp.int32(0), jnp.int32(-1), jnp.zeros((len(REPORT_TIMES_S), 2), jnp.float32), jnp.int32(0))
        _, _, solve_frame, reported, _ = jax.lax.while_loop(more, step, init)
        return solve_frame, reported

    return jax.vmap(one)(levels, removed_frames, removed_blocks)


def simulate_plans_jax(
    level: Level | Sequence[Level],
    plans: Sequence[Plan],
    fps: int = C.PHYSICS_FPS,
    solver_iterations: int = C.SOLVER_ITERATIONS,
    contact_slots: int = 2,
    pad_to: int | None = None,
) -> list[PlanResult]:
    """Simulate many plans as one batch on the JAX backend. `level` is one level for all
    plans or one level per plan. `pad_to` fixes the compiled batch size (callers that make
    many calls pass their batch size). Plans of any length run the same compiled programs
    (`plan_removals`). Raises `UserError` when the backend cannot run a level."""
    levels = [level] * len(plans) if isinstance(level, Level) else list(level)
    if len(levels) != len(plans):
        raise ValueError(f"{len(levels)} levels for {len(plans)} plans")
    if not plans:
        return []
    parsed = [parse_plan(lv, plan, fps) for lv, plan in zip(levels, plans)]
    arrays = list(levels)
    try:
        for lv in {lv.stable_hash(): lv for lv in levels}.values():
            from_level(lv)
    except UnsupportedLevel as exc:
        raise UserError(str(exc)) from None
    # Pad the batch (to a power of two up to 1024, then to a multiple of 1024), so that
    # repeated calls reuse a few compiled shapes.
    padded = max(8, 1 << (len(plans) - 1).bit_length()) if len(plans) <= 1024 else -(-len(plans) // 1024) * 1024
    if pad_to is not None:
        padded = max(pad_to, len(plans))
    arrays += [arrays[0]] * (padded - len(arrays))
    batch = stack(arrays)
    frames, blocks = plan_removals(batch, parsed)
    max_frames = int(round(C.TIME_LIMIT_S * fps))
    runner = _batch_runner(max_frames, fps, solver_iterations, contact_slots)
    solve, reported = runner(batch, jnp.asarray(frames), jnp.asarray(blocks))
    solve, reported = np.asarray(solve), np.asarray(reported)
    results = []
    for i in range(len(plans)):
        positions = {t * fps: reported[i, j] for j, t in enumerate(REPORT_TIMES_S)}
        results.append(_result(int(solve[i]) if solve[i] >= 0 else None, positions, fps))
    return results
