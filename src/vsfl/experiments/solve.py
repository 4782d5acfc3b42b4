"""Find a click plan that solves a level by exhaustive search with the batched simulator.

Candidates are plans a policy could play: clicks on the decision grid (every
``frame_skip * action_repeat / fps`` = 0.4 s), distinct eliminable blocks, strictly increasing
times, with 0, 1, ... `max_clicks` clicks. All candidates of a click count are simulated as
batches on the JAX backend; the answer is a solving plan with the fewest clicks, then the
earliest solve time. It is confirmed on the pymunk reference.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable, Iterator
from pathlib import Path

from vsfl import constants as C
from vsfl.errors import UserError
from vsfl.game.level import Level
from vsfl.game.plans import PlanResult, simulate_plan_pymunk, simulate_plans_jax
from vsfl.physics.pymunk_backend import PymunkGame

DECISION_S = C.FRAME_SKIP * C.ACTION_REPEAT / C.PHYSICS_FPS


@dataclasses.dataclass
class Solution:
    plan: list[list[float]] | None
    result: PlanResult | None
    reference: PlanResult | None
    candidates_tried: int

    def to_json(self) -> dict:
        return {
            "plan": self.plan,
            "jax": None if self.result is None else self.result.to_json(),
            "pymunk": None if self.reference is None else self.reference.to_json(),
            "candidates_tried": self.candidates_tried,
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
    tried = 0
    for clicks in range(max_clicks + 1):
        best: tuple[float, list, PlanResult] | None = None
        batch: list = []

        def flush(batch: list) -> None:
            nonlocal best, tried
            if not batch:
                return
            for plan, result in zip(batch, simulate_plans_jax(level, batch, pad_to=batch_size)):
                if result.solved and (best is None or result.time_s < best[0]):
                    best = (result.time_s, plan, result)
            tried += len(batch)
            if progress:
                progress(len(batch))
            batch.clear()

        for plan in candidate_plans(level, clicks):
            batch.append(plan)
            if len(batch) == batch_size:
                flush(batch)
        flush(batch)
        if best is not None:
            _, plan, result = best
            return Solution(plan, result, simulate_plan_pymunk(level, plan), tried)
    return Solution(None, None, None, tried)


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
