"""`vsfl sweep`'s folder and tasks: a grid of training runs, methods x seeds, one `vsfl train`
run folder per (method, seed), each run by a task that calls the library function `vsfl train`
calls (`train_run.train`) after the same start-or-resume decision (`train_run.continuation`).
What runs the tasks (a Ray cluster) is `vsfl.experiments.sweep_ray`; this module needs no Ray.

    SWEEP/
      sweep.json                   the manifest: format, settings, runs [{method, seed, path}]
      METHOD/seed-S/               a `vsfl train` run folder of the one seed S (run.json seeds [S])
      logs/METHOD-seed-S.log       the console lines of every attempt at the run, appended
      .locks/METHOD-seed-S.lock    the lock the task working on the run holds (fcntl.flock)

Contracts:

* `plan(sweep_dir, methods, seeds, settings)` (the driver, before any task): resolves every
  run's `TrainSpec` (bad input is one `UserError` here); the folder must be new, empty or a
  sweep with the same settings (a rerun; more methods or seeds add runs to it); every run folder
  that exists must record the same run (`train_run.continuation`'s check); says which runs are
  finished (they are skipped). Only then writes sweep.json (atomically).
* `run_one(sweep_dir, run, spec, pool)` (a task): takes the run's lock, waiting while another
  process holds it (a task retried while its first attempt, on a node the cluster gave up on,
  still runs), then starts, resumes or restarts the run as `vsfl train` run again would, and
  returns what it did. The lock dies with its process (kill -9 included), so two processes
  never write one run folder at once and a killed one never blocks its retry. Idempotent: a
  finished run returns at once; a partial one continues from its newest intact checkpoint and
  ends exactly as an uninterrupted run (`vsfl.experiments.loop`).
* Threads: the task process takes the driver's `THREAD_VARIABLES` (`driver_threads()`, passed
  as `run_one(..., environment=...)`), set or removed before JAX starts. Ray caps
  OMP_NUM_THREADS at a task's CPUs (1); XLA:CPU sizes its thread pool by it, and a different
  pool changes how its matrix products split their sums, so the run would differ from
  `vsfl train`'s in the last float bits (measured: from the first iteration's values). With
  the driver's setting, a sweep's run is `vsfl train`'s run bit for bit on the same machine. To
  cap the threads of every task, set OMP_NUM_THREADS before `vsfl sweep`.
* `sweep_runs(path)`: (method, seed, run folder) of every run of a sweep folder, for `vsfl plot`
  and `vsfl eval`; `is_sweep(path)` says whether a path is one.

Every path a task uses (SWEEP, --pool, --eval-levels) is made absolute by the driver: on a
cluster they must name the same files on every node (a shared file system).
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import json
import os
import socket
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from vsfl import __version__
from vsfl.errors import UserError

MANIFEST = "sweep.json"
FORMAT = "vsfl-sweep/1"
LOCK_DIR = ".locks"
LOG_DIR = "logs"
THREAD_VARIABLES = ("OMP_NUM_THREADS",)
"""Environment variables a task takes from the driver (module docstring, "Threads")."""


def driver_threads() -> dict[str, str | None]:
    """This process's `THREAD_VARIABLES` (None: unset), for `run_one(..., environment=...)`."""
    return {name: os.environ.get(name) for name in THREAD_VARIABLES}


@dataclasses.dataclass(frozen=True)
class SweepSettings:
    """What every run of a sweep shares: the `vsfl train` options as given (None: the preset's)."""

    preset: str = "cpu"
    steps: int | None = None
    pool: str | None = None
    lr: float | None = None
    eval_every: int | None = None
    eval_suites: tuple[str, ...] | None = None
    eval_levels: tuple[str, ...] = ()
    eval_episodes: int | None = None

    def to_json(self) -> dict:
        data = dataclasses.asdict(self)
        data["eval_suites"] = None if self.eval_suites is None else list(self.eval_suites)
        data["eval_levels"] = list(self.eval_levels)
        return data

    @classmethod
    def from_json(cls, data: dict) -> SweepSettings:
        known = {f.name for f in dataclasses.fields(cls)}
        values = {k: v for k, v in data.items() if k in known}
        if values.get("eval_suites") is not None:
            values["eval_suites"] = tuple(values["eval_suites"])
        values["eval_levels"] = tuple(values.get("eval_levels") or ())
        return cls(**values)

    def absolute(self) -> SweepSettings:
        """The settings with the pool and level paths that exist made absolute (a task may run
        in another working folder, on another node)."""

        def absolute(spec: str) -> str:
            return str(Path(spec).resolve()) if Path(spec).exists() else spec

        return dataclasses.replace(self, pool=None if self.pool is None else absolute(self.pool),
                                   eval_levels=tuple(absolute(s) for s in self.eval_levels))


