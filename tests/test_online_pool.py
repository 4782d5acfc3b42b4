"""Online V-SFL's growing pool: the jitted step draws only the first `pool_count` levels; the
trainer's hook appends the accepted levels (in file order, each once, none past capacity)
without changing a shape, so the step is not compiled again; a resumed trainer rebuilds the
same pool from the files and refuses files that do not match the checkpoint."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsfl.curriculum.config import VSFLConfig
from vsfl.curriculum.registry import make_curriculum
from vsfl.curriculum.types import Callbacks, LevelScores
from vsfl.curriculum.vsfl import subsample_indices
from vsfl.errors import UserError
from vsfl.experiments import online_files as F
from vsfl.experiments.online import OnlinePool, take_up
from vsfl.game.builtin import template
from vsfl.game.level import Level
from vsfl.game.level_arrays import from_level, stack
from vsfl.generators.vlm.pool import PoolWriter
from vsfl.ppo.train import TrainState

NUM_ENVS = 64
INITIAL = 6
CAPACITY = 10


def level(x: float) -> Level:
    return Level.from_dict({**template().to_dict(), "ball": [[x, 120, 20]]})


INITIAL_LEVELS = [level(100 + 10 * i) for i in range(INITIAL)]


def rollout_and_score(runner, key, levels, train, resample=None):
    x = levels.ball[:, 0]
    scores = LevelScores(positive_value_loss=x, l1_value_loss=x, max_mc=x, success_rate=jnp.full_like(x, 0.3),
                         episodes_finished=jnp.ones(x.shape, jnp.int32), mean_return=x)
    return {"trained_x": x}, scores, {}


def estimate_success(runner, key, levels):
    x = levels.ball[:, 0]
    return runner, jnp.clip((x - 100) / 400, 0, 1), jnp.ones(x.shape, jnp.int32)


CALLBACKS = Callbacks(rollout_and_score=rollout_and_score, estimate_success=estimate_success, num_envs=NUM_ENVS)


def online_curriculum():
    config = VSFLConfig(update_interval=1, subsample_size=4, uniform_prob=1.0)  # every draw uniform over the pool
    return make_curriculum("v-sfl", config, pool=stack([from_level(lv) for lv in INITIAL_LEVELS]),
                           pool_capacity=CAPACITY)


def accept(writer: PoolWriter, levels: list[Level], start: int = 0) -> None:
    for attempt, lv in enumerate(levels, start=start):
        writer.add({"attempt": attempt, "status": "accepted", "level": lv.to_dict(), "level_hash": lv.stable_hash(),
                    "examples_iteration": 2 * attempt})


def online_pool(run_dir) -> OnlinePool:
    settings = F.OnlineSettings(base_url=None, model=None, capacity=CAPACITY, examples=2)
    return OnlinePool(run_dir, settings, INITIAL_LEVELS, alpha=0.3, base_url=None, note=lambda m: None)


def test_subsamples_are_distinct_and_inside_the_pool():
    for count in (4, 5, 9, 16):
        for seed in range(5):
            picks = np.asarray(subsample_indices(jax.random.PRNGKey(seed), jnp.asarray(count), 16, 4))
            assert len(set(picks.tolist())) == 4 and picks.max() < count


def test_the_pool_grows_between_chunks_without_recompiling(tmp_path):
    curriculum = online_curriculum()
    step = jax.jit(jax.vmap(lambda cs, key: curriculum.step(cs, None, key, CALLBACKS, iteration=jnp.int32(0))))
    cs = jax.vmap(curriculum.init)(jax.random.split(jax.random.PRNGKey(0), 1))
    state = TrainState(runner=None, curriculum_state=cs, key=jax.random.split(jax.random.PRNGKey(1), 1))

    def advance(state, seed):
        cs, runner, metrics = step(state.curriculum_state, jax.random.split(jax.random.PRNGKey(seed), 1))
        return state.replace(curriculum_state=cs), set(np.asarray(runner["trained_x"]).reshape(-1).tolist()), metrics

    state, drawn, metrics = advance(state, 0)
    assert drawn <= {100.0 + 10 * i for i in range(INITIAL)}
    assert float(metrics["curriculum/vsfl_pool_size"][0]) == INITIAL

    pool = online_pool(tmp_path)
    (tmp_path / F.ONLINE_DIR).mkdir()
    new = [level(300), INITIAL_LEVELS[2], level(310), level(320), level(330), level(340), level(350)]
    with PoolWriter(tmp_path / F.LEVELS_FILE, tmp_path / F.ATTEMPTS_FILE, checksum=True) as writer:
        accept(writer, new)
        with open(tmp_path / F.LEVELS_FILE, "a") as f:
            f.write('{"status": "accepted", "level": {"ba')  # a torn last line: not taken
    state = pool.between_chunks(state, 2)
    cs = state.curriculum_state
    # the pool's copy of INITIAL_LEVELS[2] is taken up but not added; the pool fills to capacity; the rest wait
    assert int(cs.pool_count[0]) == CAPACITY and int(cs.consumed[0]) == 5
    assert [lv.balls[0][0] for lv in pool.levels[INITIAL:]] == [300.0, 310.0, 320.0, 330.0]
    assert np.asarray(cs.pool.ball)[0, INITIAL:, 0].tolist() == [300.0, 310.0, 320.0, 330.0]
    added = [json.loads(line) for line in (tmp_path / F.ADDED_FILE).read_text().splitlines()]
    assert [(a["iteration"], a["index"], a["entry"], a["examples_iteration"]) for a in added] == [
        (2, 6, 0, 0), (2, 7, 2, 4), (2, 8, 3, 6), (2, 9, 4, 8)]
    _, drawn, metrics = advance(state, 1)
    assert drawn & {300.0, 310.0, 320.0, 330.0} and not drawn & {340.0, 350.0}
    assert float(metrics["curriculum/vsfl_pool_size"][0]) == CAPACITY
    assert step._cache_size() == 1  # the same shapes and dtypes: compiled once
    examples = F.read_examples(tmp_path / F.EXAMPLES_FILE)
    assert examples["iteration"] == 2 and examples["capacity_left"] == 0 and len(examples["examples"]) == 2
    buffer = dict(zip(np.asarray(cs.buffer_indices).reshape(-1).tolist(), np.asarray(cs.success_rate).reshape(-1)))
    nearest = sorted(buffer, key=lambda i: abs(buffer[i] - 0.3))[:2]
    assert [e["pool_index"] for e in examples["examples"]] == nearest  # the buffer's levels nearest alpha

    # a resumed trainer rebuilds the same pool from pool.json's levels and the files
    again = online_pool(tmp_path)
    state_again = again.between_chunks(state, 4)
    assert [lv.stable_hash() for lv in again.levels] == [lv.stable_hash() for lv in pool.levels]
    assert int(state_again.curriculum_state.consumed[0]) == 5  # still full: nothing more taken up
    # ... and refuses files that do not match the checkpoint
    wrong = state.replace(curriculum_state=cs.replace(pool_count=cs.pool_count - 1))
    with pytest.raises(UserError, match="does not match"):
        online_pool(tmp_path).between_chunks(wrong, 4)
    (tmp_path / F.LEVELS_FILE).write_text("")
    with pytest.raises(UserError, match="fewer than the 5 the checkpoint took up"):
        online_pool(tmp_path).between_chunks(state, 4)


def test_take_up_rule():
    entries = [F.AcceptedLevel(i, lv, lv.stable_hash(), {}) for i, lv in enumerate([level(300), INITIAL_LEVELS[0],
                                                                                     level(310), level(320)])]
    hashes = {lv.stable_hash() for lv in INITIAL_LEVELS}
    added, taken = take_up(entries, set(hashes), INITIAL, capacity=INITIAL + 2)
    assert [e.entry for e in added] == [0, 2] and taken == 3
    added, taken = take_up(entries, set(hashes), INITIAL, capacity=100)
    assert [e.entry for e in added] == [0, 2, 3] and taken == 4
