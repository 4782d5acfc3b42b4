"""Fine-tuning (thesis §5.3): PPO on given levels, starting from a trained run's parameters or
from scratch, all parameters trainable.

* multi-task (`mode="multi"`, Figure 5.7): every episode on a level drawn uniformly from all
  the given sets together (e.g. procedural-shift + procedural-rotate, 1.5 M steps in the paper
  preset); one lane per seed of the source run;
* single-task (`mode="single"`, Figure 5.6): each level alone; one lane per (seed, level), all
  vmapped in one program, each lane always resetting to its own level;
* critic swap (Figure 5.8): `critic_from` replaces the critic parameters of each source seed by
  those of the same seed of another run (lane i gets seed i's critic; a one-seed run's critic
  goes to every lane) before fine-tuning starts.

The source checkpoint gives the network shape; everything else (envs, steps, epochs, learning
rate and its annealing over the fine-tuning budget) comes from the preset. The optimiser starts
fresh and the step counters at 0. The run folder holds run.json (kind "finetune"), levels.json
(the levels fine-tuned on), metrics.jsonl, eval.jsonl (success on the fine-tuning levels, each
lane on its own level in single-task mode) and checkpoints/, as a training run does.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp

from vsfl import __version__
from vsfl.checks import LEARNING_RATE, check_number
from vsfl.curriculum.common import make_pool_source
from vsfl.curriculum.fixed import make_lane_level_curriculum
from vsfl.errors import UserError
from vsfl.experiments import evaluate as ev
from vsfl.experiments import headroom
from vsfl.experiments.loop import Program
from vsfl.experiments.presets import budget_config, get_preset
from vsfl.experiments.runs import EvalHook, load_spec, start_or_resume
from vsfl.experiments.testsets import LevelSet, load_level_set, merge_sets, read_levels
from vsfl.ppo import checkpoint
from vsfl.ppo.config import PPOConfig
from vsfl.ppo.networks import Networks, make_networks
from vsfl.ppo.train import make_train, seed_keys

LEVELS_FILE = "levels.json"
SCRATCH = "scratch"
NETWORK_FIELDS = ("object_hidden", "object_embed", "action_hidden", "action_embed", "mlp_hidden", "activation")
"""PPOConfig fields that fix the parameters' shapes: taken from the source checkpoint."""
MODES = ("multi", "single")


@dataclasses.dataclass
class FinetuneSpec:
    """Everything that defines a fine-tuning run (what run.json records)."""

    source: str
    source_method: str | None
    source_iteration: int | None
    critic_from: str | None
    critic_method: str | None
    mode: str
    level_specs: list[str]
    preset: str
    seeds: list[int]
    ppo: PPOConfig
    eval_episodes: int
    eval_every: int

    def to_json(self) -> dict:
        return {"kind": "finetune", "source": self.source, "source_method": self.source_method,
                "source_iteration": self.source_iteration, "critic_from": self.critic_from,
                "critic_method": self.critic_method, "mode": self.mode, "levels": self.level_specs,
                "preset": self.preset, "seeds": self.seeds, "ppo": self.ppo.to_dict(), "steps": self.ppo.total_timesteps,
                "eval": {"episodes": self.eval_episodes, "every": self.eval_every}, "vsfl_version": __version__}


def parse_level_specs(levels: str) -> list[str]:
    """"SUITE[,SUITE]" or a path -> the list of level specs."""
    if Path(levels).exists():
        return [levels]
    specs = [s.strip() for s in levels.split(",") if s.strip()]
    if not specs:
        raise UserError("--levels is empty: give SUITE[,SUITE] or a folder or pool file")
    return specs


def load_finetune_levels(specs: list[str]) -> LevelSet:
    """The fine-tuning levels: one set, or the union of several (level names "<set>/<name>")."""
    sets = [load_level_set(spec) for spec in specs]
    return sets[0] if len(sets) == 1 else merge_sets(sets, "+".join(s.name for s in sets))


def _source_params(source: str):
    """(config, params with a lane axis, run info, iteration) of a checkpoint."""
    config, _, params, info = checkpoint.load_policy(source)
    _, iteration = checkpoint.locate(source)
    return config, ev.lane_params(params, info), info, iteration