@dataclasses.dataclass(frozen=True)
class SweepRun:
    """One (method, seed) of a sweep."""

    method: str
    seed: int

    @property
    def name(self) -> str:
        """"METHOD/seed-S", its run folder relative to the sweep folder."""
        return f"{self.method}/seed-{self.seed}"

    def folder(self, sweep_dir: str | Path) -> Path:
        return Path(sweep_dir) / self.method / f"seed-{self.seed}"

    def lock_path(self, sweep_dir: str | Path) -> Path:
        return Path(sweep_dir) / LOCK_DIR / f"{self.method}-seed-{self.seed}.lock"

    def log_path(self, sweep_dir: str | Path) -> Path:
        return Path(sweep_dir) / LOG_DIR / f"{self.method}-seed-{self.seed}.log"


@dataclasses.dataclass
class PlannedRun:
    """A run of the sweep as the driver found it: its spec and pool (what the task runs),
    whether it is finished (skipped) and whether it holds a checkpoint (it will resume)."""

    run: SweepRun
    spec: Any
    pool: Any
    finished: bool
    partial: bool


# ------------------------------------------------------------------------------------ manifest
def is_sweep(path: str | Path) -> bool:
    return (Path(path) / MANIFEST).is_file()


def read_manifest(sweep_dir: str | Path) -> dict:
    """The sweep.json of `sweep_dir`; `UserError` when it does not read or is not a sweep's."""
    from vsfl.experiments.loop import read_run_file

    path = Path(sweep_dir) / MANIFEST
    data = read_run_file(path)
    runs = data.get("runs")
    if data.get("format") != FORMAT or not isinstance(runs, list) or not isinstance(data.get("settings"), dict):
        raise UserError(f"{path}: not a {FORMAT} manifest")
    try:
        data["runs"] = [SweepRun(str(r["method"]), int(r["seed"])) for r in runs]
    except (KeyError, TypeError, ValueError) as exc:
        raise UserError(f"{path}: a run entry is malformed ({type(exc).__name__}: {exc})") from None
    return data


def write_manifest(sweep_dir: str | Path, settings: SweepSettings, runs: Sequence[SweepRun]) -> Path:
    """Write sweep.json atomically (a temporary file renamed over); a sweep.json that already
    says the same is left as it is."""
    from vsfl.experiments.loop import write_run_file

    path = Path(sweep_dir) / MANIFEST
    record = {"format": FORMAT, "settings": settings.to_json(), "vsfl_version": __version__,
              "runs": [{"method": r.method, "seed": r.seed, "path": r.name} for r in runs]}
    if not path.is_file() or path.read_text() != json.dumps(record, indent=1) + "\n":
        path.parent.mkdir(parents=True, exist_ok=True)
        write_run_file(path, record)
    return path


def sweep_runs(path: str | Path) -> list[tuple[str, int, Path]]:
    """(method, seed, run folder) of every run of the sweep in `path`, in manifest order."""
    return [(r.method, r.seed, r.folder(path)) for r in read_manifest(path)["runs"]]


def _setting_changes(stored: dict, given: dict) -> list[str]:
    return [f"{k}: {stored.get(k)!r} -> {given.get(k)!r}" for k in given if stored.get(k) != given.get(k)]


# ------------------------------------------------------------------------------------ planning
def parse_methods(text: str) -> list[str]:
    """"dr,sfl" -> ["dr", "sfl"] ("all": every method), each known, in order, without repeats.
    Raises `UserError` for an unknown or missing method."""
    from vsfl.curriculum.registry import METHODS

    names = [m.strip() for m in text.split(",") if m.strip()]
    if names == ["all"]:
        return list(METHODS)
    if not names:
        raise UserError(f"--methods is empty; give some of {', '.join(METHODS)} (comma-separated) or all")
    for name in names:
        if name not in METHODS:
            raise UserError(f"unknown method {name!r} in --methods; known: {', '.join(METHODS)}")
    return list(dict.fromkeys(names))


