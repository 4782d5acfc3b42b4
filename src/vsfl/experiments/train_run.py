"""`vsfl train`: one curriculum method, several seeds vmapped, until the training-step budget is
spent, with zero-shot evaluation every K iterations.

A run folder holds

* `run.json`: what the run is: kind "train", method, preset, seeds, the resolved PPO and
  curriculum configs, the training pool (path, content hash, size, levels left out), the
  evaluation settings and test sets (sizes and content hashes, by which the figures find each
  set's headroom, `vsfl.experiments.headroom`), the vsfl version;
* `pool.json` (V- methods): a snapshot of the pool levels used (the pool file may grow; a
  resume reads the snapshot);
* `metrics.jsonl`: one line per iteration and seed (`losses/`, `charts/`, `curriculum/`;
  "iteration" counts all iterations, `charts/train_steps` the training agent-steps and
  `charts/score_steps` the steps spent only on scoring levels, apart);
* `eval.jsonl`: zero-shot evaluations, one line per evaluation and seed (`eval/<set>/success`,
  `eval/<set>/levels`, with the seed's train and score steps);
* `buffer.jsonl`, `buffer_levels.jsonl` (methods with a level buffer): what the curriculum's
  buffer held at each evaluation, per seed (`vsfl.experiments.buffer_log`);
* `checkpoints/<iteration>/` (`vsfl.ppo.checkpoint`, the two latest);
* online V-SFL (`--online`): run.json's "online" settings, `online/` (the generator worker's
  files) and `online_pool.jsonl` (the levels added to the pool; `vsfl.experiments.online_files`).

`--steps N` is N training agent-steps per seed for every method (`PPOConfig.total_timesteps`,
rounded down to whole iterations): PLR⊥ / ACCEL run about twice as many iterations as DR to
spend it, since their new-level iterations only score.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

from vsfl import __version__
from vsfl.checks import LEARNING_RATE, check_number
from vsfl.curriculum.registry import METHODS, POOL_METHODS, make_curriculum
from vsfl.errors import UserError
from vsfl.experiments import evaluate as ev
from vsfl.experiments import headroom
from vsfl.experiments.buffer_log import NO_BUFFER_METHODS, BufferLog
from vsfl.experiments.loop import RUN_FILE, Program, check_run_folder, read_run_file
from vsfl.experiments.online_files import ADDED_FILE, WORKER_LOG, OnlineSettings
from vsfl.experiments.presets import budget_config, get_preset, with_options
from vsfl.experiments.runs import EvalHook, RunParts, load_spec, start_or_resume_all
from vsfl.experiments.testsets import (
    LevelSet,
    default_pool_path,
    evaluation_sets,
    load_level_set,
    read_levels,
)
from vsfl.generators.vlm.redact import redact_url
from vsfl.ppo import checkpoint
from vsfl.ppo.config import PPOConfig
from vsfl.ppo.train import TrainState, make_train, seed_keys

POOL_SNAPSHOT = "pool.json"


@dataclasses.dataclass
class TrainSpec:
    """Everything that defines a training run (what run.json records)."""

    method: str
    preset: str
    seeds: list[int]
    ppo: PPOConfig
    curriculum: Any
    pool: dict | None
    eval_suites: list[str] | None
    eval_levels: list[str]
    eval_episodes: int
    eval_every: int
    eval_greedy: bool = False
    lane_mode: str = "vmap"
    online: dict | None = None
    """Online re-grounding's settings (`online_files.OnlineSettings.to_json`), None for a static pool."""

    def to_json(self) -> dict:
        extra = {} if self.online is None else {"online": self.online}
        return {**extra, "kind": "train", "method": self.method, "preset": self.preset, "seeds": self.seeds,
                "ppo": self.ppo.to_dict(), "curriculum": {"type": type(self.curriculum).__name__,
                                                          **dataclasses.asdict(self.curriculum)},
                "pool": self.pool, "steps": self.ppo.total_timesteps, "lane_mode": self.lane_mode,
                "eval": {"suites": self.eval_suites, "levels": self.eval_levels, "episodes": self.eval_episodes,
                         "every": self.eval_every, "greedy": self.eval_greedy},
                "vsfl_version": __version__}


