"""Presets: the sizes of a training, evaluation or fine-tuning run, by name.

| preset  | meant for                          | PPO iteration                 | default budget |
|---------|------------------------------------|-------------------------------|----------------|
| `tiny`  | tests (seconds after compiling)    | 8 envs x 32 steps, 2 epochs   | 1,024 steps    |
| `cpu`   | this 2-core CPU (minutes)          | 32 envs x 128 steps, 4 epochs | 200,000 steps  |
| `paper` | Table C.1 at 30 M steps (a GPU)    | 64 envs x 256 steps, 30 epochs| 30,000,000     |

`paper` is `PPOConfig()` and every curriculum config at its thesis default (docs/curricula.md);
its zero-shot evaluation plays 20 stochastic episodes per level (the thesis' protocol) every 50
iterations (~0.8 M steps). `cpu` keeps every ratio that defines a method and shrinks the sizes
(see `docs/experiments.md` for the reasoning and the measured time): half the envs and steps
per iteration, 4 update epochs instead of 30, an SFL / V-SFL evaluation of 256 levels for two
full episodes each (76 decisions) instead of 1000 levels x 128 decisions, SFL's top K = 32 of
them with half of the 32 envs given a top-K level (the thesis' 32 of 64), a PLR buffer of 256,
and 10 evaluation episodes per level every 50 iterations (~205k steps per seed: an evaluation of
the default sets costs about as much as 4 iterations, so this keeps it under 10% of a run,
benchmarks/RESULTS.md). `tiny` is for tests only.

A preset never changes what a method *is*: replay probability, staleness, temperature, alpha,
rho and the re-evaluation interval I = 10 stay at their thesis values in `cpu` and `paper`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from vsfl.curriculum.config import PLRConfig, SFLConfig, VSFLConfig
from vsfl.curriculum.registry import CONFIG_TYPES
from vsfl.errors import UserError
from vsfl.ppo.config import PPOConfig


@dataclasses.dataclass(frozen=True)
class Preset:
    """Sizes of a run. `ppo` holds PPOConfig fields changed from Table C.1; `curriculum` maps a
    config type name (`PLRConfig`, ...) to its changed fields; `steps` is the default training
    budget (agent-steps of training per seed), `finetune_steps` the default fine-tuning budget;
    `eval_episodes` episodes per level and `eval_every` iterations between zero-shot evaluations
    during training (0: only before and after)."""

    name: str
    description: str
    ppo: dict[str, Any]
    curriculum: dict[str, dict[str, Any]]
    steps: int
    finetune_steps: int
    eval_episodes: int
    eval_every: int
    checkpoint_every_s: float = 30.0
    """Seconds between checkpoints (`run_loop`'s `checkpoint_every_s`; 0: after every chunk)."""

    def ppo_config(self, **changes: Any) -> PPOConfig:
        """Table C.1 with this preset's sizes, then `changes` (None values ignored)."""
        values = {**self.ppo, **{k: v for k, v in changes.items() if v is not None}}
        return PPOConfig().replace(**values)

    def curriculum_config(self, method: str):
        """The method's config (its CONFIG_TYPES dataclass) at this preset's sizes."""
        config_type = CONFIG_TYPES[method]
        changes: dict[str, Any] = {}
        for base in reversed(config_type.__mro__):  # ACCELConfig inherits PLRConfig's sizes
            changes.update(self.curriculum.get(base.__name__, {}))
        known = {f.name for f in dataclasses.fields(config_type)}
        return config_type(**{k: v for k, v in changes.items() if k in known})


PRESETS: dict[str, Preset] = {
    "tiny": Preset(
        name="tiny",
        description="for tests: a few tiny iterations",
        ppo=dict(num_envs=8, num_steps=32, num_minibatches=2, update_epochs=2, iterations_per_chunk=2,
                 success_num_steps=38, success_batch_size=64),
        curriculum={
            PLRConfig.__name__: dict(buffer_size=32),
            SFLConfig.__name__: dict(update_interval=2, num_candidates=16, buffer_size=4, num_buffer_envs=4),
            VSFLConfig.__name__: dict(update_interval=2, subsample_size=16),
        },
        steps=8 * 32 * 4,
        finetune_steps=8 * 32 * 4,
        eval_episodes=2,
        eval_every=2,
        checkpoint_every_s=0.0,  # tests of resumes and damaged checkpoints need one per chunk
    ),
    "cpu": Preset(
        name="cpu",
        description="sized for minutes on a 2-core CPU",
        ppo=dict(num_envs=32, num_steps=128, num_minibatches=4, update_epochs=4, iterations_per_chunk=5,
                 success_num_steps=76, success_batch_size=256),
        curriculum={
            PLRConfig.__name__: dict(buffer_size=256),
            SFLConfig.__name__: dict(num_candidates=256, buffer_size=32, num_buffer_envs=16),
            VSFLConfig.__name__: dict(subsample_size=256),
        },
        steps=200_000,
        finetune_steps=100_000,
        eval_episodes=10,
        eval_every=50,
    ),
    "paper": Preset(
        name="paper",
        description="Table C.1 at 30 M steps (for a GPU)",
        ppo={},
        curriculum={},
        steps=30_000_000,
        finetune_steps=1_500_000,
        eval_episodes=20,
        eval_every=50,
    ),
}
"""Every preset by name."""

DEFAULT_PRESET = "cpu"


def with_options(config, options: list[str] | None):
    """`config` (a curriculum config dataclass) with `KEY=VALUE` options applied, each value
    read as the field's type (int, float, bool, str). Raises `UserError` for a malformed option,
    an unknown field (naming the known ones) or a value of the wrong type or range."""
    if not options:
        return config
    fields = {f.name: f for f in dataclasses.fields(config)}
    changes: dict[str, Any] = {}
    for option in options:
        key, sep, text = option.partition("=")
        key = key.strip()
        if not sep or not key:
            raise UserError(f"--curriculum {option!r}: expected KEY=VALUE (e.g. alpha=0.1)")
        if key not in fields:
            raise UserError(f"--curriculum {key}: not a field of {type(config).__name__}; known: {', '.join(fields)}")
        current = getattr(config, key)
        try:
            if isinstance(current, bool):
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(text)
                value: Any = text.lower() in ("true", "1")
            elif isinstance(current, int):
                value = int(text)
            elif isinstance(current, float):
                value = float(text)
            else:
                value = text
        except ValueError:
            raise UserError(f"--curriculum {key}={text}: expected a {type(current).__name__}") from None
        changes[key] = value
    try:
        return dataclasses.replace(config, **changes)
    except (ValueError, TypeError) as exc:
        raise UserError(f"--curriculum: {exc}") from None


def get_preset(name: str) -> Preset:
    """The preset `name`; a `UserError` naming the known ones otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise UserError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}") from None


def budget_config(config: PPOConfig, steps: int) -> PPOConfig:
    """`config` with a training budget of `steps` agent-steps per seed: total_timesteps rounded
    down to whole iterations (at least one). Raises `UserError` for steps < 1."""
    if steps < 1:
        raise UserError(f"--steps must be a positive number of agent-steps, got {steps}")
    iterations = max(1, steps // config.batch_size)
    return config.replace(total_timesteps=iterations * config.batch_size)


__all__ = ["DEFAULT_PRESET", "PRESETS", "Preset", "budget_config", "get_preset", "with_options"]