def plan(sweep_dir: str | Path, methods: Sequence[str], seeds: int, settings: SweepSettings) -> list[PlannedRun]:
    """Check the sweep and every run in it, then write its manifest (see the module docstring).
    Returns every run of the sweep (its earlier ones first), finished or not."""
    from vsfl.experiments import train_run
    from vsfl.experiments.loop import read_run_file, run_finished
    from vsfl.ppo import checkpoint

    sweep_dir = Path(sweep_dir)
    if seeds < 1:
        raise UserError(f"--seeds must be at least 1, got {seeds}")
    if sweep_dir.exists() and not sweep_dir.is_dir():
        raise UserError(f"--out {sweep_dir} is a file; a sweep folder is expected there")
    runs = [SweepRun(m, s) for m in methods for s in range(seeds)]
    if is_sweep(sweep_dir):
        stored = read_manifest(sweep_dir)
        changes = _setting_changes(stored["settings"], settings.to_json())
        if changes:
            raise UserError(f"{sweep_dir} holds a sweep with other settings ({'; '.join(changes)}): rerun it with "
                            "the settings in its sweep.json, or give another --out")
        runs = list(dict.fromkeys([*stored["runs"], *runs]))
    elif sweep_dir.is_dir() and any(sweep_dir.iterdir()):
        raise UserError(f"--out {sweep_dir} is not empty and holds no {MANIFEST}: give a new folder or a sweep's")
    resolved: dict[str, tuple[Any, Any]] = {}
    planned = []
    for run in runs:
        if run.method not in resolved:
            resolved[run.method] = train_run.resolve_spec(
                run.method, preset=settings.preset, steps=settings.steps, seeds=1, pool=settings.pool,
                lr=settings.lr, eval_every=settings.eval_every,
                eval_suites=None if settings.eval_suites is None else list(settings.eval_suites),
                eval_levels=list(settings.eval_levels), eval_episodes=settings.eval_episodes)
        spec, pool = resolved[run.method]
        spec = dataclasses.replace(spec, seeds=[run.seed])
        folder = run.folder(sweep_dir)
        train_run.check_run_folder(folder)
        if (folder / train_run.RUN_FILE).is_file():
            kind = read_run_file(folder / train_run.RUN_FILE).get("kind")
            changes = train_run.differences(folder, spec) if kind == "train" else [f"kind: {kind!r} -> 'train'"]
            if changes:
                raise UserError(f"{train_run.OtherRun(folder, changes)}: give another --out")
        planned.append(PlannedRun(run, spec, pool, finished=run_finished(folder),
                                  partial=bool(checkpoint.iterations(folder))))
    sweep_dir.mkdir(parents=True, exist_ok=True)
    write_manifest(sweep_dir, settings, runs)
    return planned


# ------------------------------------------------------------------------------------ the task
@contextlib.contextmanager
def run_lock(path: str | Path, on_wait: Callable[[str], None] | None = None, poll_s: float = 1.0) -> Iterator[None]:
    """Hold the exclusive lock `path` (fcntl.flock, created if missing) for the block, waiting
    while another process (or open file) holds it; `on_wait(holder)` is called once when it
    has to wait, with what the holder wrote into the file ("host pid"). The lock is released
    when the block ends or the process dies."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        waited = False
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if not waited and on_wait is not None:
                    on_wait(path.read_text(errors="replace").strip() or "another process")
                waited = True
                time.sleep(poll_s)
        os.ftruncate(fd, 0)
        os.write(fd, f"{socket.gethostname()} {os.getpid()}\n".encode())
        yield
    finally:
        os.close(fd)


def run_one(sweep_dir: str | Path, run: SweepRun, spec, pool, compilation_cache: bool = True,
            environment: dict[str, str | None] | None = None) -> dict:
    """Run, resume or restart `run` of the sweep in `sweep_dir` to its end under its lock (the
    module docstring): the body of a sweep task. `spec` and `pool` come from `plan`;
    `environment` ({name: value, or None to remove it}) is applied before JAX starts (the
    driver's `driver_threads()`). Returns {"run", "mode" ("fresh", "resume", "restart" or
    "finished": nothing left to do), "finished", "iteration" (its last checkpoint), "host",
    "pid"}. Console lines go to the run's log."""
    from vsfl._jax_setup import configure_xla

    for name, value in (environment or {}).items():
        if value is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = value
    configure_xla(compilation_cache=compilation_cache)  # before this process computes anything
    from rich.console import Console

    from vsfl.experiments import train_run
    from vsfl.experiments.loop import run_finished
    from vsfl.ppo import checkpoint

    sweep_dir = Path(sweep_dir)
    folder = run.folder(sweep_dir)
    run.log_path(sweep_dir).parent.mkdir(parents=True, exist_ok=True)
    with open(run.log_path(sweep_dir), "a") as log:
        console = Console(file=log, width=160, soft_wrap=True, highlight=False, markup=False)

        def say(message: str) -> None:
            console.print(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {message}")
            log.flush()

        say(f"{run.name}: task on {socket.gethostname()} (pid {os.getpid()})")
        with run_lock(run.lock_path(sweep_dir), on_wait=lambda holder: say(f"waiting for the lock held by {holder}")):
            mode = train_run.continuation(folder, spec, note=lambda m: say(f"note: {m}"))
            if mode == "resume" and run_finished(folder):
                mode, finished = "finished", True
            else:
                if mode == "resume":
                    spec, pool = train_run.load_run(folder)  # the run's own record and pool snapshot
                say(f"{run.name}: {mode} ({spec.ppo.total_timesteps:,} training steps)")
                _, finished = train_run.train(spec, pool, folder, resume=mode == "resume", restart=mode == "restart",
                                              progress=False, console=console)
            iteration = checkpoint.latest_iteration(folder)
            say(f"{run.name}: {'finished' if finished else 'stopped'} at checkpoint {iteration}")
    return {"run": run.name, "mode": mode, "finished": bool(finished), "iteration": iteration,
            "host": socket.gethostname(), "pid": os.getpid()}