def resolve_spec(method: str | None, preset: str = "cpu", steps: int | None = None, seeds: int = 1,
                 pool: str | None = None, lr: float | None = None, eval_every: int | None = None,
                 eval_suites: list[str] | None = None, eval_levels: list[str] | None = None,
                 eval_episodes: int | None = None, eval_greedy: bool = False,
                 lane_mode: str = "vmap", curriculum: list[str] | None = None,
                 online: dict | None = None) -> tuple[TrainSpec, LevelSet | None]:
    """A `TrainSpec` from command-line values, and the training pool (V- methods); `curriculum`:
    KEY=VALUE changes to the method's config at the preset (`presets.with_options`); `online`:
    online re-grounding (v-sfl only), `online_settings`' arguments. Raises `UserError` for an
    unknown method or preset, a pool given to a non-V method, a missing or empty pool, bad
    sizes or online settings."""
    if method is None:
        raise UserError(f"--method is required: one of {', '.join(METHODS)}")
    if method not in METHODS:
        raise UserError(f"unknown method {method!r}; known: {', '.join(METHODS)}")
    chosen = get_preset(preset)
    if seeds < 1:
        raise UserError(f"--seeds must be at least 1, got {seeds}")
    check_number("--lr", lr, **LEARNING_RATE)
    config = budget_config(chosen.ppo_config(learning_rate=lr), chosen.steps if steps is None else steps)
    every = chosen.eval_every if eval_every is None else eval_every
    if every < 0:
        raise UserError(f"--eval-every must be >= 0 iterations, got {every}")
    episodes = chosen.eval_episodes if eval_episodes is None else eval_episodes
    if episodes < 1:
        raise UserError(f"--eval-episodes must be at least 1, got {episodes}")
    if lane_mode not in ("vmap", "map"):
        raise UserError(f"unknown --lanes {lane_mode!r}; known: vmap, map")
    pool_set, pool_info = None, None
    if method in POOL_METHODS:
        pool_set = load_level_set(str(default_pool_path()) if pool is None else pool)
        pool_info = {"path": str(default_pool_path() if pool is None else pool), "hash": pool_set.content_hash(),
                     "size": pool_set.size, "left_out": pool_set.notes}
    elif pool is not None:
        raise UserError(f"--pool is for the pool methods ({', '.join(POOL_METHODS)}), not {method}")
    online_record = None
    if online is not None:
        if method != "v-sfl":
            raise UserError(f"--online re-grounds the pool of v-sfl, not {method}")
        online_record = online_settings(pool_size=pool_set.arrays.ball.shape[0], **online).to_json()
    spec = TrainSpec(method=method, preset=preset, seeds=list(range(seeds)), ppo=config,
                     curriculum=with_options(chosen.curriculum_config(method), curriculum), pool=pool_info,
                     eval_suites=eval_suites,
                     eval_levels=list(eval_levels or []), eval_episodes=episodes, eval_every=every,
                     eval_greedy=eval_greedy, lane_mode=lane_mode, online=online_record)
    return spec, pool_set


ONLINE_EXTRA_CAPACITY = 1000
"""Levels an online pool can take beyond its initial ones unless `capacity` is set."""


def online_settings(pool_size: int, base_url: str | None = None, model: str | None = None,
                    api_key_env: str | None = "OPENAI_API_KEY", settings: list[str] | None = None) -> OnlineSettings:
    """The `OnlineSettings` of `vsfl train --online`: the model (`base_url` None: the embedded
    one, which takes no `model`), and KEY=VALUE changes of its fields (`--online-setting`,
    e.g. examples=3, rollouts=200, band=0.05,0.9, capacity=2000)."""
    if base_url is None and model is not None:
        raise UserError("--model needs --base-url; without it the embedded model generates")
    if base_url is not None and not model:
        raise UserError("--model is required with --base-url (the model name the server knows)")
    defaults = OnlineSettings.for_model(None if base_url is None else redact_url(base_url), model,
                                        capacity=pool_size + ONLINE_EXTRA_CAPACITY, api_key_env=api_key_env)
    fields = {f.name: f for f in dataclasses.fields(OnlineSettings)}
    changes: dict[str, Any] = {}
    for option in settings or []:
        key, sep, text = (part.strip() for part in option.partition("="))
        if not sep or key not in fields or key in ("base_url", "model", "api_key_env"):
            tunable = [k for k in fields if k not in ("base_url", "model", "api_key_env")]
            raise UserError(f"--online-setting {option!r}: expected KEY=VALUE with KEY one of {', '.join(tunable)}")
        current = getattr(defaults, key)
        try:
            if isinstance(current, tuple):
                value: Any = tuple(type(current[0])(v) for v in text.split(","))
                if len(value) != 2:
                    raise ValueError(text)
            elif current is None:
                value = None if text.lower() == "none" else int(text)
            else:
                value = type(current)(text)
        except ValueError:
            raise UserError(f"--online-setting {key}={text}: not a valid value") from None
        changes[key] = value
    result = dataclasses.replace(defaults, **changes)
    if result.capacity < pool_size:
        raise UserError(f"--online-setting capacity={result.capacity}: less than the pool's {pool_size} levels")
    from vsfl.generators.vlm.prompts import get_variant

    if not get_variant(result.variant).learnable_examples:
        raise UserError(f"--online-setting variant={result.variant}: not an online prompt variant (online, online-think)")
    return result


