"""What `vsfl train` (`train_run`) and `vsfl finetune` (`finetune`) share around the loop, so the
two commands differ only in their spec and their program:

* `start_or_resume`: a fresh run checks that its folder is new, writes run.json (the spec's
  record) and its level snapshots, then runs the program through the loop with the evaluation
  hook (and the TensorBoard follower); a resumed run goes straight to the loop;
  `start_or_resume_all` does the same for several runs (`RunParts`) whose chunks share one
  jitted program (`loop.run_grid`: `vsfl train --method a,b,...`);
* `load_spec`: the spec recorded in a run folder's run.json, for --resume;
* `EvalHook`: the evaluation schedule and eval.jsonl lines both commands write, and (with a
  `buffer_log.BufferLog`) the record of what the curriculum's buffer held at each evaluation.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax

from vsfl.errors import UserError
from vsfl.experiments import evaluate as ev
from vsfl.experiments.buffer_log import FILES as buffer_files
from vsfl.experiments.buffer_log import BufferLog
from vsfl.experiments.loop import (
    RUN_FILE,
    LoopRun,
    Program,
    check_run_folder,
    console_note,
    progress_of,
    read_run_file,
    run_grid,
    write_run_file,
)
from vsfl.experiments.tensorboard import following
from vsfl.experiments.testsets import LevelSet, write_levels
from vsfl.ppo import checkpoint
from vsfl.ppo.train import TrainState


class EvalHook:
    """`on_chunk` hook of `run_loop`: evaluate every lane before training, every `every`
    iterations (at the first chunk boundary at or after each multiple) and when the run ends;
    append the lines to run_dir/eval.jsonl and print `summary(...)` on `console`.

    A command's hook gives `summary` and, when its success rates are not the evaluator's own
    (per set), `success`. With `buffer_log`, each evaluation also appends what the curriculum's
    buffer holds (buffer.jsonl, buffer_levels.jsonl)."""

    def __init__(self, run_dir: Path, evaluator: ev.Evaluator, lanes: list[dict], every: int, console=None,
                 seed: int = 0, buffer_log: BufferLog | None = None):
        self.path = Path(run_dir) / ev.EVAL_FILE
        self.evaluator, self.lanes, self.every, self.console, self.seed = evaluator, lanes, every, console, seed
        self.buffer_log = buffer_log
        self.last = 0
        """The iteration of the last evaluation (a resumed run sets it to its checkpoint's)."""

    def due(self, iteration: int, finished: bool) -> bool:
        if iteration == 0 or finished:
            return True
        return self.every > 0 and iteration // self.every > self.last // self.every

    def success(self, params, key: jax.Array) -> dict:
        """{set name: success rates [lanes, levels]} of `params` (lane axis first)."""
        return self.evaluator(params, key)

    def summary(self, iteration: int, success: dict, progress: dict[str, list[int]]) -> str:
        """The console line of an evaluation."""
        raise NotImplementedError

    def __call__(self, state: TrainState, iteration: int, finished: bool) -> None:
        if not self.due(iteration, finished):
            return
        self.last = iteration
        success = self.success(state.runner.params, jax.random.fold_in(jax.random.PRNGKey(self.seed), iteration))
        progress = progress_of(state)
        lines = ev.eval_lines(iteration, self.lanes, success, {k: progress[k] for k in ("train_steps", "score_steps")},
                              self.evaluator.episodes, self.evaluator.greedy)
        with open(self.path, "a") as f:
            f.writelines(json.dumps(line) + "\n" for line in lines)
        if self.buffer_log is not None:
            self.buffer_log.record(state.curriculum_state, iteration, progress)
        if self.console is not None:
            self.console.print(self.summary(iteration, success, progress))


@dataclasses.dataclass
class RunParts:
    """One run as `start_or_resume` takes it (`start_or_resume_all` takes several): its folder,
    program and evaluation hook (None: none), the record for run.json, the info every
    checkpoint carries, whether it resumes (or `restart`s: the same run killed before its first
    checkpoint), its level snapshots (file name -> LevelSet) and the notes printed first;
    `between_chunks` (`loop.LoopRun`'s) and `companion`, a context manager entered once run.json
    is written and the resume point is known (it gets `resume`: whether the loop resumes), left
    when the loop ends however it ends (online V-SFL: the generator worker)."""

    run_dir: Path
    program: Program
    hook: EvalHook | None
    record: dict
    run_info: dict
    resume: bool = False
    level_files: Mapping[str, LevelSet] | None = None
    notes: Sequence[str] = ()
    restart: bool = False
    between_chunks: Callable[[TrainState, int], TrainState] | None = None
    companion: Callable[[bool], contextlib.AbstractContextManager] | None = None
    extra_logs: Sequence[str] = ()
    """More JSONL files of the run folder (each line with an "iteration") that a resume truncates
    to its checkpoint, like eval.jsonl."""


def start_or_resume(run_dir: str | Path, program: Program, hook: EvalHook | None, *, record: dict, run_info: dict,
                    resume: bool = False, level_files: Mapping[str, LevelSet] | None = None, label: str = "train",
                    notes: Sequence[str] = (), progress: bool = True, stop_after_chunks: int | None = None,
                    console=None, tensorboard: bool = False, restart: bool = False,
                    checkpoint_every_s: float = 0.0) -> tuple[TrainState, bool]:
    """Run `program` in `run_dir` afresh or (`resume`) from its latest checkpoint, with `hook`
    as the evaluation (None: none; its buffer files are truncated on resume like eval.jsonl)
    and `--tensorboard` event files when asked; returns (final state with a lane axis,
    finished).

    A fresh run refuses a folder that holds a checkpoint, or any file unless `restart` (the same
    run killed before its first checkpoint), then writes `record` to run.json and each LevelSet
    of `level_files` (file name -> set) into the folder. `run_info` goes into every checkpoint;
    `notes` are printed as "note: ..." lines on `console` first. `checkpoint_every_s`: the
    loop's checkpoint cadence (the preset's, `Preset.checkpoint_every_s`)."""
    parts = RunParts(run_dir=Path(run_dir), program=program, hook=hook, record=record, run_info=run_info,
                     resume=resume, level_files=level_files, notes=notes, restart=restart)
    return start_or_resume_all([parts], label=label, progress=progress, stop_after_chunks=stop_after_chunks,
                               console=console, tensorboard=tensorboard, checkpoint_every_s=checkpoint_every_s)[0]


def start_or_resume_all(runs: Sequence[RunParts], *, label: str = "train", progress: bool = True,
                        stop_after_chunks: int | None = None, console=None, tensorboard: bool = False,
                        checkpoint_every_s: float = 0.0) -> list[tuple[TrainState, bool]]:
    """`start_or_resume` of several runs at once, their chunks in one jitted program
    (`loop.run_grid`); every folder is checked before any is written. Returns (final state,
    finished) per run, in order."""
    for run in runs:
        check_run_folder(run.run_dir)
        if not run.resume:
            if checkpoint.latest_iteration(run.run_dir) is not None:
                raise UserError(f"{run.run_dir} already holds a run; use --resume or another folder")
            if run.run_dir.exists() and any(run.run_dir.iterdir()) and not run.restart:
                raise UserError(f"{run.run_dir} is not empty; choose another folder (or --resume a run there)")
    if console is not None:
        for run in runs:
            for note in run.notes:
                console.print(f"note: {note}" if len(runs) == 1 else f"note: {run.run_dir.name}: {note}")
    logs = []
    with contextlib.ExitStack() as companions:
        try:
            loop_runs = []
            for run in runs:
                on_chunk, tb_log = following(run.hook, run.run_dir, tensorboard)  # fails fast without tensorboardX
                logs.append(tb_log)
                if not run.resume:
                    run.run_dir.mkdir(parents=True, exist_ok=True)
                    # first (atomically): a folder killed before its first checkpoint restarts
                    write_run_file(run.run_dir / RUN_FILE, run.record)
                    for name, levels in (run.level_files or {}).items():
                        write_levels(run.run_dir / name, levels)
                hook = run.hook
                buffer_logs = buffer_files if hook is not None and hook.buffer_log else ()
                loop_runs.append(LoopRun(program=run.program, run_dir=run.run_dir, resume=run.resume,
                                         run_info=run.run_info, on_chunk=on_chunk,
                                         extra_logs=(ev.EVAL_FILE, *buffer_logs, *run.extra_logs),
                                         on_resume=None if hook is None else (lambda step, h=hook: setattr(h, "last", step)),
                                         between_chunks=run.between_chunks))
                if run.companion is not None:
                    companions.enter_context(run.companion(run.resume))
            return run_grid(loop_runs, progress=progress, checkpoint_every_s=checkpoint_every_s,
                            stop_after_chunks=stop_after_chunks, label=label, note=console_note(console))
        finally:
            for tb_log in logs:
                if tb_log is not None:
                    tb_log.close()


def load_spec(run_dir: str | Path, kind: str, noun: str, parse: Callable[[dict], Any]):
    """`parse(record)` of the run.json in `run_dir`, whose "kind" must be `kind` (`noun`, e.g.
    "training run", names it in the errors). Raises `UserError` when the folder holds no such
    run or its record does not parse."""
    run_dir = Path(run_dir)
    path = run_dir / RUN_FILE
    if not path.is_file():
        raise UserError(f"nothing to resume in {run_dir}: no {RUN_FILE} (not a {noun} folder)")
    data = read_run_file(path)
    if data.get("kind") != kind:
        raise UserError(f"{run_dir} is a {data.get('kind')} run, not a {noun}")
    try:
        return parse(data)
    except (KeyError, TypeError, ValueError) as exc:
        raise UserError(f"{path}: not a {noun}'s record ({type(exc).__name__}: {exc})") from None
