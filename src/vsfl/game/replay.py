"""Replays: a rollout on the pymunk reference, every physics frame kept as a `render.Frame`, with
the clicks it made, for pictures and animations (`vsfl solve`'s GIF, `vsfl view`'s player).

Two ways to drive it:

* `plan_replay(level, plan)`: a click plan (``[[time_s, block_index], ...]``, `vsfl.game.plans`):
  the centre of block ``block_index`` is clicked on physics frame ``round(time_s * fps)``,
  before that frame is stepped (what `simulate_plan_pymunk` does);
* `action_replay(level, actions)`: the Discrete(7) actions of a policy, one per 0.4 s decision
  (``frame_skip * action_repeat`` frames), action k >= 1 clicking the k-th action point of the
  level at the start of its decision, as `vsfl.game.pymunk_env.PymunkEnv.step` does; after the
  last action the game runs on without clicks.

Both run until every ball is below the bottom or the 15 s limit. A `Click` records when it was
made and which block it removed (None: the point was on no eliminable block left), so a
timeline can mark it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

from vsfl import constants as C
from vsfl.errors import UserError
from vsfl.game.level import Level
from vsfl.game.plans import Plan, parse_plan
from vsfl.game.render import Frame, frame_of_pymunk_game
from vsfl.physics.pymunk_backend import PymunkGame


@dataclasses.dataclass(frozen=True)
class Click:
    """One click of a replay: applied before physics frame `frame` (at `time_s` = frame / fps);
    `block`: the index into `level.blocks` of the block it removed, None when it removed none;
    `action`: the policy action (1..6) that made it, None for a plan's click."""

    frame: int
    time_s: float
    block: int | None
    action: int | None = None

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass
class Replay:
    """`frames[f]` is the state after f physics frames (frame 0: the start); `fps` their rate;
    `clicks` in time order; `solved` and `time_s` (the end of the last frame)."""

    frames: list[Frame]
    fps: int
    clicks: list[Click]
    solved: bool

    @property
    def time_s(self) -> float:
        return (len(self.frames) - 1) / self.fps

    def kept_frames(self, fps: float) -> list[int]:
        """The frame indices an animation at `fps` shows: every round(self.fps / fps)-th frame
        and always the last (as `render.render_rollout_gif` keeps them)."""
        stride = 1 if fps >= self.fps else max(1, round(self.fps / fps))
        kept = list(range(0, len(self.frames), stride))
        if kept[-1] != len(self.frames) - 1:
            kept.append(len(self.frames) - 1)
        return kept


def _game(level: Level, fps: int) -> PymunkGame:
    level.check()
    return PymunkGame(level.blocks, level.balls, level.eli, level.dynamic, level.joints, level.springs, fps)


def _caption(game: PymunkGame, fps: int) -> str:
    return f"t = {game.frame / fps:.2f} s" + ("  solved" if game.solved() else "")


def _click(game: PymunkGame, level: Level, point: Sequence[float], fps: int, action: int | None) -> Click:
    before = set(game.slots)
    game.click(point)
    gone = sorted(s for s in before - set(game.slots) if s < level.num_blocks)
    return Click(frame=game.frame, time_s=round(game.frame / fps, 6), block=gone[0] if gone else None, action=action)


def plan_replay(level: Level, plan: Plan, fps: int = C.PHYSICS_FPS) -> Replay:
    """The replay of click plan `plan` (see the module docstring). Raises `UserError` for a plan
    that does not fit the level (`vsfl.game.plans.parse_plan`)."""
    clicks_at: dict[int, list[int]] = {}
    for frame, block in parse_plan(level, plan, fps):
        clicks_at.setdefault(frame, []).append(block)
    game = _game(level, fps)
    frames = [frame_of_pymunk_game(game, level, caption=_caption(game, fps))]
    clicks: list[Click] = []
    for _ in range(int(round(C.TIME_LIMIT_S * fps))):
        for block in clicks_at.get(game.frame, []):
            clicks.append(_click(game, level, level.block_centre(block), fps, None))
        game.step()
        frames.append(frame_of_pymunk_game(game, level, caption=_caption(game, fps)))
        if game.solved():
            break
    return Replay(frames=frames, fps=fps, clicks=clicks, solved=game.solved())


def action_replay(level: Level, actions: Sequence[int], fps: int = C.PHYSICS_FPS,
                  frame_skip: int = C.FRAME_SKIP, action_repeat: int = C.ACTION_REPEAT) -> Replay:
    """The replay of policy actions `actions` (one per decision; see the module docstring).
    Raises `UserError` for an action outside Discrete(7)."""
    actions = [int(a) for a in actions]
    bad = [a for a in actions if not 0 <= a < C.NUM_ACTIONS]
    if bad:
        raise UserError(f"replay: action {bad[0]} is outside Discrete({C.NUM_ACTIONS})")
    game = _game(level, fps)
    points = game.action_points()
    per_decision = frame_skip * action_repeat
    limit = int(round(C.TIME_LIMIT_S * fps))
    frames = [frame_of_pymunk_game(game, level, caption=_caption(game, fps))]
    clicks: list[Click] = []
    while game.frame < limit and not game.solved():
        decision = game.frame // per_decision
        if game.frame % per_decision == 0 and decision < len(actions) and actions[decision] > 0:
            point = points[actions[decision]]
            if (point[0], point[1]) != (0.0, 0.0):
                clicks.append(_click(game, level, point, fps, actions[decision]))
        game.step()
        frames.append(frame_of_pymunk_game(game, level, caption=_caption(game, fps)))
    return Replay(frames=frames, fps=fps, clicks=clicks, solved=game.solved())