def spec_from_json(data: dict) -> TrainSpec:
    """The `TrainSpec` recorded in a run.json."""
    from vsfl.curriculum.registry import CONFIG_TYPES

    curriculum = dict(data["curriculum"])
    curriculum.pop("type", None)
    e = data["eval"]
    return TrainSpec(method=data["method"], preset=data["preset"], seeds=list(data["seeds"]),
                     ppo=PPOConfig.from_dict(data["ppo"]), curriculum=CONFIG_TYPES[data["method"]](**curriculum),
                     pool=data["pool"], eval_suites=e["suites"], eval_levels=e["levels"], eval_episodes=e["episodes"],
                     eval_every=e["every"], eval_greedy=e.get("greedy", False),
                     lane_mode=data.get("lane_mode", "vmap"), online=data.get("online"))


def make_program(spec: TrainSpec, pool: LevelSet | None) -> Program:
    """The loop program of a training run: `make_train` driven by the method's curriculum, one
    lane per seed."""
    capacity = None if spec.online is None else OnlineSettings.from_json(spec.online).capacity
    curriculum = make_curriculum(spec.method, spec.curriculum, pool=None if pool is None else pool.arrays,
                                 pool_capacity=capacity)
    train = make_train(spec.ppo, curriculum)
    return Program.from_train(train, [{"seed": s} for s in spec.seeds], lambda: train.init_lanes(seed_keys(spec.seeds)),
                              lane_mode=spec.lane_mode)


class ZeroShotEvalHook(EvalHook):
    """Zero-shot evaluation of every lane on the test sets (`EvalHook`'s schedule); the summary
    gives each set's success next to its random-policy success and solvable share
    (`vsfl.experiments.headroom`)."""

    def __init__(self, run_dir: Path, networks, env_params, sets: list[LevelSet], lanes: list[dict], episodes: int,
                 every: int, greedy: bool = False, console=None, seed: int = 0, evaluator: ev.Evaluator | None = None,
                 buffer_log: BufferLog | None = None):
        if evaluator is None:
            evaluator = ev.Evaluator(networks, env_params, sets, episodes=episodes, greedy=greedy)
        super().__init__(run_dir, evaluator, lanes, every, console, seed, buffer_log)
        self.headroom, self.headroom_notes = headroom.summaries(sets)

    def summary(self, iteration: int, success: dict, progress: dict[str, list[int]]) -> str:
        parts = [f"{name} {100 * s['mean']:.1f}% ({headroom.describe(self.headroom.get(name))})"
                 for name, s in ev.summarise(success).items()]
        steps = sum(progress["train_steps"]) // max(len(self.lanes), 1)
        return f"eval @ iteration {iteration} ({steps:,} train steps/seed): " + ", ".join(parts)


def train(spec: TrainSpec, pool: LevelSet | None, run_dir: str | Path, *, resume: bool = False,
          progress: bool = True, stop_after_chunks: int | None = None, console=None,
          tensorboard: bool = False, restart: bool = False) -> tuple[TrainState, bool]:
    """Run or resume the training run `spec` in `run_dir` (see the module docstring). Returns
    the final state (lane axis) and whether the budget is spent. `restart`: start afresh in a
    folder that holds the same run's files but no checkpoint yet (killed before its first
    one). With no suite and no level set to evaluate on (`eval_suites == []`, no
    `eval_levels`) the run does no zero-shot evaluation."""
    return train_all([RunRequest(spec, pool, Path(run_dir), resume, restart)], progress=progress,
                     stop_after_chunks=stop_after_chunks, console=console, tensorboard=tensorboard)[0]


