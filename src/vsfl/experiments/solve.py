"""Find a click plan that solves a level by exhaustive search with the batched simulator.

Candidates are plans a policy could play: clicks on the decision grid (every
``frame_skip * action_repeat / fps`` = 0.4 s), distinct eliminable blocks, strictly increasing
times, with 0, 1, ... `max_clicks` clicks. All candidates of a click count are simulated as
batches on the JAX backend; the answer is a solving plan with the fewest clicks, then the
earliest solve time, that the pymunk reference confirms: the best `CONFIRM` solving plans of a
click count are played on pymunk in order of their solve time, and the first that pymunk also
solves is the answer. Plans pymunk rejects are counted (`Solution.rejected_by_pymunk`); on a
level whose ball starts clear of the blocks the two backends agree and there are none.

With ``stop_at_first`` (existence is all that is asked, `vsfl headroom`) the search stops at the
first plan, in candidate order, that solves on the JAX backend and is confirmed on pymunk
(fewest clicks still come first; within a click count, the earliest candidate, not the earliest
solve). ``time_budget_s`` bounds the search: it stops between batches once the budget is spent.
`Solution.searched_clicks` says how far the search got: every plan with at most that many clicks
was simulated (-1: not even the empty plan).
"""

from __future__ import annotations

import dataclasses
import heapq
import itertools
import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from vsfl import constants as C
from vsfl.errors import UserError
from vsfl.game.level import Level
from vsfl.game.plans import PlanResult, simulate_plan_pymunk, simulate_plans_jax

DECISION_S = C.FRAME_SKIP * C.ACTION_REPEAT / C.PHYSICS_FPS
CONFIRM = 16
"""Solving plans of one click count played on pymunk, at most, before trying more clicks."""


@dataclasses.dataclass
class Solution:
    """plan: the solving plan found (None: none); result / reference: its run on the JAX backend
    and on pymunk; candidates_tried: plans simulated; searched_clicks: every plan with at most
    this many clicks was simulated (-1: none); cut: the time budget ended the search before
    `max_clicks` was searched through (or before a plan was found)."""

    plan: list[list[float]] | None
    result: PlanResult | None
    reference: PlanResult | None
    candidates_tried: int
    searched_clicks: int = -1
    cut: bool = False
    rejected_by_pymunk: int = 0

    def to_json(self) -> dict:
        return {
            "plan": self.plan,
            "jax": None if self.result is None else self.result.to_json(),
            "pymunk": None if self.reference is None else self.reference.to_json(),
            "candidates_tried": self.candidates_tried,
            "searched_clicks": self.searched_clicks,
            "cut": self.cut,
            "rejected_by_pymunk": self.rejected_by_pymunk,
        }


def candidate_plans(level: Level, clicks: int) -> Iterator[list[list[float]]]:
    """Every plan with exactly `clicks` clicks on the decision grid (see the module docstring)."""
    times = [round(i * DECISION_S, 6) for i in range(int(C.TIME_LIMIT_S / DECISION_S) + 1) if i * DECISION_S < C.TIME_LIMIT_S]
    for blocks in itertools.permutations(level.eliminable_blocks, clicks):
        for when in itertools.combinations(times, clicks):
            yield [[t, b] for t, b in zip(when, blocks)]


def _batches(level: Level, clicks: int, batch_size: int) -> Iterator[list]:
    """The plans with `clicks` clicks in candidate order, `batch_size` at a time (a partial batch
    is padded by `simulate_plans_jax` to a power of two, full ones to `batch_size`)."""
    batch: list = []
    for plan in candidate_plans(level, clicks):
        batch.append(plan)
        if len(batch) == batch_size:
            yield batch
            batch = []
    if batch:
        yield batch


