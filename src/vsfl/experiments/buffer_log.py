"""The record of what a curriculum's buffer held over a training run, written at every zero-shot
evaluation (`runs.EvalHook`) into the run folder, for `vsfl view`:

* ``buffer.jsonl``: one line per evaluation and lane (seed): ``{"iteration", <lane labels>,
  "train_steps", "score_steps", "score": name, "size", "scores": [...], and either
  "pool_indices": [...] (V-SFL: positions in the run's pool.json) or "hashes": [...]
  (`Level.stable_hash` of each held level; PLR, ACCEL, SFL and their V- forms), plus per-level
  extras: "success" (V-SFL's estimates), "staleness" (PLR's)}``; scores rounded to 6
  significant digits;
* ``buffer_levels.jsonl``: each level named by a hash in buffer.jsonl, once, the first time it
  was held: ``{"iteration", "hash", "level": <I-PHYRE dict>}``.

What a buffer is, per method: `vsfl.curriculum.contents`. DR and V-Uniform keep none and write
neither file. Both files are truncated to the checkpoint on a resume like eval.jsonl (every line
has an "iteration"), so a resumed run writes the lines again as an uninterrupted one would.

Cost: the device-to-host copy of the curriculum state and, for level buffers, one
`to_level` + `stable_hash` per held level (a PLR buffer of 1000 levels: well under a second),
at each evaluation only.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np

from vsfl.curriculum.contents import contents_of, lane_state
from vsfl.game.level_arrays import unstack

BUFFER_FILE = "buffer.jsonl"
BUFFER_LEVELS_FILE = "buffer_levels.jsonl"
FILES = (BUFFER_FILE, BUFFER_LEVELS_FILE)
NO_BUFFER_METHODS = ("dr", "v-uniform")
"""Methods whose curriculum keeps no buffer (nothing is recorded)."""


def _rounded(values: np.ndarray) -> list[float | None]:
    return [float(f"{v:.6g}") if np.isfinite(v) else None for v in np.asarray(values, np.float64)]


class BufferLog:
    """Appends what each lane's buffer holds to `run_dir`'s buffer files (module docstring).

    `score_name` names a PLR buffer's score (`PLRConfig.score_function`)."""

    def __init__(self, run_dir: str | Path, lanes: Sequence[dict], score_name: str = "score"):
        self.run_dir = Path(run_dir)
        self.lanes = [dict(lane) for lane in lanes]
        self.score_name = score_name
        self._known: set[str] | None = None  # level hashes already in buffer_levels.jsonl

    def _load_known(self) -> set[str]:
        known: set[str] = set()
        path = self.run_dir / BUFFER_LEVELS_FILE
        if path.is_file():
            for line in path.read_text().splitlines():
                try:
                    known.add(json.loads(line)["hash"])
                except (json.JSONDecodeError, KeyError, TypeError):
                    continue
        return known

    def record(self, curriculum_state, iteration: int, progress: dict[str, Sequence[int]]) -> int:
        """Append one line per lane of `curriculum_state` (leading lane axis) at `iteration`;
        `progress`: per-lane step counters (train_steps, score_steps). Returns the lines written
        (0 for a curriculum without a buffer)."""
        if self._known is None:  # read after a resume has truncated the file
            self._known = self._load_known()
        host = jax.device_get(curriculum_state)
        lines, new_levels = [], []
        for i, lane in enumerate(self.lanes):
            contents = contents_of(lane_state(host, i), self.score_name)
            if contents is None:
                return 0
            line = {"iteration": int(iteration), **lane,
                    **{k: int(v[i]) for k, v in progress.items() if k in ("train_steps", "score_steps")},
                    "score": contents.score_name, "size": contents.size, "scores": _rounded(contents.scores)}
            if contents.pool_indices is not None:
                line["pool_indices"] = [int(v) for v in contents.pool_indices]
            else:
                levels = unstack(contents.levels) if contents.size else []
                hashes = [level.stable_hash() for level in levels]
                line["hashes"] = hashes
                for digest, level in zip(hashes, levels):
                    if digest not in self._known:
                        self._known.add(digest)
                        new_levels.append({"iteration": int(iteration), "hash": digest, "level": level.to_dict()})
            for name, values in contents.extra.items():
                line[name] = [int(v) for v in values] if np.issubdtype(values.dtype, np.integer) else _rounded(values)
            lines.append(line)
        # levels first: a line of buffer.jsonl never names a level the other file lacks
        with open(self.run_dir / BUFFER_LEVELS_FILE, "a") as f:
            f.writelines(json.dumps(entry) + "\n" for entry in new_levels)
        with open(self.run_dir / BUFFER_FILE, "a") as f:
            f.writelines(json.dumps(line) + "\n" for line in lines)
        return len(lines)
