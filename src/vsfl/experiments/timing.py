"""Where a run's wall time goes: `RunTiming`, written to RUN_DIR/timing.json after every chunk.

Phases (seconds, summed over every process that worked on the run, so a resumed run adds up):

* `setup`: building the program and the initial or resumed state, before the first chunk;
* `first_chunk`: the first chunk of each process (it includes compiling the chunk program);
* `chunks`: every later chunk (rollouts, scoring and PPO updates, all inside one jitted call);
* `first_evaluation` / `evaluation`: the on-chunk hook (zero-shot evaluation); its first call
  in each process apart, since that one compiles the evaluator (on a resume, where the first
  call is often not due, the compile lands in `evaluation`);
* `checkpoints`: writing checkpoints (orbax save, manifest);
* `host`: the rest of the loop on the host (metric lines, checks, progress bar).

`vsfl bench run` reads this file to put a whole run beside its PPO updates alone.
"""

from __future__ import annotations

import json
import time
from contextlib import contextmanager
from pathlib import Path

TIMING_FILE = "timing.json"
PHASES = ("setup", "first_chunk", "chunks", "first_evaluation", "evaluation", "checkpoints", "host")


class RunTiming:
    """Accumulates wall seconds per phase (`PHASES`) and counts; `save()` writes them."""

    def __init__(self, run_dir: str | Path | None, resume: bool = False):
        self.path = None if run_dir is None else Path(run_dir) / TIMING_FILE
        self.seconds = dict.fromkeys(PHASES, 0.0)
        self.counts = dict.fromkeys(PHASES, 0)
        if resume and self.path is not None and self.path.is_file():
            try:
                stored = json.loads(self.path.read_text())
                for phase in PHASES:
                    self.seconds[phase] = float(stored["seconds"].get(phase, 0.0))
                    self.counts[phase] = int(stored["counts"].get(phase, 0))
            except (OSError, ValueError, KeyError, TypeError, AttributeError):
                pass  # a damaged timing file only loses the figures of earlier processes
        self._started = time.perf_counter()

    def add(self, phase: str, seconds: float) -> None:
        self.seconds[phase] += seconds
        self.counts[phase] += 1

    @contextmanager
    def phase(self, name: str):
        """Time the block as `name`."""
        started = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - started)

    def total(self) -> float:
        return sum(self.seconds.values())

    def to_json(self) -> dict:
        return {"seconds": {k: round(v, 4) for k, v in self.seconds.items()}, "counts": dict(self.counts),
                "total_s": round(self.total(), 4)}

    def save(self) -> None:
        if self.path is not None and self.path.parent.is_dir():
            tmp = self.path.with_suffix(".tmp")
            tmp.write_text(json.dumps(self.to_json(), indent=1) + "\n")
            tmp.replace(self.path)


def read_timing(run_dir: str | Path) -> dict | None:
    """The timing.json of a run folder, or None when it has none (runs before this file)."""
    path = Path(run_dir) / TIMING_FILE
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


__all__ = ["PHASES", "TIMING_FILE", "RunTiming", "read_timing"]
