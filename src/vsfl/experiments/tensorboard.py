"""TensorBoard event files of a run, derived from its JSONL logs (optional: the `tensorboard`
extra, tensorboardX).

    vsfl train ... --tensorboard             # live: event files follow the logs chunk by chunk
    vsfl tensorboard RUN_DIR [RUN_DIR ...]   # after the fact, for any run folder
    tensorboard --logdir RUN_DIR/tensorboard

`metrics.jsonl` and `eval.jsonl` stay the record; the event files are a view of them. Each lane
(seed, or seed and level of a single-task fine-tuning run) gets its own folder
`RUN_DIR/tensorboard/seed-0[-level-3]`; every numeric key with a namespace (`losses/...`,
`charts/...`, `curriculum/...`, `eval/<set>/success`) is a scalar at step = the line's
iteration. Per-level lists are left out. A `TensorBoardLog` rewrites the folder from the logs
on its first update (so a resumed run never shows the lines its resume discarded) and then
appends only the new complete lines.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

from vsfl.errors import UserError
from vsfl.experiments.evaluate import EVAL_FILE
from vsfl.experiments.loop import METRICS_FILE

TENSORBOARD_DIR = "tensorboard"
"""Folder of the event files inside a run folder."""

NOT_LANE_KEYS = frozenset({"iteration", "train_steps", "score_steps", "episodes", "greedy"})
"""Top-level keys of a log line that are neither a lane label nor a scalar."""


def _summary_writer_type():
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        raise UserError("TensorBoard logs need tensorboardX: pip install 'vsfl[tensorboard]'") from None
    return SummaryWriter


def lane_name(line: dict) -> str:
    """'seed-0', or 'seed-0-level-3': the line's lane label keys (no '/', not NOT_LANE_KEYS)."""
    parts = [f"{k}-{line[k]}" for k in sorted(line) if "/" not in k and k not in NOT_LANE_KEYS]
    return "-".join(parts) or "run"


def scalars(line: dict) -> dict[str, float]:
    """The namespaced finite numbers of a log line (bools, lists and nulls left out)."""
    out = {}
    for key, value in line.items():
        if "/" in key and isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            out[key] = float(value)
    return out


class TensorBoardLog:
    """Follows a run folder's `metrics.jsonl` and `eval.jsonl` into event files (see the module
    docstring). `update()` after each chunk; `close()` at the end."""

    def __init__(self, run_dir: str | Path):
        self.run_dir = Path(run_dir)
        self.root = self.run_dir / TENSORBOARD_DIR
        self._writer_type = _summary_writer_type()
        self._writers: dict[str, object] = {}
        self._offsets: dict[str, int] | None = None

    def _writer(self, lane: str):
        if lane not in self._writers:
            self._writers[lane] = self._writer_type(logdir=str(self.root / lane), flush_secs=30)
        return self._writers[lane]

    def update(self) -> int:
        """Write the complete log lines not yet written; returns how many."""
        if self._offsets is None:
            shutil.rmtree(self.root, ignore_errors=True)
            self._offsets = {METRICS_FILE: 0, EVAL_FILE: 0}
        written = 0
        for name in self._offsets:
            path = self.run_dir / name
            if not path.is_file():
                continue
            with open(path, "rb") as f:
                f.seek(self._offsets[name])
                data = f.read()
            complete = data[: data.rfind(b"\n") + 1]  # a line still being written waits
            self._offsets[name] += len(complete)
            for raw in complete.decode().splitlines():
                if not raw.strip():
                    continue
                line = json.loads(raw)
                writer = self._writer(lane_name(line))
                for key, value in scalars(line).items():
                    writer.add_scalar(key, value, global_step=int(line["iteration"]))
                written += 1
        for writer in self._writers.values():
            writer.flush()
        return written

    def close(self) -> None:
        for writer in self._writers.values():
            writer.close()
        self._writers.clear()


def export_run(run_dir: str | Path) -> tuple[Path, int]:
    """Event files for every line of a run folder's logs; returns (their folder, lines written).
    Raises `UserError` for a folder without logs."""
    run_dir = Path(run_dir)
    if not (run_dir / METRICS_FILE).is_file():
        raise UserError(f"{run_dir}: not a run folder (no {METRICS_FILE})")
    log = TensorBoardLog(run_dir)
    try:
        count = log.update()
    finally:
        log.close()
    return log.root, count



def following(hook, run_dir: str | Path, enabled: bool):
    """(on_chunk, log): `hook` (None: no hook) followed by a `TensorBoardLog` update when
    `enabled` (the log is None otherwise). Checks that tensorboardX is installed before anything runs."""
    if not enabled:
        return hook, None
    log = TensorBoardLog(run_dir)

    def on_chunk(state, iteration: int, finished: bool) -> None:
        if hook is not None:
            hook(state, iteration, finished)
        log.update()

    return on_chunk, log


__all__ = ["TENSORBOARD_DIR", "TensorBoardLog", "export_run", "following", "lane_name", "scalars"]
