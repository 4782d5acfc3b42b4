"""`PPOConfig`: every PPO, network and environment setting of a training run, with the thesis'
Table C.1 values as defaults.

The config is a frozen dataclass: hashable (it is closed over by jitted functions and never
traced), JSON round-trippable (`to_json` / `from_json`, stored in every checkpoint so a policy
can be rebuilt from the checkpoint alone) and overridable field by field (`replace`).
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

from vsfl import constants
from vsfl.errors import UserError

DEFAULT_LEARNING_RATE = 2.5e-4
"""Not in the thesis. CleanRL's PPO default (the thesis bases its PPO on CleanRL); see docs/ppo.md
for the sweep on the template that supports it."""


MAX_TIMESTEPS = 2**31 - 1
"""The most agent-steps a run may train per seed: the runner counts its steps in int32."""


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """A training run's settings. Units: steps are policy decisions (one env step = action_repeat
    x frame_skip physics frames = 0.4 s at the defaults)."""

    # --- Rollout ---------------------------------------------------------------------------------
    num_envs: int = 64
    """Parallel environments per training iteration (Table C.1 "Number of workers")."""
    num_steps: int = 256
    """Policy steps per environment per iteration (Table C.1 "Number of steps")."""
    total_timesteps: int = 30_000_000
    """Training agent-steps of the whole run (scoring steps not included). The run takes
    `num_iterations = total_timesteps // (num_envs * num_steps)` training iterations."""

    # --- PPO update --------------------------------------------------------------------------------
    num_minibatches: int = 4
    """Minibatches per update epoch (Table C.1)."""
    update_epochs: int = 30
    """Passes over the rollout per iteration (Table C.1); fewer when the KL stop fires."""
    gamma: float = 0.99
    """Discount factor (Table C.1)."""
    gae_lambda: float = 0.995
    """GAE lambda (Table C.1)."""
    clip_coef: float = 0.2
    """PPO ratio clip epsilon (Table C.1)."""
    ent_coef: float = 0.01
    """Entropy bonus coefficient (Table C.1)."""
    vf_coef: float = 0.5
    """Value loss coefficient (CleanRL's default; the thesis does not list it)."""
    max_grad_norm: float = 0.5
    """Global-norm clip over the gradients of both networks together (Table C.1)."""
    target_kl: float | None = 0.3
    """Stop the remaining epochs of an iteration once an epoch's mean approximate KL (CleanRL's
    (ratio - 1) - log ratio estimator, averaged over the epoch's minibatches) exceeds this.
    None disables the stop (Table C.1: 0.3)."""
    learning_rate: float = DEFAULT_LEARNING_RATE
    """Adam learning rate at the start of training (not in the thesis; see docs/ppo.md)."""
    anneal_lr: bool = True
    """Anneal the learning rate linearly to 0 over the run's gradient-step slots
    (num_iterations x update_epochs x num_minibatches), indexed by the training iteration, epoch
    and minibatch, so it reaches 0 at the last slot whatever the KL stop or a curriculum's
    gradient-free rollouts do (Table C.1 "Anneal LR: Yes")."""
    adam_eps: float = 1e-5
    """Adam epsilon (CleanRL / PureJaxRL)."""
    normalize_advantages: bool = False
    """Table C.1: no advantage normalisation. Kept as a switch for experiments."""

    # --- Network (thesis Appendix C) --------------------------------------------------------------
    object_hidden: int = 32
    """Hidden width of the per-object encoder (9 -> 32 -> 16)."""
    object_embed: int = 16
    """Output width of the per-object encoder."""
    action_hidden: int = 8
    """Hidden width of the per-action encoder (2 -> 8 -> 16)."""
    action_embed: int = 16
    """Output width of the per-action encoder."""
    mlp_hidden: tuple[int, ...] = (256, 256)
    """Widths of the MLP after the encoders."""
    activation: str = "tanh"
    """Hidden activation everywhere ("tanh" as CleanRL, or "relu")."""

    # --- Environment (Table C.1; passed to vsfl.game.env.EnvParams) ------------------------------
    frame_skip: int = constants.FRAME_SKIP
    """Physics frames per environment step."""
    action_repeat: int = constants.ACTION_REPEAT
    """Environment steps per policy decision."""
    time_limit_s: float = constants.TIME_LIMIT_S
    """Episodes are truncated (not terminated) at this simulated time."""
    reward_scale: float = constants.REWARD_SCALE
    """Multiplies I-PHYRE's reward (Table C.1: 0.001)."""

    # --- Success estimation (SFL / V-SFL scoring, evaluation) ----------------------------------
    success_num_steps: int = 128
    """Policy steps each level is played for by `estimate_success` (with auto-reset to the same
    level); 128 steps = 51 s of play, at least three full 15 s episodes."""
    success_batch_size: int = 250
    """Levels `estimate_success` plays at once (memory versus speed; N is padded to a multiple)."""

    # --- Host loop -------------------------------------------------------------------------------
    iterations_per_chunk: int = 10
    """Training iterations per jitted chunk; the host logs and checkpoints between chunks."""

    def __post_init__(self) -> None:
        problems = []
        for name in ("num_envs", "num_steps", "num_minibatches", "update_epochs", "iterations_per_chunk",
                     "success_num_steps", "success_batch_size", "frame_skip", "action_repeat"):
            if getattr(self, name) < 1:
                problems.append(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.batch_size % self.num_minibatches:
            problems.append(f"num_envs x num_steps ({self.batch_size}) must be divisible by num_minibatches "
                            f"({self.num_minibatches})")
        if self.total_timesteps < self.batch_size:
            problems.append(f"total_timesteps ({self.total_timesteps}) is less than one iteration "
                            f"({self.batch_size} steps)")
        if self.total_timesteps > MAX_TIMESTEPS:
            problems.append(f"total_timesteps ({self.total_timesteps:,}) is more than the int32 step counters hold "
                            f"({MAX_TIMESTEPS:,})")
        if not 0.0 <= self.gamma <= 1.0 or not 0.0 <= self.gae_lambda <= 1.0:
            problems.append("gamma and gae_lambda must be in [0, 1]")
        if self.learning_rate <= 0:
            problems.append(f"learning_rate must be > 0, got {self.learning_rate}")
        if self.activation not in ("tanh", "relu"):
            problems.append(f"activation must be 'tanh' or 'relu', got {self.activation!r}")
        if problems:
            raise UserError("bad PPO config: " + "; ".join(problems))

    # --- Derived sizes ---------------------------------------------------------------------------
    @property
    def batch_size(self) -> int:
        """Agent-steps per training iteration (64 x 256 = 16,384 at the defaults)."""
        return self.num_envs * self.num_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    @property
    def num_iterations(self) -> int:
        """Training iterations of the run (each trains on exactly one rollout)."""
        return self.total_timesteps // self.batch_size

    @property
    def gradient_steps_per_iteration(self) -> int:
        return self.update_epochs * self.num_minibatches

    @property
    def num_chunks(self) -> int:
        """Host-loop chunks; the last may hold fewer iterations (`chunk_lengths`)."""
        return -(-self.num_iterations // self.iterations_per_chunk)

    def chunk_lengths(self) -> list[int]:
        """Iterations in each chunk, in order (all `iterations_per_chunk` but maybe the last)."""
        full, rest = divmod(self.num_iterations, self.iterations_per_chunk)
        return [self.iterations_per_chunk] * full + ([rest] if rest else [])

    # --- Conversions -------------------------------------------------------------------------------
    def replace(self, **changes: Any) -> PPOConfig:
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise UserError(f"unknown PPO config field(s): {', '.join(sorted(unknown))}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PPOConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise UserError(f"PPO config has unknown field(s): {', '.join(sorted(unknown))}")
        values = dict(data)
        if "mlp_hidden" in values:
            values["mlp_hidden"] = tuple(values["mlp_hidden"])
        return cls(**values)

    @classmethod
    def from_json(cls, text: str) -> PPOConfig:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise UserError(f"PPO config is not valid JSON: {exc}") from None
        if not isinstance(data, dict):
            raise UserError("PPO config JSON must be an object")
        return cls.from_dict(data)

    def env_params(self):
        """The `vsfl.game.env.EnvParams` of this config."""
        from vsfl.game.env import EnvParams

        return EnvParams(frame_skip=self.frame_skip, action_repeat=self.action_repeat,
                         time_limit_s=self.time_limit_s, reward_scale=self.reward_scale)
