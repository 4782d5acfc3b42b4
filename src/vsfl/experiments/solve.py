"""Find a click plan that solves a level by exhaustive search with the batched simulator.

Candidates are plans a policy could play: clicks on the decision grid (every
``frame_skip * action_repeat / fps`` = 0.4 s), distinct eliminable blocks, strictly increasing
times, with 0, 1, ... `max_clicks` clicks. All candidates of a click count are simulated as
batches on the JAX backend; the answer is a solving plan with the fewest clicks, then the
earliest solve time, that the pymunk reference confirms: the best `CONFIRM` solving plans of a
click count are played on pymunk in order of their solve time, and the first that pymunk also
solves is the answer. Plans pymunk rejects are counted (`Solution.rejected_by_pymunk`); on a
level whose ball starts clear of the blocks the two backends agree and there are none.
"""

from __future__ import annotations

import dataclasses
import heapq
import itertools
from collections.abc import Callable, Iterator
from pathlib import Path

from vsfl import constants as C
from vsfl.errors import UserError
from vsfl.game.level import Level
from vsfl.game.plans import PlanResult, simulate_plan_pymunk, simulate_plans_jax
from vsfl.physics.pymunk_backend import PymunkGame

DECISION_S = C.FRAME_SKIP * C.ACTION_REPEAT / C.PHYSICS_FPS
CONFIRM = 16
"""Solving plans of one click count played on pymunk, at most, before trying more clicks."""


@dataclasses.dataclass
class Solution:
    plan: list[list[float]] | None
    result: PlanResult | None
    reference: PlanResult | None
    candidates_tried: int
    rejected_by_pymunk: int = 0

    def to_json(self) -> dict:
        return {
            "plan": self.plan,
            "jax": None if self.result is None else self.result.to_json(),
            "pymunk": None if self.reference is None else self.reference.to_json(),
            "candidates_tried": self.candidates_tried,
            "rejected_by_pymunk": self.rejected_by_pymunk,
        }


def candidate_plans(level: Level, clicks: int) -> Iterator[list[list[float]]]:
    """Every plan with exactly `clicks` clicks on the decision grid (see the module docstring)."""
    times = [round(i * DECISION_S, 6) for i in range(int(C.TIME_LIMIT_S / DECISION_S) + 1) if i * DECISION_S < C.TIME_LIMIT_S]
    for blocks in itertools.permutations(level.eliminable_blocks, clicks):
        for when in itertools.combinations(times, clicks):
            yield [[t, b] for t, b in zip(when, blocks)]


def search_solution(level: Level, max_clicks: int = 2, batch_size: int = 1024,
                    progress: Callable[[int], None] | None = None) -> Solution:
    """The best solving plan with at most `max_clicks` clicks (see the module docstring)."""
    level.check()
    tried = rejected = 0
    for clicks in range(max_clicks + 1):
        # the CONFIRM earliest solving plans, a heap whose root is the latest of them (keys negated)
        best: list[tuple[float, int, list, PlanResult]] = []
        batch: list = []

        def flush(batch: list) -> None:
            nonlocal tried
            if not batch:
                return
            for plan, result in zip(batch, simulate_plans_jax(level, batch, pad_to=batch_size)):
                if result.solved:
                    entry = (-result.time_s, -tried, plan, result)
                    if len(best) < CONFIRM:
                        heapq.heappush(best, entry)
                    elif entry > best[0]:
                        heapq.heapreplace(best, entry)
                tried += 1
            if progress:
                progress(len(batch))
            batch.clear()

        for plan in candidate_plans(level, clicks):
            batch.append(plan)
            if len(batch) == batch_size:
                flush(batch)
        flush(batch)
        for _, _, plan, result in sorted(best, reverse=True):
            reference = simulate_plan_pymunk(level, plan)
            if reference.solved:
                return Solution(plan, result, reference, tried, rejected)
            rejected += 1
    return Solution(None, None, None, tried, rejected)


def count_candidates(level: Level, max_clicks: int) -> int:
    return sum(sum(1 for _ in candidate_plans(level, k)) for k in range(max_clicks + 1))


def rollout_gif(level: Level, plan: list[list[float]], path: Path, fps: int = C.PHYSICS_FPS) -> Path:
    """Write a GIF of `plan` played on the pymunk reference (the picture I-PHYRE would show)."""
    from vsfl.game.plans import parse_plan
    from vsfl.game.render import frame_of_pymunk_game, render_rollout_gif

    clicks = parse_plan(level, plan, fps)
    game = PymunkGame(level.blocks, level.balls, level.eli, level.dynamic, level.joints, level.springs, fps)
    frames = [frame_of_pymunk_game(game, level, caption="t = 0.00 s")]
    by_frame: dict[int, list[int]] = {}
    for f, b in clicks:
        by_frame.setdefault(f, []).append(b)
    for f in range(int(C.TIME_LIMIT_S * fps)):
        for b in by_frame.get(f, []):
            game.click(level.block_centre(b))
        game.step()
        caption = f"t = {(f + 1) / fps:.2f} s" + ("  solved" if game.solved() else "")
        frames.append(frame_of_pymunk_game(game, level, caption=caption))
        if game.solved():
            break
    try:
        return render_rollout_gif(level, frames, path, fps=15, source_fps=fps)
    except OSError as exc:
        raise UserError(f"{path}: cannot write the GIF ({exc.strerror or exc})") from None
