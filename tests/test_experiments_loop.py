"""The host loop of `vsfl.experiments.loop` on a stand-in program (no env, compiles in seconds):
it runs until every lane has spent its training-iteration budget whatever the share of
iterations that train, freezes lanes that finish early, writes one metric line per active lane
and iteration (NaN as null), resumes to exactly the uninterrupted result, and passes the
iteration index unbatched (a `cond` on it stays a real branch under the vmap over lanes)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsfl.errors import UserError
from vsfl.experiments.loop import METRICS_FILE, Program, chunk_function, run_loop, truncate_jsonl
from vsfl.ppo import checkpoint
from vsfl.ppo.config import PPOConfig
from vsfl.ppo.runner import Runner
from vsfl.ppo.train import TrainState

CONFIG = PPOConfig(num_envs=2, num_steps=2, num_minibatches=1, update_epochs=1, total_timesteps=4 * 5,
                   iterations_per_chunk=3)
"""5 training iterations of 4 steps per lane, 3 iterations per chunk."""
SEEDS = [0, 1, 2]


def toy_step(state: TrainState, index):
    """Trains with probability 0.5 (PLR⊥'s replay coin): +1 on the parameter and 4 training
    steps, else 4 scoring steps; `toy/on_index` comes from a cond on the unbatched index."""
    key, coin_key = jax.random.split(state.key)
    trains = jax.random.bernoulli(coin_key, 0.5)
    r = state.runner
    runner = r.replace(params={"w": r.params["w"] + trains.astype(jnp.float32)},
                       train_iterations=r.train_iterations + trains.astype(jnp.int32),
                       train_steps=r.train_steps + 4 * trains.astype(jnp.int32),
                       score_steps=r.score_steps + 4 * (~trains).astype(jnp.int32))
    on_index = jax.lax.cond(index % 3 == 0, lambda: jnp.float32(1.0), lambda: jnp.float32(0.0))
    metrics = {"toy/trained": trains.astype(jnp.float32), "toy/only_when_trained": jnp.where(trains, 1.0, jnp.nan),
               "toy/on_index": on_index}
    return TrainState(runner=runner, curriculum_state=None, key=key), metrics


def initial_state():
    zero = jnp.zeros(len(SEEDS), jnp.int32)
    runner = Runner(params={"w": jnp.zeros(len(SEEDS))}, opt_state=(), train_iterations=zero, train_steps=zero,
                    score_steps=zero, gradient_steps=zero)
    return TrainState(runner=runner, curriculum_state=None, key=jnp.stack([jax.random.PRNGKey(s) for s in SEEDS]))


PROGRAM = Program(config=CONFIG, lanes=[{"seed": s} for s in SEEDS], initial_state=initial_state, step=toy_step)


def lines_of(run_dir):
    return [json.loads(line) for line in (run_dir / METRICS_FILE).read_text().splitlines()]


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("full")
    calls = []
    state, finished = run_loop(PROGRAM, run_dir, progress=False,
                               on_chunk=lambda s, it, fin: calls.append((it, fin)))
    return run_dir, state, finished, calls


def test_every_lane_trains_exactly_its_budget(full_run):
    run_dir, state, finished, calls = full_run
    assert finished
    np.testing.assert_array_equal(np.asarray(state.runner.train_iterations), [5, 5, 5])
    np.testing.assert_array_equal(np.asarray(state.runner.params["w"]), [5.0, 5.0, 5.0])
    np.testing.assert_array_equal(np.asarray(state.runner.train_steps), [20, 20, 20])
    lines = lines_of(run_dir)
    for seed in SEEDS:
        mine = [line for line in lines if line["seed"] == seed]
        # one line per iteration until (and including) the lane's 5th training iteration
        assert [line["iteration"] for line in mine] == list(range(1, len(mine) + 1))
        assert sum(line["toy/trained"] for line in mine) == 5
        assert mine[-1]["toy/trained"] == 1.0 and mine[-1]["charts/train_iterations"] == 5
        assert mine[-1]["charts/score_steps"] == 4 * (len(mine) - 5)
        # NaN metrics are null; the index-driven cond fires on iterations 1, 4, 7, ... (index % 3 == 0)
        assert all(line["toy/only_when_trained"] is None for line in mine if line["toy/trained"] == 0.0)
        assert [line["toy/on_index"] for line in mine] == [1.0 if (line["iteration"] - 1) % 3 == 0 else 0.0
                                                             for line in mine]
    # the hook runs before the first chunk and after each one; the last call says finished
    assert calls[0] == (0, False) and calls[-1][1] and all(it % 3 == 0 for it, _ in calls)
    assert checkpoint.latest_iteration(run_dir) == calls[-1][0]


def test_resume_equals_the_uninterrupted_run(full_run, tmp_path):
    full_dir, full_state, _, _ = full_run
    _, finished = run_loop(PROGRAM, tmp_path, progress=False, stop_after_chunks=1)
    assert not finished and checkpoint.latest_iteration(tmp_path) == 3
    with open(tmp_path / METRICS_FILE, "a") as log:  # a line cut by a kill
        log.write('{"iteration": 4, "seed": 0, "toy/tr')
    state, finished = run_loop(PROGRAM, tmp_path, progress=False, resume=True)
    assert finished
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(full_state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert (tmp_path / METRICS_FILE).read_text() == (full_dir / METRICS_FILE).read_text()


def test_resume_and_fresh_start_refuse_the_wrong_folder(full_run, tmp_path):
    full_dir = full_run[0]
    with pytest.raises(UserError, match="nothing to resume"):
        run_loop(PROGRAM, tmp_path / "empty", progress=False, resume=True)
    with pytest.raises(UserError, match="already holds a run"):
        run_loop(PROGRAM, full_dir, progress=False)
    other = Program(config=CONFIG.replace(total_timesteps=4 * 6), lanes=PROGRAM.lanes, initial_state=initial_state,
                    step=toy_step)
    with pytest.raises(UserError, match="total_timesteps"):
        run_loop(other, full_dir, progress=False, resume=True)


def test_the_iteration_index_stays_unbatched_under_the_lane_vmap():
    """A cond on the index alone must stay a `cond` in the chunk's jaxpr (a batched predicate
    would turn it into a select that computes both branches)."""
    jaxpr = jax.make_jaxpr(chunk_function(PROGRAM, devices=1))(initial_state(), jnp.int32(0))

    def primitives(jaxpr):
        for eqn in jaxpr.eqns:
            yield eqn.primitive.name
            for value in eqn.params.values():
                for sub in value if isinstance(value, (list, tuple)) else [value]:
                    if hasattr(sub, "jaxpr"):
                        yield from primitives(sub.jaxpr if hasattr(sub.jaxpr, "eqns") else sub.jaxpr.jaxpr)
                    elif hasattr(sub, "eqns"):
                        yield from primitives(sub)

    names = list(primitives(jaxpr.jaxpr))
    assert "cond" in names


def test_truncate_keeps_lines_up_to_the_checkpoint(tmp_path):
    path = tmp_path / "x.jsonl"
    path.write_text('{"iteration": 1}\n{"iteration": 4}\n{"iteration": 2}\n{"iter')
    truncate_jsonl(path, 2)
    assert path.read_text() == '{"iteration": 1}\n{"iteration": 2}\n'


def test_lanes_one_after_another_give_the_same_run_and_resume_exactly(full_run, tmp_path):
    """`lane_mode="map"` (lax.map over lanes): same result as the vmap for this exact stand-in,
    and a split run resumes to it."""
    _, full_state, _, _ = full_run
    mapped = Program(config=CONFIG, lanes=PROGRAM.lanes, initial_state=initial_state, step=toy_step, lane_mode="map")
    run_loop(mapped, tmp_path, progress=False, stop_after_chunks=1)
    state, finished = run_loop(mapped, tmp_path, progress=False, resume=True)
    assert finished
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(full_state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    bad = Program(config=CONFIG, lanes=PROGRAM.lanes, initial_state=initial_state, step=toy_step, lane_mode="scan")
    with pytest.raises(UserError, match="unknown lane mode"):
        chunk_function(bad, devices=1)