@dataclasses.dataclass
class RunRequest:
    """One run of `train_all`: its spec, pool, folder and whether it resumes or restarts."""

    spec: TrainSpec
    pool: LevelSet | None
    run_dir: Path
    resume: bool = False
    restart: bool = False
    online_base_url: str | None = dataclasses.field(default=None, repr=False)
    """Online runs: the model server's URL as given (it may hold credentials; run.json keeps its
    redacted form), None for the embedded model."""


def train_all(runs: list[RunRequest], *, progress: bool = True, stop_after_chunks: int | None = None, console=None,
              tensorboard: bool = False) -> list[tuple[TrainState, bool]]:
    """Several training runs (`train` of each), their chunks in one jitted program
    (`vsfl.experiments.grid`); runs with the same PPO config and evaluation settings share
    one zero-shot evaluator (compiled once). The checkpoint cadence is the shortest of their
    presets'. Returns (final state, finished) per run, in order."""
    parts, evaluators = [], {}
    for run in runs:
        s = run.spec
        key = json.dumps([s.ppo.to_dict(), s.eval_suites, s.eval_levels, s.eval_episodes, s.eval_greedy])
        part = run_parts(s, run.pool, run.run_dir, resume=run.resume, console=console, restart=run.restart,
                         evaluator=evaluators.get(key), online_base_url=run.online_base_url)
        if part.hook is not None:
            evaluators.setdefault(key, part.hook.evaluator)
        parts.append(part)
    every = min(get_preset(run.spec.preset).checkpoint_every_s for run in runs)
    return start_or_resume_all(parts, progress=progress, stop_after_chunks=stop_after_chunks, console=console,
                               tensorboard=tensorboard, checkpoint_every_s=every)


def run_parts(spec: TrainSpec, pool: LevelSet | None, run_dir: str | Path, *, resume: bool = False, console=None,
              restart: bool = False, evaluator: ev.Evaluator | None = None,
              online_base_url: str | None = None) -> RunParts:
    """The training run `spec` in `run_dir` as `runs.start_or_resume_all` runs it: its program,
    evaluation hook, run.json record, checkpoint info, pool snapshot and notes. `evaluator`: the
    zero-shot evaluator to share (a grid's runs evaluate on the same sets with the same
    networks; None: a new one)."""
    check_run_folder(Path(run_dir))  # before the test sets load
    no_evaluation = spec.eval_suites == [] and not spec.eval_levels
    sets, notes = ([], []) if no_evaluation else evaluation_sets(spec.eval_suites, spec.eval_levels)
    info = spec.to_json()
    info["eval"]["sets"] = {s.name: s.size for s in sets}
    info["eval"]["hashes"] = {s.name: s.content_hash() for s in sets}
    info["eval"]["notes"] = notes
    program = make_program(spec, pool)
    hook = None if no_evaluation else ZeroShotEvalHook(run_dir, program.networks, spec.ppo.env_params(), sets,
                                                       program.lanes, spec.eval_episodes, spec.eval_every,
                                                       spec.eval_greedy, console, evaluator=evaluator,
                                                       buffer_log=buffer_log_of(spec, run_dir, program.lanes))
    notes = notes + (pool.notes if pool is not None else []) + ([] if hook is None else hook.headroom_notes)
    if no_evaluation:
        notes.append("--eval-suites none and no --eval-levels: no zero-shot evaluation during this run")
    online = None
    if spec.online is not None:
        from vsfl.experiments.loop import console_note
        from vsfl.experiments.online import OnlinePool

        online = OnlinePool(run_dir, OnlineSettings.from_json(spec.online), pool.levels, spec.curriculum.alpha,
                            online_base_url, note=console_note(console))
        notes.append(f"online re-grounding: a generator worker ({spec.online['base_url'] or 'the embedded model'}) "
                     f"adds levels to the pool (up to {spec.online['capacity']}); its log: {Path(run_dir) / WORKER_LOG}")
    return RunParts(run_dir=Path(run_dir), program=program, hook=hook, record=info, run_info=_run_info(spec),
                    resume=resume, level_files=None if pool is None else {POOL_SNAPSHOT: pool}, notes=notes,
                    restart=restart, between_chunks=None if online is None else online.between_chunks,
                    companion=None if online is None else online.companion,
                    extra_logs=() if online is None else (ADDED_FILE,))


