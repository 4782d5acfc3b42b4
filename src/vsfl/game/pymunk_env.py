"""The game on the pymunk reference backend, with the same observation, actions, timing and
reward as `vsfl.game.env` (see its docstring), for any valid level (several balls, dynamic
blocks, joints, springs). Host-side numpy; one environment per object.

Used by the Gymnasium wrapper's ``backend="pymunk"`` and by the benchmarks.
"""

from __future__ import annotations

import numpy as np

from vsfl import constants as C
from vsfl.game.level import Level
from vsfl.physics.pymunk_backend import PymunkGame


def wrapper_observation(object_rows: np.ndarray, action_points) -> np.ndarray:
    """I-PHYRE's on-the-fly wrapper processing: float32 rows, columns 0-4 / 600, clipped to
    [0, 1], flattened, then the action points / 600 (float32): (122,)."""
    rows = np.array(object_rows, dtype=np.float32)
    rows[:, :5] /= C.WORLD_SIZE
    rows = rows.clip(0.0, 1.0).reshape(-1)
    actions = np.array(action_points, dtype=np.float32).reshape(-1) / C.WORLD_SIZE
    return np.concatenate((rows, actions))


class PymunkEnv:
    """reset() -> (obs, info); step(action) -> (obs, reward, terminated, truncated, info);
    decide(action) -> the same without obs."""

    def __init__(self, level: Level, frame_skip: int = C.FRAME_SKIP, action_repeat: int = C.ACTION_REPEAT,
                 fps: int = C.PHYSICS_FPS, time_limit_s: float = C.TIME_LIMIT_S, reward_scale: float = C.REWARD_SCALE):
        self.level = level.check()
        self.frame_skip, self.action_repeat, self.fps = frame_skip, action_repeat, fps
        self.max_frames = int(round(time_limit_s * fps))
        self.reward_scale = reward_scale
        self.game = PymunkGame(level.blocks, level.balls, level.eli, level.dynamic, level.joints, level.springs, fps)
        self.action_points = self.game.action_points()

    def observe(self) -> np.ndarray:
        return wrapper_observation(self.game.object_rows(), self.action_points)

    def reset(self) -> tuple[np.ndarray, dict]:
        self.game.reset()
        return self.observe(), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        reward, terminated, truncated, info = self.decide(action)
        return self.observe(), reward, terminated, truncated, info

    def decide(self, action: int) -> tuple[float, bool, bool, dict]:
        """`step` without the observation (reward, terminated, truncated, info): for callers that
        do not read it (the random policy's rollouts), since building it costs as much as the
        physics."""
        if not 0 <= int(action) < C.NUM_ACTIONS:
            raise ValueError(f"action {action} is outside Discrete({C.NUM_ACTIONS})")
        game = self.game
        running = not game.solved() and game.frame < self.max_frames
        eliminated = 0
        frames_run = 0
        if running:
            point = self.action_points[int(action)]
            if (point[0], point[1]) != (0.0, 0.0):
                eliminated = int(game.click(point) >= 0)
            budget = min(self.frame_skip * self.action_repeat, self.max_frames - game.frame)
            while frames_run < budget and not game.solved():
                game.step()
                frames_run += 1
        solved = game.solved()
        terminated = running and solved
        truncated = running and not solved and game.frame >= self.max_frames
        env_steps = -(-frames_run // self.frame_skip)
        raw = (C.STEP_PENALTY_PER_SECOND * self.frame_skip / self.fps * env_steps
               + C.ELIMINATION_REWARD * eliminated + C.SUCCESS_REWARD * terminated)
        info = {"solved": solved, "time_s": game.frame / self.fps, "eliminations": eliminated}
        return float(np.float32(raw * self.reward_scale)), terminated, truncated, info