def resolve_spec(source: str | None, levels: str | None, steps: int | None, preset: str = "cpu",
                 mode: str = "multi", critic_from: str | None = None, seeds: int | None = None,
                 lr: float | None = None, eval_every: int | None = None,
                 eval_episodes: int | None = None) -> tuple[FinetuneSpec, LevelSet]:
    """A `FinetuneSpec` and its levels from command-line values. Raises `UserError` for a
    missing source or levels, a checkpoint that does not exist, an unknown mode or preset, or a
    critic run whose seeds do not pair with the source's."""
    if source is None:
        raise UserError(f"--from is required: a run folder, a checkpoint or '{SCRATCH}'")
    if levels is None:
        raise UserError("--levels is required: SUITE[,SUITE] or a folder or pool file")
    if mode not in MODES:
        raise UserError(f"unknown --mode {mode!r}; known: {', '.join(MODES)}")
    chosen = get_preset(preset)
    check_number("--lr", lr, **LEARNING_RATE)
    config = chosen.ppo_config(learning_rate=lr)
    source_method = source_iteration = None
    if source == SCRATCH:
        seed_list = list(range(1 if seeds is None else seeds))
        if not seed_list:
            raise UserError(f"--seeds must be at least 1, got {seeds}")
    else:
        if seeds is not None:
            raise UserError("--seeds is only for --from scratch (a checkpoint brings its own seeds)")
        source_config, source_params, info, source_iteration = _source_params(source)
        config = config.replace(**{f: getattr(source_config, f) for f in NETWORK_FIELDS})
        source_method = info.get("method")
        labels = ev.lane_labels(info, int(jax.tree.leaves(source_params)[0].shape[0]))
        seed_list = [int(label.get("seed", i)) for i, label in enumerate(labels)]
        if len(set(seed_list)) != len(seed_list):
            raise UserError(f"--from {source}: its lanes are not one per seed ({labels[:3]}...); give a training run")
    critic_method = None
    if critic_from is not None:
        critic_config, critic_params, critic_info, _ = _source_params(critic_from)
        if any(getattr(critic_config, f) != getattr(config, f) for f in NETWORK_FIELDS):
            raise UserError(f"--critic-from {critic_from}: its networks have another shape than the source's")
        critic_lanes = int(jax.tree.leaves(critic_params)[0].shape[0])
        if critic_lanes not in (1, len(seed_list)):
            raise UserError(f"--critic-from {critic_from} has {critic_lanes} seeds; the source has {len(seed_list)}")
        critic_method = critic_info.get("method")
    config = budget_config(config, chosen.finetune_steps if steps is None else steps)
    every = chosen.eval_every if eval_every is None else eval_every
    episodes = chosen.eval_episodes if eval_episodes is None else eval_episodes
    if every < 0 or episodes < 1:
        raise UserError("--eval-every must be >= 0 and --eval-episodes >= 1")
    specs = parse_level_specs(levels)
    level_set = load_finetune_levels(specs)
    spec = FinetuneSpec(source=source, source_method=source_method, source_iteration=source_iteration,
                        critic_from=critic_from, critic_method=critic_method, mode=mode, level_specs=specs,
                        preset=preset, seeds=seed_list, ppo=config, eval_episodes=episodes, eval_every=every)
    return spec, level_set


def lanes_of(spec: FinetuneSpec, levels: LevelSet) -> list[dict]:
    """One label per lane: {"seed"} (multi) or {"seed", "level"} (single, seed-major)."""
    if spec.mode == "multi":
        return [{"seed": s} for s in spec.seeds]
    return [{"seed": s, "level": name} for s in spec.seeds for name in levels.names]


def initial_params(spec: FinetuneSpec, networks: Networks | None = None):
    """The starting parameters [seeds] (source or fresh, from `networks`, default
    `make_networks(spec.ppo)`) with the critic swapped in if asked."""
    if spec.source == SCRATCH:
        networks = make_networks(spec.ppo) if networks is None else networks
        params = jax.jit(jax.vmap(networks.init))(seed_keys(spec.seeds))
    else:
        _, params, _, _ = _source_params(spec.source)
    params = jax.tree.map(jnp.asarray, params)
    if spec.critic_from is not None:
        _, critic_params, _, _ = _source_params(spec.critic_from)
        critic = jax.tree.map(jnp.asarray, critic_params["critic"])
        lanes = len(spec.seeds)
        critic = jax.tree.map(lambda x: jnp.broadcast_to(x, (lanes,) + x.shape[1:]), critic)
        params = {**params, "critic": critic}
    return params


def _lane_levels(spec: FinetuneSpec, levels: LevelSet):
    """The level of every single-task lane (seed-major: lane (i, j) = seed i on level j)."""
    return jax.tree.map(lambda x: jnp.tile(x, (len(spec.seeds),) + (1,) * (x.ndim - 1)), levels.arrays)