def buffer_log_of(spec: TrainSpec, run_dir: str | Path, lanes: list[dict]) -> BufferLog | None:
    """The record of the curriculum's buffer for `spec` (None for DR and V-Uniform, which keep none)."""
    if spec.method in NO_BUFFER_METHODS:
        return None
    return BufferLog(run_dir, lanes, getattr(spec.curriculum, "score_function", "score"))


def _run_info(spec: TrainSpec) -> dict:
    return {"kind": "train", "method": spec.method, "preset": spec.preset, "seeds": spec.seeds,
            "num_seeds": len(spec.seeds), "pool": spec.pool}


def load_run(run_dir: str | Path) -> tuple[TrainSpec, LevelSet | None]:
    """The spec and pool of an existing training run (for --resume). Raises `UserError` when the
    folder holds no run."""
    spec = load_spec(run_dir, "train", "training run", spec_from_json)
    pool = read_levels(Path(run_dir) / POOL_SNAPSHOT) if spec.pool is not None else None
    return spec, pool


COMPARED = ("method", "preset", "seeds", "ppo", "curriculum", "pool", "lane_mode", "eval", "online")
"""The run.json fields that must match for a rerun of `vsfl train` to continue a run."""


def _comparable(data: dict) -> dict:
    data = json.loads(json.dumps({k: data.get(k) for k in COMPARED}))
    if isinstance(data.get("pool"), dict):
        data["pool"] = {k: data["pool"].get(k) for k in ("path", "hash", "size")}
    if isinstance(data.get("eval"), dict):
        data["eval"] = {k: data["eval"].get(k) for k in ("suites", "levels", "episodes", "every", "greedy")}
    return data


def differences(run_dir: str | Path, spec: TrainSpec) -> list[str]:
    """How the training run stored in `run_dir` (its run.json) differs from `spec`: one
    "field: stored -> given" entry per differing setting (empty: the same run)."""
    stored = _comparable(json.loads((Path(run_dir) / RUN_FILE).read_text()))
    given = _comparable(spec.to_json())
    found = []
    for key in COMPARED:
        a, b = stored.get(key), given.get(key)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            found.extend(f"{key}.{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b))
                         if a.get(k) != b.get(k))
        else:
            found.append(f"{key}: {a!r} -> {b!r}")
    return found


def _say(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


class OtherRun(UserError):
    """The run folder `run_dir` holds a training run other than the one asked for; `changes`
    lists how it differs ("field: stored -> given", `differences`)."""

    def __init__(self, run_dir: str | Path, changes: list[str]):
        self.run_dir, self.changes = Path(run_dir), list(changes)
        shown = "; ".join(self.changes[:3]) + ("; ..." if len(self.changes) > 3 else "")
        super().__init__(f"{run_dir} holds another run ({shown})")


def continuation(run_dir: str | Path, spec: TrainSpec, note=None) -> str:
    """How the training run `spec` goes on in `run_dir` (what the same `vsfl train` command
    run again, and a `vsfl sweep` task, do):

    * "fresh": no run.json there (a new or empty folder: `train` starts the run);
    * "resume": run.json records this run and a checkpoint's save finished (`train` with
      `resume=True` continues from the newest intact one; a finished run returns at once);
    * "restart": run.json records this run but no checkpoint's save finished (killed before
      its first checkpoint, or during it): `train` with `restart=True` starts it again. A
      checkpoint cut by the kill (orbax committed, no manifest) is first moved to
      checkpoints-damaged/, with one line to `note`.

    Raises `OtherRun` when run.json records another run, `UserError` when it is not a training
    run's record. Reads run.json only (not the pool snapshot, which a kill may have cut off)."""
    run_dir = Path(run_dir)
    path = run_dir / RUN_FILE
    if not path.is_file():
        return "fresh"
    kind = read_run_file(path).get("kind")
    if kind != "train":
        raise UserError(f"{run_dir} is a {kind} run, not a training run")
    changes = differences(run_dir, spec)
    if changes:
        raise OtherRun(run_dir, changes)
    steps = checkpoint.iterations(run_dir)
    if any(checkpoint.save_finished(checkpoint.checkpoint_root(run_dir) / str(s)) for s in steps):
        return "resume"
    for step in steps:
        aside = checkpoint.set_aside(run_dir, step)
        (note or _say)(f"checkpoint step {step} of {run_dir} was cut off while being saved (no manifest); "
                        f"kept in {aside}")
    return "restart"
