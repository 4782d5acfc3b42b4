"""The trainer's side of online re-grounding (`vsfl train --method v-sfl --online`): the
generator worker's process (`online_worker`) and, between chunks, the run's growing pool.

`OnlinePool.companion(resume)` starts the worker when the loop starts and stops it when the loop
ends (SIGTERM, then SIGKILL); the worker also dies with the trainer (parent-death signal).
`OnlinePool.between_chunks(state, iteration)` (the loop's hook, after every chunk, before its
checkpoint) never waits for the worker:

1. if the worker has exited, it is started again (at most `MAX_RESTARTS` times in a row without
   an accepted level in between; then training goes on with the pool as it is, with a note);
2. the new whole entries of online/levels.jsonl (`online_files.AcceptedLevels`) are taken up in
   file order: each is added at the pool's end unless it is already in the pool or the batched
   simulator cannot play it (skipped), until the pool's capacity is reached (the rest wait).
   `consumed` and `pool_count` in the curriculum state (`OnlineVSFLState`, every lane the same)
   say how many entries were taken up and how many levels the pool holds; each added level
   gets a line in online_pool.jsonl;
3. the examples file is written: the `settings.examples` levels of the lanes' buffers B whose
   success estimates are nearest alpha (those with a finished episode first), with the iteration.

The pool lives in the state, so a checkpoint holds it exactly; a resumed run rebuilds the host's
list of the pool's levels from pool.json and the first `consumed` entries of levels.jsonl with
the same rule, and checks it against the checkpoint's `pool_count`. Levels accepted after the
checkpoint are still in levels.jsonl and are taken up again after the first chunk; online_pool.jsonl
is truncated to the checkpoint like eval.jsonl. So a kill -9 of the trainer or of the worker at any
moment loses no accepted level and adds none twice.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from vsfl.curriculum.vsfl import OnlineVSFLState
from vsfl.errors import UserError
from vsfl.experiments import online_files as F
from vsfl.game.level import Level, fast_backend_refusal
from vsfl.game.level_arrays import from_level, stack
from vsfl.ppo.train import TrainState
from vsfl.processes import terminate

MAX_RESTARTS = 5
"""Worker starts in a row, without an accepted level in between, before the trainer gives up on it."""


def take_up(entries: list[F.AcceptedLevel], pool_hashes: set[str], count: int, capacity: int) -> tuple[list, int]:
    """The rule by which entries join the pool, applied to `entries` (the next ones of
    levels.jsonl, in order) given the hashes already in the pool, its size `count` and
    `capacity`: returns (the entries to add, how many entries were taken up). An entry already
    in the pool or that the batched simulator cannot play is taken up but not added; taking up
    stops when the pool is full."""
    added, taken = [], 0
    for entry in entries:
        if entry.level_hash not in pool_hashes and fast_backend_refusal(entry.level) is None:
            if count + len(added) >= capacity:
                break
            added.append(entry)
            pool_hashes.add(entry.level_hash)
        taken += 1
    return added, taken


class OnlinePool:
    """The growing pool of one online V-SFL run (see the module docstring). `initial`: the
    run's initial pool levels (pool.json, in order); `base_url`: the model server's real URL
    (None: the embedded model); `note`: where one-line notes go."""

    def __init__(self, run_dir: str | Path, settings: F.OnlineSettings, initial: list[Level], alpha: float,
                 base_url: str | None, note: Callable[[str], None] | None = None):
        self.run_dir = Path(run_dir)
        self.settings, self.alpha, self.base_url = settings, alpha, base_url
        self.initial = list(initial)
        self.note = note or (lambda message: print(f"note: {message}", file=sys.stderr, flush=True))
        self.reader = F.AcceptedLevels(self.run_dir / F.LEVELS_FILE)
        self.levels: list[Level] | None = None  # host copy of the pool, rebuilt at the first hook call
        self.hashes: set[str] = set()
        self.sources: list[dict | None] = []  # per pool level: its levels.jsonl entry's provenance
        self.process: subprocess.Popen | None = None
        self.restarts = 0
        self.gave_up = False
        self.full_noted = False

    # ---------------------------------------------------------------------------- the worker
    def start_worker(self) -> None:
        (self.run_dir / F.ONLINE_DIR).mkdir(parents=True, exist_ok=True)
        env = dict(os.environ)
        env.pop(F.BASE_URL_ENV, None)
        if self.base_url is not None:
            env[F.BASE_URL_ENV] = self.base_url
        src = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = os.pathsep.join(p for p in (src, env.get("PYTHONPATH")) if p)
        with open(self.run_dir / F.WORKER_LOG, "ab") as log:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "vsfl.experiments.online_worker", str(self.run_dir), "--parent", str(os.getpid())],
                stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env)

    def stop_worker(self) -> None:
        process, self.process = self.process, None
        if process is not None:
            terminate(process, 15)

    @contextlib.contextmanager
    def companion(self, resume: bool) -> Iterator[OnlinePool]:
        """The worker, for as long as the loop runs."""
        self.start_worker()
        try:
            yield self
        finally:
            self.stop_worker()

    def _check_worker(self) -> None:
        if self.gave_up or self.process is None or self.process.poll() is None:
            return
        code = self.process.returncode
        if self.restarts >= MAX_RESTARTS:
            self.gave_up = True
            self.note(f"the online generator worker exited (code {code}) {self.restarts + 1} times without an "
                      f"accepted level in between; training goes on with the pool as it is (see {F.WORKER_LOG})")
            return
        self.restarts += 1
        self.note(f"the online generator worker exited (code {code}; last line of {F.WORKER_LOG}: "
                  f"{self._last_log_line()}); starting it again")
        self.start_worker()

    def _last_log_line(self) -> str:
        try:
            lines = (self.run_dir / F.WORKER_LOG).read_text(errors="replace").strip().splitlines()
        except OSError:
            return "none"
        return lines[-1][:200] if lines else "none"

    # ---------------------------------------------------------------------------- the pool
    def _rebuild(self, cs: OnlineVSFLState) -> None:
        """The host copy of the pool of a (restored or fresh) state: pool.json's levels, then
        those of the first `consumed` entries of levels.jsonl the rule adds."""
        count, consumed = int(np.asarray(cs.pool_count).reshape(-1)[0]), int(np.asarray(cs.consumed).reshape(-1)[0])
        self.levels = list(self.initial)
        self.hashes = {level.stable_hash() for level in self.initial}
        self.sources = [None] * len(self.initial)
        self.reader.poll()
        if len(self.reader.entries) < consumed:
            raise UserError(f"{self.run_dir / F.LEVELS_FILE} holds {len(self.reader.entries)} accepted levels, fewer "
                            f"than the {consumed} the checkpoint took up: the file was changed or lost")
        added, taken = take_up(self.reader.entries[:consumed], self.hashes, len(self.levels), self.settings.capacity)
        self._extend(added)
        if taken != consumed or len(self.levels) != count:
            raise UserError(f"the pool of the checkpoint ({count} levels) does not match pool.json and "
                            f"{F.LEVELS_FILE} ({len(self.levels)}): the run's files were changed")

    def _extend(self, added: list[F.AcceptedLevel]) -> None:
        for entry in added:
            self.levels.append(entry.level)
            self.sources.append({"entry": entry.entry, "examples_iteration": entry.record.get("examples_iteration"),
                                 "random_success": entry.record.get("random_success"),
                                 "attempt": entry.record.get("attempt")})

    def between_chunks(self, state: TrainState, iteration: int) -> TrainState:
        """The loop's hook (see the module docstring)."""
        cs = state.curriculum_state
        if self.levels is None:
            self._rebuild(jax.device_get(cs.replace(pool=None)))
        self._check_worker()
        self.reader.poll()
        consumed = int(np.asarray(cs.consumed).reshape(-1)[0])
        count = len(self.levels)
        added, taken = take_up(self.reader.entries[consumed:], self.hashes, count, self.settings.capacity)
        if added:
            self.restarts = 0
        if taken < len(self.reader.entries) - consumed and not self.full_noted:
            self.full_noted = True
            self.note(f"the online pool is full ({self.settings.capacity} levels); new levels wait in {F.LEVELS_FILE}")
        if taken:
            cs = self._insert(cs, added, count, consumed + taken)
            self._extend(added)
            self._record(iteration, added, count)
            state = state.replace(curriculum_state=cs)
        self._write_examples(jax.device_get((cs.buffer_indices, cs.success_rate, cs.weights)), iteration)
        return state

    def _insert(self, cs: OnlineVSFLState, added: list[F.AcceptedLevel], count: int, consumed: int) -> OnlineVSFLState:
        pool = cs.pool
        if added:
            new = stack([from_level(entry.level) for entry in added])
            pool = jax.tree.map(lambda x, n: x.at[:, count:count + len(added)].set(jnp.asarray(n, x.dtype)[None]),
                                pool, new)
        return cs.replace(pool=pool, pool_count=jnp.full_like(cs.pool_count, count + len(added)),
                          consumed=jnp.full_like(cs.consumed, consumed))

    def _record(self, iteration: int, added: list[F.AcceptedLevel], count: int) -> None:
        with open(self.run_dir / F.ADDED_FILE, "a") as f:
            f.writelines(json.dumps({"iteration": iteration, "index": count + offset, "level_hash": entry.level_hash,
                                    **self.sources[count + offset]}) + "\n" for offset, entry in enumerate(added))

    def _write_examples(self, buffer, iteration: int) -> None:
        """The examples file from the lanes' buffers (buffer_indices, success_rate, weights)."""
        indices, success, weights = (np.asarray(x).reshape(-1) for x in buffer)
        finished = weights > 0
        order = np.lexsort((np.abs(success - self.alpha), ~finished))
        chosen, seen = [], set()
        for i in order:
            index = int(indices[i])
            if index in seen or index >= len(self.levels):
                continue
            seen.add(index)
            chosen.append({"pool_index": index, "success": float(success[i]), "level_hash": self.levels[index].stable_hash(),
                           "level": self.levels[index].to_dict()})
            if len(chosen) >= self.settings.examples:
                break
        F.write_examples(self.run_dir / F.EXAMPLES_FILE, {
            "iteration": iteration, "alpha": self.alpha, "pool_size": len(self.levels),
            "capacity_left": self.settings.capacity - len(self.levels), "examples": chosen})
