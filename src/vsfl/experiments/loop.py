"""The host loop of training and fine-tuning runs: jitted chunks of iterations over a lane axis
(seeds, or seed x level pairs), run until every lane has spent its TRAINING-step budget.

The iteration is `vsfl.ppo.train.Train.step` (`Program.from_train`), the one training path; this
loop adds what a run needs around it. Under PLR⊥ / ACCEL only about half of the iterations train
(the new-level branch only scores), so a run goes on until `runner.train_iterations` reaches
`num_iterations` rather than for a fixed number of iterations; and SFL / V-SFL get the iteration
index unbatched so that their re-evaluation stays a real `lax.cond` under the vmap over seeds:

* an iteration of lane l is `step(state_l, index)` with the loop index unbatched (vmap
  in_axes None; or the lanes run one after another with `lax.map`, `Program.lane_mode`), then
  frozen (the state kept as it was) once the lane's budget is spent, so lanes that finish
  early wait for the others without training further;
* chunks of `iterations_per_chunk` iterations (`lax.scan`) run until every lane is done; the
  lanes are sharded over the JAX devices when their number divides evenly, else on one device;
* after each chunk: metric lines (`metrics.jsonl`, one per iteration and still-active lane),
  the `between_chunks` hook (which may change the state: online V-SFL adds levels to its pool),
  a checkpoint (`vsfl.ppo.checkpoint`, step = iterations run), the progress bar (training
  agent-steps of all lanes, with rate and ETA) and the `on_chunk` hook (evaluation).

A resumed run restarts from its latest checkpoint, drops the metric and eval lines written after
it and continues with the same jitted chunks and keys, so it ends exactly as an uninterrupted run.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vsfl.errors import UserError
from vsfl.experiments.timing import RunTiming
from vsfl.ppo import checkpoint
from vsfl.ppo.config import PPOConfig
from vsfl.ppo.networks import Networks
from vsfl.ppo.train import Train, TrainState
from vsfl.progress import training_progress

METRICS_FILE = "metrics.jsonl"
RUN_FILE = "run.json"
COUNTERS = ("train_iterations", "train_steps", "score_steps", "gradient_steps")
"""Runner counters added to every metric line as `charts/<name>`."""


@dataclasses.dataclass
class Program:
    """What the loop runs.

    config: the PPO config (its `num_iterations` is each lane's training-iteration budget).
    lanes: one label dict per lane (e.g. {"seed": 0}), written into every metric line.
    initial_state: host function -> TrainState with a leading lane axis (a fresh run's start;
        also gives the pytree structure a resume restores into).
    step: (TrainState of one lane, iteration index i32[] unbatched) -> (TrainState, metrics of
        scalars), one iteration; jittable.
    """

    config: PPOConfig
    lanes: list[dict]
    initial_state: Callable[[], TrainState]
    step: Callable[[TrainState, jax.Array], tuple[TrainState, dict]]
    lane_mode: str = "vmap"
    """How lanes share a device: "vmap" (one batched program, the default) or "map" (`lax.map`:
    one lane after another inside the chunk, so every `lax.cond` whose predicate differs between
    lanes -- PLR⊥'s replay coin, an env reset -- stays a real branch instead of running both)."""
    networks: Networks | None = None
    """The networks of the state's parameters (for evaluation hooks); None when not known."""

    @classmethod
    def from_train(cls, train: Train, lanes: list[dict], initial_state: Callable[[], TrainState],
                   lane_mode: str = "vmap") -> Program:
        """The program that runs `train.step` (config and networks from `train`)."""
        return cls(config=train.config, lanes=lanes, initial_state=initial_state, step=train.step,
                   lane_mode=lane_mode, networks=train.networks)


def _json_value(x: Any):
    x = float(x)
    return x if math.isfinite(x) else None


def truncate_jsonl(path: Path, last_iteration: int) -> None:
    """Keep the lines of `path` whose "iteration" is at most `last_iteration` (a resume drops
    what the checkpoint does not cover, and a line cut by a kill)."""
    if not path.exists():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line)["iteration"] <= last_iteration:
                kept.append(line)
        except (json.JSONDecodeError, KeyError, TypeError):
            continue
    path.write_text("".join(k + "\n" for k in kept))


def check_run_folder(run_dir: Path) -> None:
    """Refuse a path that exists but is not a folder (a run folder is expected there)."""
    if run_dir.exists() and not run_dir.is_dir():
        raise UserError(f"--out {run_dir} is a file; a run folder is expected there (give a new or run folder)")


def read_run_file(path: Path) -> dict:
    """The JSON object of a run.json; `UserError` when it does not read."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"{path}: not readable JSON ({type(exc).__name__}: {str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}: not a run record (a JSON object expected)")
    return data


def write_run_file(path: Path, record: dict) -> None:
    """Write a run.json atomically (a temporary file renamed over), so that a kill leaves the
    old file or the new one, never a cut one."""
    path = Path(path)
    temporary = path.with_name(f".{path.name}.tmp")
    temporary.write_text(json.dumps(record, indent=1) + "\n")
    os.replace(temporary, path)


def run_finished(run_dir: str | Path) -> bool:
    """Whether the run in `run_dir` has spent its budget: its newest checkpoint whose save
    finished is intact and records "finished" (every lane done). False for a run without one,
    or whose newest such checkpoint is damaged (a resume sorts that out)."""
    finished_saves = [s for s in checkpoint.iterations(run_dir)
                      if checkpoint.save_finished(checkpoint.checkpoint_root(run_dir) / str(s))]
    if not finished_saves:
        return False
    try:
        _, info = checkpoint.load_config(checkpoint.checkpoint_root(run_dir) / str(finished_saves[-1]))
    except UserError:
        return False
    return info.get("finished") is True


def console_note(console):
    """`note` for `run_loop`: one line "note: ..." on a rich console (None: the default)."""
    if console is None:
        return None
    return lambda message: console.print(f"note: {message}", soft_wrap=True, highlight=False, markup=False)


class TrainingDiverged(UserError):
    """A chunk's parameters, optimiser state or training loss went NaN or infinite."""


def non_finite_problem(state: TrainState, metrics: dict[str, np.ndarray], train_iterations_before: Sequence[int],
                       lanes: Sequence[dict], start: int) -> str | None:
    """What is not finite after a chunk, in words, or None: the parameters or optimiser state
    (`state`, lane axis first), or `losses/total` in an iteration that trained (iterations that
    only score report NaN losses on purpose)."""
    bad = checkpoint.non_finite_leaf({"params": state.runner.params, "opt_state": state.runner.opt_state})
    if bad is not None:
        return f"non-finite values in {bad}"
    loss = metrics.get("losses/total")
    counter = metrics.get("charts/train_iterations")
    if loss is None or counter is None:
        return None
    loss, counter, active = np.asarray(loss), np.asarray(counter), np.asarray(metrics["active"])
    previous = np.concatenate([np.asarray(train_iterations_before).reshape(-1, 1), counter[:, :-1]], axis=1)
    trained = active & (counter > previous)
    broken = trained & ~np.isfinite(loss)
    if broken.any():
        lane, i = (int(v) for v in np.argwhere(broken)[0])
        return f"losses/total is {loss[lane, i]} at iteration {start + i + 1} of lane {lanes[lane]}"
    return None


def _frozen_step(program: Program):
    num_iterations = program.config.num_iterations

    def iteration(state: TrainState, index):
        active = state.runner.train_iterations < num_iterations
        new_state, metrics = program.step(state, index)
        state = jax.tree.map(lambda new, old: jnp.where(active, new, old), new_state, state)
        metrics = dict(metrics)
        for name in COUNTERS:
            metrics[f"charts/{name}"] = getattr(state.runner, name)
        metrics["active"] = active
        return state, metrics

    return iteration


def lanes_function(program: Program):
    """`(state [lanes], start) -> (state, metrics [lanes, chunk])` of one program, unjitted:
    `iterations_per_chunk` frozen iterations (`lax.scan`) of every lane, the lanes vmapped or
    one after another (`Program.lane_mode`), the iteration index `start + i` unbatched."""
    length = program.config.iterations_per_chunk
    iteration = _frozen_step(program)

    def one_lane(state, start):
        return jax.lax.scan(iteration, state, start + jnp.arange(length, dtype=jnp.int32))

    if program.lane_mode == "vmap":
        return jax.vmap(one_lane, in_axes=(0, None))
    if program.lane_mode == "map":
        def lanes(state, start):
            return jax.lax.map(lambda s: one_lane(s, start), state)

        return lanes
    raise UserError(f"unknown lane mode {program.lane_mode!r}; known: vmap, map")


def grid_chunk_function(programs: Sequence[Program], devices: int):
    """jit/pmap of `(states, starts) -> (states, metrics)`, tuples with one entry per program:
    every program's chunk (`lanes_function`) in ONE XLA program, each from its own iteration
    index. The programs share nothing, so each one's result is what it computes alone (tested).
    With `devices` > 1 every program's lanes are split evenly over the devices (`pmap`; each
    program's lane count must divide by `devices`)."""
    parts = [lanes_function(p) for p in programs]

    def grid(states, starts):
        outputs = [part(state, start) for part, state, start in zip(parts, states, starts, strict=True)]
        return tuple(o[0] for o in outputs), tuple(o[1] for o in outputs)

    if devices <= 1:
        return jax.jit(grid)
    sharded = jax.pmap(grid, in_axes=(0, None))

    def run(states, starts):
        split = jax.tree.map(lambda x: x.reshape((devices, x.shape[0] // devices) + x.shape[1:]), states)
        states, metrics = sharded(split, starts)
        merge = lambda x: x.reshape((x.shape[0] * x.shape[1],) + x.shape[2:])
        return jax.tree.map(merge, states), jax.tree.map(merge, metrics)

    return run


def chunk_function(program: Program, devices: int):
    """jit/pmap of `(state [lanes], start) -> (state, metrics [lanes, chunk])`: the grid of one."""
    run = grid_chunk_function([program], devices)

    def one(state, start):
        states, metrics = run((state,), (start,))
        return states[0], metrics[0]

    return one


def lane_devices(*lane_counts: int) -> int:
    """Devices the lanes are sharded over: all local devices when they divide every program's
    lane count evenly, else one."""
    devices = jax.local_device_count()
    return devices if devices > 1 and all(n % devices == 0 for n in lane_counts) else 1


def metric_lines(metrics: dict[str, np.ndarray], lanes: Sequence[dict], start: int) -> list[dict]:
    """Host metrics of a chunk ([lanes, n] per key) as one dict per iteration and active lane."""
    active = np.asarray(metrics["active"])
    lines = []
    for i in range(active.shape[1]):
        for lane, label in enumerate(lanes):
            if not active[lane, i]:
                continue
            line = {"iteration": start + i + 1, **label}
            line.update({k: _json_value(v[lane, i]) for k, v in sorted(metrics.items()) if k != "active"})
            lines.append(line)
    return lines


def progress_of(state: TrainState) -> dict[str, list[int]]:
    """Per-lane step counters of a state (host ints)."""
    runner = jax.device_get(state.runner)
    return {name: [int(v) for v in np.asarray(getattr(runner, name)).reshape(-1)] for name in
            ("train_steps", "score_steps", "train_iterations")}


@dataclasses.dataclass
class LoopRun:
    """One run folder of `run_grid`: its program and what the loop calls around it (the
    arguments of `run_loop` that belong to one run; see there)."""

    program: Program
    run_dir: Path
    resume: bool = False
    run_info: dict | None = None
    on_chunk: Callable[[TrainState, int, bool], None] | None = None
    extra_logs: Sequence[str] = ()
    on_resume: Callable[[int], None] | None = None
    between_chunks: Callable[[TrainState, int], TrainState] | None = None
    """(state, iterations_run) -> state, after every chunk (not before the first), before
    `on_chunk` and the checkpoint: what it returns is what the run goes on with and saves. It
    must keep every shape and dtype (the jitted chunk is not compiled again) and must not
    block (it runs on the loop's thread)."""


def run_loop(program: Program, run_dir: str | Path, *, resume: bool = False, run_info: dict | None = None,
             on_chunk: Callable[[TrainState, int, bool], None] | None = None, progress: bool = True,
             stop_after_chunks: int | None = None, label: str = "train",
             extra_logs: Sequence[str] = (), note: Callable[[str], None] | None = None,
             on_resume: Callable[[int], None] | None = None,
             checkpoint_every_s: float = 0.0) -> tuple[TrainState, bool]:
    """Run (or resume) `program` in `run_dir` until every lane has trained `num_iterations`
    iterations. Returns (final state with a lane axis, finished). The grid of one run
    (`run_grid`).

    on_chunk(state, iterations_run, finished) runs before the first chunk of a fresh run
    (iterations_run 0) and after every chunk, before its checkpoint is written. `stop_after_chunks` stops after that many chunks of
    this call (a run split in parts; the state is checkpointed). `checkpoint_every_s`: after a
    chunk, a checkpoint is written when at least that many seconds have passed since the last
    one (or since the loop started), and always after the last chunk of the call (0: after
    every chunk); a kill -9 then loses at most that much work, which the resume redoes
    bit for bit. `extra_logs`: other JSONL files
    of the run folder (eval.jsonl) that a resume truncates to the checkpoint as well.

    A resume starts from the newest intact checkpoint (`checkpoint.resume_from`: a damaged newer
    one is moved aside with one line to `note`) and calls `on_resume(iteration)` first. A chunk
    whose parameters, optimiser state or training loss are not finite stops the run with a
    `TrainingDiverged` error before its hook and its checkpoint: the last checkpoint written
    stays the last good one."""
    run = LoopRun(program=program, run_dir=Path(run_dir), resume=resume, run_info=run_info, on_chunk=on_chunk,
                  extra_logs=extra_logs, on_resume=on_resume)
    return run_grid([run], progress=progress, stop_after_chunks=stop_after_chunks, label=label, note=note,
                    checkpoint_every_s=checkpoint_every_s)[0]


class _Member:
    """A `LoopRun` inside `run_grid`: its state, iterations run, logs, timing and checks."""

    def __init__(self, run: LoopRun):
        self.run, self.program = run, run.program
        self.config = run.program.config
        self.run_dir = Path(run.run_dir)
        self.timing = RunTiming(self.run_dir, resume=run.resume)
        self.run_info = {**(run.run_info or {}), "lanes": run.program.lanes}
        self.state: TrainState | None = None
        self.done = 0
        self.finished = False
        self.problem: str | None = None
        self.evaluated = not run.resume  # a fresh run's first hook call (iteration 0) compiled the evaluator
        self.log = None

    def check_folder(self) -> None:
        """The folder errors of a fresh start or a resume, before any work."""
        existing = checkpoint.latest_iteration(self.run_dir)
        if self.run.resume and existing is None:
            raise UserError(f"nothing to resume in {self.run_dir}: it holds no checkpoint")
        if not self.run.resume and existing is not None:
            raise UserError(f"{self.run_dir} already holds a run (checkpoint {existing}); use --resume or another "
                            "folder")

    def start(self, note) -> None:
        """Fresh lanes (and the first evaluation) or the state of the newest intact checkpoint."""
        config, program, run_dir = self.config, self.program, self.run_dir
        setup_started = time.perf_counter()
        initial = program.initial_state()
        if self.run.resume:
            def same_run(stored: PPOConfig, stored_info: dict) -> None:
                if stored != config:
                    changed = sorted(k for k, v in config.to_dict().items() if stored.to_dict().get(k) != v)
                    raise UserError(f"cannot resume {run_dir}: its PPO config differs in {', '.join(changed)}")
                if stored_info.get("lanes") != program.lanes:
                    raise UserError(f"cannot resume {run_dir}: it was run with lanes {stored_info.get('lanes')}")

            self.state, self.done, _, _ = checkpoint.resume_from(run_dir, checkpoint.abstract_of(initial),
                                                                 check=same_run, note=note)
            if self.run.on_resume is not None:
                self.run.on_resume(self.done)
            for name in (METRICS_FILE, *self.run.extra_logs):
                truncate_jsonl(run_dir / name, self.done)
            self.timing.add("setup", time.perf_counter() - setup_started)
        else:
            run_dir.mkdir(parents=True, exist_ok=True)
            for name in (METRICS_FILE, *self.run.extra_logs):
                (run_dir / name).write_text("")
            self.state, self.done = initial, 0
            self.timing.add("setup", time.perf_counter() - setup_started)
            if self.run.on_chunk is not None:
                with self.timing.phase("first_evaluation"):
                    self.run.on_chunk(self.state, 0, False)
        self.counters = progress_of(self.state)
        self.finished = min(self.counters["train_iterations"]) >= config.num_iterations

    @property
    def budget(self) -> int:
        return self.config.num_iterations * self.config.batch_size * len(self.program.lanes)

    def after_chunk(self, state: TrainState, metrics: dict, elapsed: float, compiled: bool) -> None:
        """Metric lines, the finiteness check and the counters of one chunk; then the hook,
        unless the chunk went non-finite (then `problem` says what, and nothing is kept)."""
        self.timing.add("first_chunk" if compiled else "chunks", elapsed)
        host_started = time.perf_counter()
        lanes, done = self.program.lanes, self.done
        self.log.writelines(json.dumps(line) + "\n" for line in metric_lines(metrics, lanes, done))
        self.log.flush()
        problem = non_finite_problem(state, metrics, self.counters["train_iterations"], lanes, done)
        if problem is not None:
            last = checkpoint.latest_iteration(self.run_dir)
            kept = (f"the last good checkpoint is step {last} in {self.run_dir}" if last is not None
                    else "no checkpoint was written")
            self.problem = (f"training diverged: {problem}; stopped without saving iterations {done + 1}-"
                            f"{done + self.config.iterations_per_chunk}, {kept} (try a lower --lr)")
            return
        self.done += self.config.iterations_per_chunk
        if self.run.between_chunks is not None:
            state = self.run.between_chunks(state, self.done)
        self.state = state
        self.counters = progress_of(state)
        self.finished = min(self.counters["train_iterations"]) >= self.config.num_iterations
        self.timing.add("host", time.perf_counter() - host_started)
        # The hook's lines come before the checkpoint: a kill in between drops them on resume
        # (they are past the previous checkpoint) and the resumed run writes them again.
        if self.run.on_chunk is not None:
            with self.timing.phase("evaluation" if self.evaluated else "first_evaluation"):
                self.run.on_chunk(self.state, self.done, self.finished)
            self.evaluated = True

    def save(self) -> None:
        with self.timing.phase("checkpoints"):
            checkpoint.save_checkpoint(self.run_dir, self.done, self.state, self.config,
                                       {**self.run_info, "train_steps": self.counters["train_steps"],
                                        "score_steps": self.counters["score_steps"], "finished": self.finished})


def run_grid(runs: Sequence[LoopRun], *, progress: bool = True, stop_after_chunks: int | None = None,
             label: str = "train", note: Callable[[str], None] | None = None,
             checkpoint_every_s: float = 0.0) -> list[tuple[TrainState, bool]]:
    """Run (or resume) several runs, each in its own folder exactly as `run_loop` runs it alone,
    with every chunk of all of them in ONE jitted program (`grid_chunk_function`). Returns
    (final state, finished) per run, in order.

    Each run keeps its own iteration count, resume point, metric lines, hook, finiteness check
    and checkpoints; only the device call, the progress bar (training steps of all runs), the
    checkpoint cadence and `stop_after_chunks` are shared. A run that has spent its budget
    leaves the program (which is compiled again for the others), so a grid of DR (N iterations)
    and PLR (about 2N) does not drag DR's frozen lanes along. A run whose chunk goes non-finite
    leaves it too, keeping its last good checkpoint; the others go on, and the call then raises
    `TrainingDiverged` naming every run that diverged. Lanes are sharded over the JAX devices
    when every run's lane count divides evenly (`lane_devices`)."""
    members = [_Member(run) for run in runs]
    folders = [m.run_dir.resolve() for m in members]
    if len(set(folders)) != len(folders):
        raise UserError("the runs of a grid need one folder each")
    for member in members:  # every folder error before any work
        member.check_folder()
    with contextlib.ExitStack() as files:
        for member in members:
            member.start(note)
            member.log = files.enter_context(open(member.run_dir / METRICS_FILE, "a"))
        devices = lane_devices(*(len(m.program.lanes) for m in members))
        active = [m for m in members if not m.finished]
        chunks_run = 0
        last_checkpoint = time.perf_counter()
        compiled_for: tuple[int, ...] | None = None
        run_chunk = None
        with training_progress(progress, label) as bar:
            trained = sum(sum(m.counters["train_steps"]) for m in members)
            task = bar.add_task(label, total=sum(m.budget for m in members), completed=trained, rate="")
            while active and (stop_after_chunks is None or chunks_run < stop_after_chunks):
                key = tuple(members.index(m) for m in active)
                compiled = key != compiled_for
                if compiled:
                    run_chunk = grid_chunk_function([m.program for m in active], devices)
                    compiled_for = key
                started = time.perf_counter()
                states, metrics = run_chunk(tuple(m.state for m in active),
                                            tuple(jnp.asarray(m.done, jnp.int32) for m in active))
                host = jax.device_get(metrics)
                elapsed = time.perf_counter() - started
                chunks_run += 1
                for member, state, member_metrics in zip(active, states, host, strict=True):
                    member.after_chunk(state, member_metrics, elapsed, compiled)
                    if member.problem is not None and note is not None and len(members) > 1:
                        note(f"{member.run_dir}: {member.problem}; the other runs go on")
                now_trained = sum(sum(m.counters["train_steps"]) for m in members)
                lanes = sum(len(m.program.lanes) for m in active)
                bar.update(task, completed=now_trained,
                           rate=f"{(now_trained - trained) / elapsed:,.0f} steps/s (x{lanes} lanes), "
                                f"{sum(sum(m.counters['score_steps']) for m in members):,} scoring")
                trained = now_trained
                kept = [m for m in active if m.problem is None]
                last_of_call = stop_after_chunks is not None and chunks_run >= stop_after_chunks
                due = last_of_call or time.perf_counter() - last_checkpoint >= checkpoint_every_s
                for member in kept:
                    if due or member.finished:
                        member.save()
                if due:
                    last_checkpoint = time.perf_counter()
                for member in active:
                    member.timing.save()
                active = [m for m in kept if not m.finished]
    diverged = [m for m in members if m.problem is not None]
    if diverged:
        raise TrainingDiverged("; ".join(m.problem if len(members) == 1 else f"{m.run_dir}: {m.problem}"
                                         for m in diverged))
    return [(m.state, m.finished) for m in members]
