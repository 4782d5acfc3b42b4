"""The reference stack a user would otherwise assemble, for the speed benchmark:
stable-baselines3 PPO (torch, CPU) on the `iphyre` package's simulator wrapped as I-PHYRE's
on-the-fly gym environment, with vsfl's PPO hyperparameters.

Environment (`IPhyreOnTheFly`, one per worker): `iphyre.simulator.IPHYRE(game, fps=10)`;
observation = `get_all_property()` as float32 with columns 0-4 divided by 600, everything
clipped to [0, 1], flattened (108), then the 7 x 2 action positions / 600 (122 floats);
Discrete(7) over `get_action_space()`; reward x reward_scale; terminated on success, truncated
after 150 steps (15 s at fps 10). The game is the thesis template, registered in iphyre's PARAS.

Policy: SB3 "MlpPolicy" with separate actor and critic MLPs 122 -> 256 -> 256 (tanh, orthogonal
init), heads 7 and 1: the same layer sizes as vsfl's MLP, without its per-object / per-action
encoders (SB3 has none; the encoders are ~10% of vsfl's FLOPs). SB3's value loss is a plain MSE,
so vf_coef 0.25 gives the same objective as vsfl's 0.5 x (0.5 MSE).

Needs the `baseline` extra: pip install 'vsfl[baseline]' (torch, stable-baselines3, iphyre).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import ClassVar

import numpy as np

from vsfl.errors import UserError
from vsfl.ppo.config import PPOConfig

GAME_NAME = "vsfl_template"
BASELINE_FPS = 10
BASELINE_MAX_STEPS = 150


def _require():
    try:
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        import gymnasium  # noqa: F401
        import iphyre.games  # noqa: F401
        import stable_baselines3  # noqa: F401
        import torch  # noqa: F401
    except ImportError as exc:
        raise UserError(f"the baseline needs torch, stable-baselines3 and iphyre ({exc.name} is missing): "
                        "pip install 'vsfl[baseline]'") from None


def make_env_class():
    """The on-the-fly gym env class (defined lazily: gymnasium and iphyre are imported here)."""
    import gymnasium as gym
    from iphyre import games
    from iphyre.simulator import IPHYRE

    from vsfl.game.builtin import template

    games.PARAS.setdefault(GAME_NAME, template().to_dict())

    class IPhyreOnTheFly(gym.Env):
        """I-PHYRE's on-the-fly RL environment (module docstring)."""

        metadata: ClassVar[dict] = {"render_modes": []}

        def __init__(self, game: str = GAME_NAME, fps: int = BASELINE_FPS, max_steps: int = BASELINE_MAX_STEPS,
                     reward_scale: float = 0.001):
            self.sim = IPHYRE(game, fps=fps)
            self.action_positions = [list(map(float, p)) for p in self.sim.get_action_space()]
            self.action_part = (np.asarray(self.action_positions, np.float32) / 600.0).ravel()
            self.max_steps, self.reward_scale = max_steps, reward_scale
            self.observation_space = gym.spaces.Box(0.0, 1.0, (122,), np.float32)
            self.action_space = gym.spaces.Discrete(len(self.action_positions))
            self.steps = 0

        def _obs(self, props) -> np.ndarray:
            props = np.asarray(props, np.float32)
            props[:, :5] /= 600.0
            return np.concatenate([np.clip(props, 0.0, 1.0).ravel(), self.action_part]).astype(np.float32)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.steps = 0
            return self._obs(self.sim.reset()), {}

        def step(self, action):
            props, reward, done = self.sim.step(self.action_positions[int(action)])
            self.steps += 1
            truncated = (not done) and self.steps >= self.max_steps
            return self._obs(props), float(reward) * self.reward_scale, bool(done), bool(truncated), {}

    return IPhyreOnTheFly


def make_baseline(config: PPOConfig, processes: int = 0, threads: int | None = None, vec=None):
    """An SB3 PPO with `config`'s hyperparameters on `config.num_envs` on-the-fly envs (in this
    process, or in `processes` subprocess workers), or on the SB3 VecEnv `vec` (e.g.
    `vsfl.bench.sb3_env.make_vec_env`). Returns (model, timers) where timers collects the
    seconds of each rollout and update phase."""
    _require()
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    torch.set_num_threads(threads or os.cpu_count() or 1)
    if vec is None:
        env_class = make_env_class()
        factories = [lambda: env_class(reward_scale=config.reward_scale) for _ in range(config.num_envs)]
        vec = SubprocVecEnv(factories, start_method="fork") if processes else DummyVecEnv(factories)
    timers: dict[str, list[float]] = {"rollout_s": [], "update_s": []}

    class TimedPPO(PPO):
        def collect_rollouts(self, *args, **kwargs):
            started = time.perf_counter()
            out = super().collect_rollouts(*args, **kwargs)
            timers["rollout_s"].append(time.perf_counter() - started)
            return out

        def train(self):
            started = time.perf_counter()
            super().train()
            timers["update_s"].append(time.perf_counter() - started)

    total_updates = config.num_iterations

    def learning_rate(progress_remaining: float) -> float:
        return config.learning_rate * progress_remaining if config.anneal_lr else config.learning_rate

    model = TimedPPO(
        "MlpPolicy", vec, learning_rate=learning_rate, n_steps=config.num_steps,
        batch_size=config.minibatch_size, n_epochs=config.update_epochs, gamma=config.gamma,
        gae_lambda=config.gae_lambda, clip_range=config.clip_coef, ent_coef=config.ent_coef,
        vf_coef=config.vf_coef / 2, max_grad_norm=config.max_grad_norm, target_kl=config.target_kl,
        normalize_advantage=config.normalize_advantages, device="cpu", verbose=0, seed=0,
        policy_kwargs=dict(net_arch=dict(pi=list(config.mlp_hidden), vf=list(config.mlp_hidden)),
                           activation_fn=torch.nn.Tanh, ortho_init=True,
                           optimizer_kwargs=dict(eps=config.adam_eps)))
    del total_updates
    return model, timers


def measure_baseline(config: PPOConfig | None = None, iterations: int = 3, processes: int = 0,
                     threads: int | None = None, log: Callable[[str], None] = print) -> dict:
    """Per-phase speed of the baseline: one warm-up iteration, then `iterations` timed ones."""
    config = config or PPOConfig()
    model, timers = make_baseline(config, processes=processes, threads=threads)
    log(f"baseline: SB3 PPO, {config.num_envs} envs ({f'{processes} processes' if processes else 'in-process'})")
    model.learn(total_timesteps=config.batch_size)  # warm-up iteration
    for values in timers.values():
        values.clear()
    started = time.perf_counter()
    model.learn(total_timesteps=config.batch_size * iterations, reset_num_timesteps=False)
    elapsed = time.perf_counter() - started
    model.get_env().close()
    rollout_s = float(np.median(timers["rollout_s"]))
    update_s = float(np.median(timers["update_s"]))
    return {
        "rollout_s": rollout_s,
        "rollout_steps_per_s": config.batch_size / rollout_s,
        "update_s": update_s,
        "iteration_s": elapsed / iterations,
        "steps_per_s": config.batch_size * iterations / elapsed,
    }
