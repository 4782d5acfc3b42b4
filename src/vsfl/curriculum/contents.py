"""What a curriculum's buffer holds at a moment: its levels (or pool indices) and their scores,
read off one lane's curriculum state on the host, for the record a run keeps of it
(`vsfl.experiments.buffer_log`).

| state        | methods           | held                                     | score              |
|--------------|-------------------|------------------------------------------|--------------------|
| `PLRState`   | plr, accel, v-plr, v-accel | the filled slots' levels        | the PLR score (`PLRConfig.score_function`), with each slot's staleness |
| `SFLState`   | sfl               | the valid top-K levels                   | learnability p (1 - p) |
| `VSFLState`  | v-sfl             | the buffer B's pool indices              | the weight p^alpha (1 - p)^(1 - alpha), with each level's success estimate p |
| other        | dr, v-uniform, fine-tuning | nothing (`contents_of` gives None) |                    |

Before its first fill (PLR: nothing inserted yet; SFL / V-SFL: before the first
re-evaluation) a buffer holds no level: `BufferContents.size` is 0.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np

from vsfl.curriculum.plr import PLRState
from vsfl.curriculum.sfl import SFLState
from vsfl.curriculum.vsfl import VSFLState
from vsfl.game.level_arrays import LevelArrays


@dataclasses.dataclass
class BufferContents:
    """One lane's buffer. `levels` (a LevelArrays batch [K]) or `pool_indices` (int [K]) says
    which levels; `scores` (float [K]) their scores, named `score_name`; `extra`: other per-level
    arrays [K] by name (e.g. "success", "staleness")."""

    score_name: str
    scores: np.ndarray
    levels: LevelArrays | None = None
    pool_indices: np.ndarray | None = None
    extra: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    @property
    def size(self) -> int:
        return int(self.scores.shape[0])


def _take(levels: LevelArrays, keep: np.ndarray) -> LevelArrays:
    return jax.tree.map(lambda x: np.asarray(x)[keep], levels)


def contents_of(state: Any, score_name: str = "score") -> BufferContents | None:
    """The contents of one lane's curriculum state (no lane axis), or None for a curriculum
    without a buffer. `score_name` names a PLR buffer's score (its config's score function)."""
    state = jax.device_get(state)
    if isinstance(state, PLRState):
        buffer = state.buffer
        keep = np.flatnonzero(np.asarray(buffer.filled))
        staleness = int(buffer.counter) - np.asarray(buffer.timestamps)[keep]
        return BufferContents(score_name=score_name, scores=np.asarray(buffer.scores, np.float64)[keep],
                              levels=_take(buffer.levels, keep), extra={"staleness": staleness.astype(np.int64)})
    if isinstance(state, SFLState):
        keep = np.flatnonzero(np.asarray(state.valid))
        return BufferContents(score_name="learnability", scores=np.asarray(state.learnability, np.float64)[keep],
                              levels=_take(state.levels, keep))
    if isinstance(state, VSFLState):
        if int(state.refreshes) == 0:
            empty = np.zeros(0)
            return BufferContents(score_name="weight", scores=empty, pool_indices=np.zeros(0, np.int64),
                                  extra={"success": empty})
        return BufferContents(score_name="weight", scores=np.asarray(state.weights, np.float64),
                              pool_indices=np.asarray(state.buffer_indices, np.int64),
                              extra={"success": np.asarray(state.success_rate, np.float64)})
    return None


def lane_state(states: Any, lane: int) -> Any:
    """Lane `lane` of a curriculum state with a leading lane axis."""
    return jax.tree.map(lambda x: np.asarray(x)[lane], states)
