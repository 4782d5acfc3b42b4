"""Click plans: play them on the pymunk reference backend and search for one that solves a level.

A plan is a list of ``[time_s, block_index]``: at physics frame ``round(time_s * fps)`` the
centre of block ``block_index`` (index into ``level.blocks``) is clicked, before that frame is
stepped (`PymunkGame.step` applies the click, then steps 1/fps s). The click follows I-PHYRE's
rule, so it removes the first eliminable block whose rectangle holds that centre.

The search tries plans on the policy's decision grid (one decision every
``frame_skip * action_repeat / fps`` = 0.4 s, thesis Table C.1), so every plan it finds is one
a policy could play: with the fewest clicks first (1, 2, ... up to `max_clicks`), every
ordered choice of distinct eliminable blocks and strictly increasing decision times, in a fixed
order (earlier times first). It is exhaustive up to `max_clicks`; ``stride`` > 1 thins the
time grid for deep searches.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable, Iterator, Sequence

from vsfl import constants as C
from vsfl.game.level import Level
from vsfl.physics.pymunk_backend import PymunkGame

Plan = list[tuple[float, int]]
DECISION_S = C.FRAME_SKIP * C.ACTION_REPEAT / C.PHYSICS_FPS
"""Seconds between two policy decisions (0.4 s)."""

REST_SPEED = 0.5
"""px/s: below this ball speed (and angular speed * radius) for `REST_SECONDS` with no click to
come, the ball is taken to be at rest for good and the episode is stopped early as unsolved."""
REST_SECONDS = 1.0


@dataclasses.dataclass(frozen=True)
class Outcome:
    """solved: the ball centre went below y = 600 within the time limit; time_s: when (or the
    time the episode stopped); removed: block indices (into level.blocks) actually eliminated,
    in click order; clicks_missed: clicks that removed nothing."""

    solved: bool
    time_s: float
    removed: tuple[int, ...]
    clicks_missed: int

    def as_json(self) -> dict:
        return {"solved": self.solved, "time_s": round(self.time_s, 4), "removed": list(self.removed),
                "clicks_missed": self.clicks_missed}


def play_plan(level: Level, plan: Sequence[Sequence[float]], fps: int = C.PHYSICS_FPS,
              time_limit_s: float = C.TIME_LIMIT_S, stop_at_rest: bool = True) -> Outcome:
    """Play `plan` on a fresh `PymunkGame` of `level` for up to `time_limit_s`.

    With `stop_at_rest`, an unsolved episode whose ball has come to rest with no click left is
    stopped early (it can no longer be solved: blocks are static). Raises ValueError for a
    block index out of range."""
    clicks: dict[int, list[int]] = {}
    for time_s, block in plan:
        block = int(block)
        if not 0 <= block < level.num_blocks:
            raise ValueError(f"plan clicks block {block}; the level has {level.num_blocks} blocks")
        clicks.setdefault(round(float(time_s) * fps), []).append(block)
    last_click = max(clicks, default=-1)
    game = PymunkGame(level.blocks, level.balls, level.eli, level.dynamic, level.joints, level.springs, fps=fps)
    bodies0 = list(game.space.bodies)
    removed: list[int] = []
    missed = 0
    rest_frames = 0
    max_frames = round(time_limit_s * fps)
    for frame in range(max_frames):
        pending = clicks.get(frame, [])
        for block in pending[:-1]:  # more than one click on a frame: all but the last alone
            missed += _click(game, level, block, bodies0, removed)
        point = level.block_centre(pending[-1]) if pending else None
        before = list(game.space.bodies)
        game.step(point)
        if pending:
            gone = [bodies0.index(b) for b in before if b not in game.space.bodies]
            removed.extend(gone)
            missed += 0 if gone else 1
        if game.solved():
            return Outcome(True, game.time_s, tuple(removed), missed)
        if stop_at_rest and frame > last_click:
            _, _, vx, vy, _, w = game.ball_state()[0]
            radius = level.balls[0][2]
            rest_frames = rest_frames + 1 if max(abs(vx), abs(vy), abs(w) * radius) < REST_SPEED else 0
            if rest_frames >= REST_SECONDS * fps:
                break
    return Outcome(False, game.time_s, tuple(removed), missed)


def _click(game: PymunkGame, level: Level, block: int, bodies0: list, removed: list[int]) -> int:
    before = list(game.space.bodies)
    game.click(level.block_centre(block))
    gone = [bodies0.index(b) for b in before if b not in game.space.bodies]
    removed.extend(gone)
    return 0 if gone else 1


def decision_times(time_limit_s: float = C.TIME_LIMIT_S, stride: int = 1) -> list[float]:
    """Decision times 0, 0.4, 0.8, ... below the time limit (every `stride`-th of them)."""
    count = int(time_limit_s / DECISION_S - 1e-9) + 1
    return [round(i * DECISION_S, 6) for i in range(0, count, stride)]


def candidate_plans(level: Level, clicks: int, stride: int = 1) -> Iterator[Plan]:
    """Every plan of exactly `clicks` clicks on distinct eliminable blocks at strictly increasing
    decision times, earliest times first."""
    times = decision_times(stride=stride)
    blocks = level.eliminable_blocks
    for chosen_times in itertools.combinations(times, clicks):
        for order in itertools.permutations(blocks, clicks):
            yield list(zip(chosen_times, order))


@dataclasses.dataclass(frozen=True)
class SearchResult:
    """plan: the first solving plan found (None if none); outcome: its replay; clicks: its
    length; tried: plans played; solving_share: the share of the `clicks`-click grid plans that
    solve (None unless `count_all`), a measure of how narrow the solution is."""

    plan: Plan | None
    outcome: Outcome | None
    clicks: int
    tried: int
    solving_share: float | None


def search_plan(level: Level, max_clicks: int = 2, stride: int = 1, count_all: bool = False,
                confirm: Callable[[Plan], bool] | None = None,
                progress: Callable[[int], None] | None = None) -> SearchResult:
    """The first solving plan with the fewest clicks (see the module docstring).

    confirm: an extra test a plan that solves on pymunk must pass to be chosen (e.g. that it
    also solves on the JAX game); `solving_share` counts pymunk solutions only.
    With `count_all`, every plan with that many clicks is played to report `solving_share`."""
    tried = 0
    for clicks in range(1, max_clicks + 1):
        found: tuple[Plan, Outcome] | None = None
        solving = total = 0
        for plan in candidate_plans(level, clicks, stride):
            outcome = play_plan(level, plan)
            tried += 1
            total += 1
            if progress is not None:
                progress(tried)
            if outcome.solved:
                solving += 1
                if found is None and (confirm is None or confirm(plan)):
                    found = (plan, outcome)
                    if not count_all:
                        break
        if found is not None:
            share = solving / total if count_all else None
            return SearchResult(found[0], found[1], clicks, tried, share)
    return SearchResult(None, None, 0, tried, None)


# --------------------------------------------------------------------------- the JAX game
def plan_actions(level: Level, plan: Sequence[Sequence[float]], num_decisions: int) -> list[int]:
    """The env's action per decision for `plan`: decision ``round(time_s / 0.4)`` gets action
    1 + (rank of the block among the eliminable blocks), the others 0 (no-op).

    Raises ValueError when a click is not at a decision time, clicks a block that is not
    eliminable, or two clicks share a decision."""
    actions = [0] * num_decisions
    eliminable = level.eliminable_blocks
    for time_s, block in plan:
        decision = round(float(time_s) / DECISION_S)
        if abs(decision * DECISION_S - float(time_s)) > 1e-6:
            raise ValueError(f"click at {time_s} s is not a decision time (a multiple of {DECISION_S:g} s)")
        if int(block) not in eliminable:
            raise ValueError(f"plan clicks block {block}, which is not eliminable")
        if not 0 <= decision < num_decisions:
            raise ValueError(f"click at {time_s} s is past the time limit")
        if actions[decision]:
            raise ValueError(f"two clicks at decision {decision} ({time_s} s)")
        actions[decision] = 1 + eliminable.index(int(block))
    return actions


def play_plans_jax(levels: Sequence[Level], plans: Sequence[Sequence[Sequence[float]]]) -> list[Outcome]:
    """Play plan i on level i in the batched JAX game (`vsfl.game.env`, default `EnvParams`).

    Plans must click at decision times (`plan_actions`). `removed` in the outcomes lists the
    blocks gone at the end, in index order; `clicks_missed` is not tracked there (always 0)."""
    import jax.numpy as jnp
    import numpy as np

    from vsfl.game.env import EnvParams
    from vsfl.game.level_arrays import stack

    params = EnvParams()
    actions = np.array([plan_actions(lv, plan, params.max_decisions) for lv, plan in zip(levels, plans)], np.int32)
    solved, time_s, active = _jax_runner(params)(stack(list(levels)), jnp.asarray(actions))
    outcomes = []
    for i, level in enumerate(levels):
        gone = tuple(int(b) for b in np.flatnonzero(~np.asarray(active[i])[: level.num_blocks]))
        outcomes.append(Outcome(bool(solved[i]), float(time_s[i]), gone, 0))
    return outcomes


_RUNNERS: dict = {}


def _jax_runner(params):
    if params in _RUNNERS:
        return _RUNNERS[params]
    import jax
    import jax.numpy as jnp

    from vsfl.game.env import reset_to_level, step

    def one(level, actions):
        key = jax.random.key(0)
        _, state = reset_to_level(key, level, params)

        def body(carry, action):
            state, solved, time_s = carry
            _, state, _, terminated, _, info = step(key, state, action, params)
            return (state, solved | terminated, jnp.where(terminated, info["time_s"], time_s)), None

        init = (state, jnp.asarray(False), jnp.asarray(params.time_limit_s, jnp.float32))
        (state, solved, time_s), _ = jax.lax.scan(body, init, actions)
        return solved, time_s, state.physics.block_active

    _RUNNERS[params] = jax.jit(jax.vmap(one))
    return _RUNNERS[params]
