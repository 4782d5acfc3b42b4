"""What a curriculum's buffer holds (`vsfl.curriculum.contents`) and the run's record of it
(`vsfl.experiments.buffer_log`), on buffers filled by hand: which levels, their scores and
staleness, pool indices, lanes, and each held level written once across records and resumes."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsfl.curriculum import buffer as B
from vsfl.curriculum.contents import contents_of
from vsfl.curriculum.dr import DRState
from vsfl.curriculum.plr import PLRState
from vsfl.curriculum.sfl import SFLState
from vsfl.curriculum.vsfl import VSFLState
from vsfl.experiments.buffer_log import BUFFER_FILE, BUFFER_LEVELS_FILE, BufferLog
from vsfl.game.builtin import template
from vsfl.game.level_arrays import from_level, stack, to_level, unstack

TEMPLATE = from_level(template())


def level(i: float):
    """A distinct level per `i` (the template with its ball moved right by i pixels)."""
    return TEMPLATE.replace(ball=np.asarray(TEMPLATE.ball) + np.array([i, 0, 0], np.float32))


def plr_state(scores, capacity=5) -> PLRState:
    """A buffer as `B.insert` leaves it after inserting level(0), level(1), ... with `scores`
    into an empty one: slot i filled, stamped i + 1, the clock at len(scores); the other slots
    empty (zeros)."""
    n = len(scores)
    empty = B.empty_buffer(TEMPLATE, capacity)
    levels = jax.tree.map(lambda full, part: np.concatenate([np.asarray(part), np.asarray(full)[n:]]),
                          empty.levels, stack([level(i) for i in range(n)]))
    buffer = empty.replace(levels=levels, scores=np.array(list(scores) + [0.0] * (capacity - n), np.float32),
                           timestamps=np.array(list(range(1, n + 1)) + [0] * (capacity - n), np.int32),
                           filled=np.arange(capacity) < n, counter=np.asarray(n, np.int32))
    return PLRState(buffer=buffer, iteration=jnp.asarray(7), replays=jnp.asarray(2))


def lanes(*states):
    """States stacked on a leading lane axis."""
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *states)


def read(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_plr_contents_are_the_filled_slots_with_score_and_staleness():
    contents = contents_of(plr_state([0.1, 0.5, 0.3]), "positive_value_loss")
    assert contents.size == 3 and contents.score_name == "positive_value_loss"
    np.testing.assert_allclose(contents.scores, [0.1, 0.5, 0.3], rtol=1e-6)
    # three inserts tick the clock to 3 and stamp slots 1, 2, 3: staleness 2, 1, 0
    assert contents.extra["staleness"].tolist() == [2, 1, 0]
    held = unstack(contents.levels)
    assert held == [to_level(level(i)) for i in range(3)] and contents.pool_indices is None


def test_sfl_contents_are_the_valid_top_k_and_vsfl_the_pool_indices():
    sfl = SFLState(levels=stack([level(0), level(1), level(2)]), learnability=jnp.asarray([0.25, 0.0, 0.16]),
                   valid=jnp.asarray([True, False, True]), iteration=jnp.asarray(4), refreshes=jnp.asarray(1))
    contents = contents_of(sfl)
    assert contents.score_name == "learnability" and contents.size == 2
    np.testing.assert_allclose(contents.scores, [0.25, 0.16], rtol=1e-6)
    assert to_level(jax.tree.map(lambda x: x[1], contents.levels)) == to_level(level(2))
    vsfl = VSFLState(buffer_indices=jnp.asarray([4, 0, 9]), weights=jnp.asarray([0.5, 0.0, 0.2]),
                     success_rate=jnp.asarray([0.3, 1.0, 0.05]), iteration=jnp.asarray(11), refreshes=jnp.asarray(2))
    contents = contents_of(vsfl)
    assert contents.score_name == "weight" and contents.pool_indices.tolist() == [4, 0, 9] and contents.levels is None
    np.testing.assert_allclose(contents.extra["success"], [0.3, 1.0, 0.05], rtol=1e-6)
    assert contents_of(vsfl.replace(refreshes=jnp.asarray(0))).size == 0  # before the first re-evaluation
    assert contents_of(DRState(iteration=jnp.asarray(3))) is None and contents_of(None) is None


def test_record_writes_one_line_per_lane_and_each_level_once(tmp_path):
    log = BufferLog(tmp_path, [{"seed": 0}, {"seed": 1}], "positive_value_loss")
    state = lanes(plr_state([0.1, 0.5, 0.3]), plr_state([0.9, 0.2]))
    progress = {"train_steps": [256, 256], "score_steps": [64, 96], "train_iterations": [1, 1]}
    assert log.record(state, 2, progress) == 2
    lines = read(tmp_path / BUFFER_FILE)
    assert [(r["iteration"], r["seed"], r["size"]) for r in lines] == [(2, 0, 3), (2, 1, 2)]
    assert lines[1]["train_steps"] == 256 and lines[1]["score_steps"] == 96 and "train_iterations" not in lines[1]
    assert lines[0]["scores"] == [0.1, 0.5, 0.3] and lines[0]["staleness"] == [2, 1, 0]
    digests = [to_level(level(i)).stable_hash() for i in range(3)]
    assert lines[0]["hashes"] == digests and lines[1]["hashes"] == digests[:2]
    held = read(tmp_path / BUFFER_LEVELS_FILE)
    assert [h["hash"] for h in held] == digests and all(h["iteration"] == 2 for h in held)
    assert held[0]["level"] == to_level(level(0)).to_dict()
    # later records, and a new log on the folder (a resumed run), name the levels again but store them once
    log.record(state, 4, progress)
    BufferLog(tmp_path, [{"seed": 0}, {"seed": 1}]).record(lanes(plr_state([0.1, 0.5, 0.3, 0.7]),
                                                                 plr_state([0.9])), 6, progress)
    held = read(tmp_path / BUFFER_LEVELS_FILE)
    assert [h["hash"] for h in held] == [*digests, to_level(level(3)).stable_hash()]
    assert held[-1]["iteration"] == 6 and len(read(tmp_path / BUFFER_FILE)) == 6


def test_a_curriculum_without_a_buffer_records_nothing(tmp_path):
    log = BufferLog(tmp_path, [{"seed": 0}])
    assert log.record(lanes(DRState(iteration=jnp.asarray(1))), 0, {"train_steps": [0]}) == 0
    assert not (tmp_path / BUFFER_FILE).exists()


@pytest.mark.parametrize("score", [float("nan"), float("inf")])
def test_non_finite_scores_are_written_as_null(tmp_path, score):
    vsfl = VSFLState(buffer_indices=jnp.asarray([1, 2]), weights=jnp.asarray([score, 0.25]),
                     success_rate=jnp.asarray([0.5, 0.5]), iteration=jnp.asarray(3), refreshes=jnp.asarray(1))
    BufferLog(tmp_path, [{"seed": 0}]).record(lanes(vsfl), 3, {"train_steps": [10]})
    (line,) = read(tmp_path / BUFFER_FILE)
    assert line["scores"] == [None, 0.25] and line["pool_indices"] == [1, 2]
    assert not (tmp_path / BUFFER_LEVELS_FILE).read_text()  # pool indices name no level of their own