def search_solution(level: Level, max_clicks: int = 2, batch_size: int = 1024,
                    progress: Callable[[int], None] | None = None, *, stop_at_first: bool = False,
                    time_budget_s: float | None = None, max_confirmations: int = 8) -> Solution:
    """The best solving plan with at most `max_clicks` clicks (see the module docstring), or
    with `stop_at_first` the first one confirmed on pymunk (at most `max_confirmations` JAX
    solvers are replayed on pymunk; when none of them is confirmed the first JAX solver is
    returned, its `reference` unsolved). `time_budget_s`: stop between batches once spent."""
    level.check()
    deadline = None if time_budget_s is None else time.perf_counter() + time_budget_s
    tried, searched, confirmations, rejected = 0, -1, 0, 0
    unconfirmed: tuple[list, PlanResult, PlanResult] | None = None

    def confirmed_best(best: list) -> Solution | None:
        """The earliest-solving plan of `best` that pymunk confirms (counting the rejected)."""
        nonlocal rejected
        for _, _, plan, result in sorted(best, reverse=True):
            reference = simulate_plan_pymunk(level, plan)
            if reference.solved:
                return Solution(plan, result, reference, tried, searched, rejected_by_pymunk=rejected)
            rejected += 1
        return None

    for clicks in range(max_clicks + 1):
        # the CONFIRM earliest solving plans, a heap whose root is the latest of them (keys negated)
        best: list[tuple[float, int, list, PlanResult]] = []
        for batch in _batches(level, clicks, batch_size):
            if deadline is not None and time.perf_counter() > deadline:
                if unconfirmed is not None:
                    return Solution(*unconfirmed, tried, searched, cut=True)
                found = confirmed_best(best) if best else None  # the click count's plans simulated so far
                if found is not None:
                    return dataclasses.replace(found, cut=True)
                return Solution(None, None, None, tried, searched, cut=True, rejected_by_pymunk=rejected)
            pad = batch_size if len(batch) == batch_size else None
            for index, (plan, result) in enumerate(zip(batch, simulate_plans_jax(level, batch, pad_to=pad))):
                if not result.solved:
                    continue
                if stop_at_first and confirmations < max_confirmations:
                    confirmations += 1
                    reference = simulate_plan_pymunk(level, plan)
                    if reference.solved:
                        return Solution(plan, result, reference, tried + len(batch), clicks - 1,
                                        rejected_by_pymunk=rejected)
                    rejected += 1
                    unconfirmed = unconfirmed or (plan, result, reference)
                entry = (-result.time_s, -(tried + index), plan, result)
                if len(best) < CONFIRM:
                    heapq.heappush(best, entry)
                elif entry > best[0]:
                    heapq.heapreplace(best, entry)
            tried += len(batch)
            if progress:
                progress(len(batch))
        searched = clicks
        if stop_at_first and unconfirmed is not None and confirmations >= max_confirmations:
            return Solution(*unconfirmed, tried, searched, rejected_by_pymunk=rejected)
        if best and not stop_at_first:
            found = confirmed_best(best)
            if found is not None:
                return found
    if unconfirmed is not None:
        return Solution(*unconfirmed, tried, searched, rejected_by_pymunk=rejected)
    return Solution(None, None, None, tried, searched, rejected_by_pymunk=rejected)


COVER_MARGIN_PX = 0.5
"""`covers_every_policy` counts a centre within this distance of another block's rectangle as
inside it (float32 on the simulator, float64 here)."""


def covers_every_policy(level: Level, searched_clicks: int) -> bool:
    """Whether the candidate plans with at most `searched_clicks` clicks cover everything a
    policy can play on `level`, so that "no candidate solves" means "no action sequence solves".

    A policy's action k clicks the centre of the k-th eliminable block at a decision (one action
    per decision, on the 0.4 s grid, `vsfl.game.rules.action_points`). When no eliminable
    block's rectangle contains another eliminable block's centre, that click removes block k
    itself or, once k is gone, nothing; so any action sequence has the effect of the plan that
    clicks each block at its first decision, with distinct blocks at strictly increasing times:
    a candidate plan with at most as many clicks as there are eliminable blocks. True when that
    holds (centres tested with a `COVER_MARGIN_PX` margin) and `searched_clicks` reaches the
    number of eliminable blocks."""
    eliminable = level.eliminable_blocks
    if searched_clicks < len(eliminable):
        return False
    for k in eliminable:
        cx, cy = level.block_centre(k)
        for j in eliminable:
            if j == k:
                continue
            (x1, y1), (x2, y2) = level.blocks[j]
            mx, my = level.block_centre(j)
            length = math.hypot(x1 - x2, y1 - y2)
            if length == 0:
                continue
            ux, uy = (x1 - x2) / length, (y1 - y2) / length
            along = abs((cx - mx) * ux + (cy - my) * uy)
            across = abs((cx - mx) * uy - (cy - my) * ux)
            if along < length / 2 + COVER_MARGIN_PX and across < C.BLOCK_RADIUS + COVER_MARGIN_PX:
                return False
    return True


def count_candidates(level: Level, max_clicks: int) -> int:
    return sum(sum(1 for _ in candidate_plans(level, k)) for k in range(max_clicks + 1))


def rollout_gif(level: Level, plan: list[list[float]], path: Path, fps: int = C.PHYSICS_FPS) -> Path:
    """Write a GIF of `plan` played on the pymunk reference (the picture I-PHYRE would show)."""
    from vsfl.game.render import render_rollout_gif
    from vsfl.game.replay import plan_replay

    replay = plan_replay(level, plan, fps)
    try:
        return render_rollout_gif(level, replay.frames, path, fps=15, source_fps=fps)
    except OSError as exc:
        raise UserError(f"{path}: cannot write the GIF ({exc.strerror or exc})") from None