def make_program(spec: FinetuneSpec, levels: LevelSet) -> Program:
    """The loop program of a fine-tuning run (see the module docstring): `make_train` on fresh
    levels of the set for every episode (multi-task), or with each lane's own level as its
    curriculum state (single-task, `make_lane_level_curriculum`), started from
    `initial_params` with a fresh optimiser."""
    if spec.mode == "single":
        train = make_train(spec.ppo, make_lane_level_curriculum())
    else:
        train = make_train(spec.ppo, level_source=make_pool_source(levels.arrays))
    lanes = lanes_of(spec, levels)

    def initial_state():
        params = initial_params(spec, train.networks)
        if spec.mode == "single":
            n = levels.size
            params = jax.tree.map(lambda x: jnp.repeat(x, n, axis=0), params)
            lane_level = _lane_levels(spec, levels)
            seeds = [lane["seed"] * 1_000_003 + j for lane, j in zip(lanes, list(range(n)) * len(spec.seeds))]
        else:
            lane_level = None
            seeds = [lane["seed"] for lane in lanes]
        keys = jax.vmap(lambda k: jax.random.fold_in(k, 7))(seed_keys(seeds))
        return train.start_lanes(params, keys, lane_level)

    return Program.from_train(train, lanes, initial_state)


class FinetuneEvalHook(EvalHook):
    """Success on the fine-tuning levels (`EvalHook`'s schedule): multi-task on every level (per
    source set too, when several), single-task each lane on its own level."""

    def __init__(self, run_dir: Path, spec: FinetuneSpec, levels: LevelSet, lanes: list[dict], networks: Networks,
                 console=None):
        env_params = spec.ppo.env_params()
        if spec.mode == "single":
            evaluator = ev.Evaluator(networks, env_params, episodes=spec.eval_episodes,
                                     lane_levels=_lane_levels(spec, levels), lane_set_name="level")
        else:
            evaluator = ev.Evaluator(networks, env_params, [levels], episodes=spec.eval_episodes)
        super().__init__(run_dir, evaluator, lanes, spec.eval_every, console)
        self.mode, self.set_of = spec.mode, _set_of_levels(levels, spec.level_specs)
        found = headroom.for_set(levels)
        self.headroom = None if found is None else found.summary()

    def success(self, params, key: jax.Array) -> dict:
        success = self.evaluator(params, key)
        if self.mode == "single":
            return {"finetune": success["level"]}
        (_name, rates), = success.items()
        split = {part: rates[:, [i for i, s in enumerate(self.set_of) if s == part]]
                 for part in dict.fromkeys(self.set_of)}
        return {"finetune": rates, **(split if len(split) > 1 else {})}

    def summary(self, iteration: int, success: dict, progress: dict[str, list[int]]) -> str:
        rates = success["finetune"].mean(axis=1)
        steps = sum(progress["train_steps"]) // max(len(self.lanes), 1)
        return (f"eval @ iteration {iteration} ({steps:,} train steps/lane): fine-tuning levels "
                f"{100 * rates.mean():.1f}% (lanes {' '.join(f'{100 * r:.0f}%' for r in rates)}; "
                f"{headroom.describe(self.headroom)})")


def _set_of_levels(levels: LevelSet, specs: list[str]) -> list[str]:
    """The source set of each level of a merged set ("<set>/<name>" names), or one set."""
    if len(specs) == 1:
        return [levels.name] * levels.size
    return [name.split("/", 1)[0] for name in levels.names]


def finetune(spec: FinetuneSpec, levels: LevelSet, run_dir: str | Path, *, resume: bool = False,
             progress: bool = True, stop_after_chunks: int | None = None, console=None,
             tensorboard: bool = False):
    """Run or resume the fine-tuning run `spec` in `run_dir`. Returns (state, finished)."""
    program = make_program(spec, levels)
    hook = FinetuneEvalHook(Path(run_dir), spec, levels, program.lanes, program.networks, console)
    info = spec.to_json()
    info["level_set"] = {"name": levels.name, "size": levels.size, "hash": levels.content_hash(),
                         "left_out": levels.notes}
    run_info = {"kind": "finetune", "method": spec.source_method, "seeds": spec.seeds, "mode": spec.mode,
                "critic_method": spec.critic_method}
    return start_or_resume(run_dir, program, hook, record=info, run_info=run_info, resume=resume,
                           level_files={LEVELS_FILE: levels}, label="finetune", notes=levels.notes,
                           progress=progress, stop_after_chunks=stop_after_chunks, console=console,
                           tensorboard=tensorboard,
                           checkpoint_every_s=get_preset(spec.preset).checkpoint_every_s)


def load_run(run_dir: str | Path) -> tuple[FinetuneSpec, LevelSet]:
    """The spec and levels of an existing fine-tuning run (for --resume)."""
    spec = load_spec(run_dir, "finetune", "fine-tuning run", _spec_of)
    return spec, read_levels(Path(run_dir) / LEVELS_FILE)


def _spec_of(data: dict) -> FinetuneSpec:
    return FinetuneSpec(source=data["source"], source_method=data["source_method"],
                        source_iteration=data["source_iteration"], critic_from=data["critic_from"],
                        critic_method=data["critic_method"], mode=data["mode"], level_specs=data["levels"],
                        preset=data["preset"], seeds=data["seeds"], ppo=PPOConfig.from_dict(data["ppo"]),
                        eval_episodes=data["eval"]["episodes"], eval_every=data["eval"]["every"])
