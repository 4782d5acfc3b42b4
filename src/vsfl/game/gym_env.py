"""A Gymnasium environment for one level, on either backend.

Observation ``Box(0, 1, (122,), float32)``, action ``Discrete(7)``; timing, reward and
termination as in `vsfl.game.env` (one step is one policy decision of 0.4 s). ``backend="jax"``
runs the batched simulator's jitted step for a single scene; ``backend="pymunk"`` the
reference (any level). ``reset(options={"level": Level})`` switches level.
``render_mode="rgb_array"`` returns the 600 x 600 picture.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import jax
import numpy as np
from gymnasium import spaces

from vsfl import constants as C
from vsfl.game import env as E
from vsfl.game.level import Level
from vsfl.game.level_arrays import from_level
from vsfl.game.pymunk_env import PymunkEnv


class VsflEnv(gym.Env):
    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, level: Level, backend: str = "jax", render_mode: str | None = None,
                 params: E.EnvParams | None = None):
        if backend not in ("jax", "pymunk"):
            raise ValueError(f"backend must be 'jax' or 'pymunk', got {backend!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.backend = backend
        self.render_mode = render_mode
        self.params = params or E.EnvParams()
        self.observation_space = spaces.Box(0.0, 1.0, (C.OBSERVATION_SIZE,), np.float32)
        self.action_space = spaces.Discrete(C.NUM_ACTIONS)
        self._step = jax.jit(lambda state, action: E.step(jax.random.PRNGKey(0), state, action, self.params))
        self._reset = jax.jit(lambda level: E.reset_to_level(jax.random.PRNGKey(0), level, self.params))
        self._set_level(level)

    def _set_level(self, level: Level) -> None:
        self.level = level.check()
        if self.backend == "jax":
            self._arrays = from_level(level)
        else:
            p = self.params
            self._pymunk = PymunkEnv(level, p.frame_skip, p.action_repeat, p.fps, p.time_limit_s, p.reward_scale)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if options and "level" in options:
            self._set_level(options["level"])
        if self.backend == "jax":
            obs, self._state = self._reset(self._arrays)
            return np.asarray(obs), {}
        return self._pymunk.reset()

    def step(self, action):
        action = int(action)
        if not self.action_space.contains(action):
            raise ValueError(f"action {action} is outside {self.action_space}")
        if self.backend == "pymunk":
            return self._pymunk.step(action)
        obs, self._state, reward, terminated, truncated, info = self._step(self._state, np.int32(action))
        info = {k: v.item() for k, v in info.items()}
        return np.asarray(obs), float(reward), bool(terminated), bool(truncated), info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from vsfl.game.render import frame_of_env_state, frame_of_pymunk_game, render_frame

        if self.backend == "jax":
            frame = frame_of_env_state(self._state, self.level)
        else:
            frame = frame_of_pymunk_game(self._pymunk.game, self.level)
        return np.asarray(render_frame(self.level, frame).convert("RGB"))
