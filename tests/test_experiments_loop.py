"""The host loop of `vsfl.experiments.loop` on a stand-in program (no env, compiles in seconds):
it runs until every lane has spent its training-iteration budget whatever the share of
iterations that train, freezes lanes that finish early, writes one metric line per active lane
and iteration (NaN as null), resumes to exactly the uninterrupted result, and passes the
iteration index unbatched (a `cond` on it stays a real branch under the vmap over lanes); a
resume passes over a damaged checkpoint, and a run whose weights go non-finite stops keeping its
last good checkpoint."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsfl.errors import UserError
from vsfl.experiments.loop import (
    METRICS_FILE,
    Program,
    TrainingDiverged,
    chunk_function,
    non_finite_problem,
    run_loop,
    truncate_jsonl,
)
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


def test_resume_falls_back_past_a_damaged_checkpoint_and_ends_as_the_uninterrupted_run(full_run, tmp_path):
    """Checkpoints 3 and 6, the newest garbled: the resume says so in one line, restarts from 3,
    keeps the damaged one aside and ends exactly as the run that was never interrupted."""
    full_dir, full_state, _, _ = full_run
    run_loop(PROGRAM, tmp_path, progress=False, stop_after_chunks=2)
    assert checkpoint.iterations(tmp_path) == [3, 6]
    damaged = max((p for p in (tmp_path / "checkpoints" / "6" / "state").rglob("*") if p.is_file()),
                  key=lambda p: p.stat().st_size)
    data = bytearray(damaged.read_bytes())
    data[: min(2000, len(data))] = bytes(min(2000, len(data)))
    damaged.write_bytes(bytes(data))
    notes, resumed_at = [], []
    state, finished = run_loop(PROGRAM, tmp_path, progress=False, resume=True, note=notes.append,
                               on_resume=resumed_at.append)
    assert finished and resumed_at == [3]
    name = damaged.relative_to(tmp_path / "checkpoints" / "6").as_posix()
    assert len(notes) == 1 and notes[0].startswith(f"checkpoint step 6 is damaged ({name}: checksum mismatch")
    assert "; resuming from step 3" in notes[0]
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(full_state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert (tmp_path / METRICS_FILE).read_text() == (full_dir / METRICS_FILE).read_text()
    assert (tmp_path / checkpoint.DAMAGED_DIR / "6").is_dir()
    assert checkpoint.verify(checkpoint.checkpoint_folder(tmp_path)) == "verified"


def diverging_step(state: TrainState, index):
    """`toy_step` whose parameter turns NaN from iteration index 3 on (the second chunk)."""
    state, metrics = toy_step(state, index)
    w = state.runner.params["w"]
    runner = state.runner.replace(params={"w": jnp.where(index >= 3, jnp.nan, w)})
    return state.replace(runner=runner), metrics


def test_a_run_whose_parameters_go_non_finite_stops_and_keeps_its_last_good_checkpoint(tmp_path):
    program = Program(config=CONFIG, lanes=PROGRAM.lanes, initial_state=initial_state, step=diverging_step)
    calls = []
    with pytest.raises(TrainingDiverged) as caught:
        run_loop(program, tmp_path, progress=False, on_chunk=lambda s, it, fin: calls.append(it))
    message = str(caught.value)
    assert "\n" not in message and isinstance(caught.value, UserError)
    assert "non-finite values in params/w" in message and "the last good checkpoint is step 3" in message
    assert calls == [0, 3]  # the hook (evaluation) never saw the NaN parameters
    assert checkpoint.iterations(tmp_path) == [3]
    assert checkpoint.verify(tmp_path / "checkpoints" / "3") == "verified"


def test_a_non_finite_training_loss_stops_the_run():
    """Only iterations that trained count: scoring iterations report NaN losses on purpose."""
    state = initial_state()
    counter = np.array([[1, 1, 2]] * 3)
    loss = np.array([[0.5, np.nan, 0.1]] * 3)  # iteration 2 only scored (counter unchanged): its NaN is fine
    metrics = {"losses/total": loss, "charts/train_iterations": counter, "active": np.ones((3, 3), bool)}
    assert non_finite_problem(state, metrics, [0, 0, 0], PROGRAM.lanes, 0) is None
    loss[1, 2] = np.inf
    problem = non_finite_problem(state, metrics, [0, 0, 0], PROGRAM.lanes, 0)
    assert problem == "losses/total is inf at iteration 3 of lane {'seed': 1}"


def test_checkpoint_cadence_keeps_the_last_chunk_and_a_resume_still_matches(full_run, tmp_path):
    full_dir, full_state, _, _ = full_run
    # a cadence longer than the run: only each call's last chunk is checkpointed
    _, finished = run_loop(PROGRAM, tmp_path, progress=False, stop_after_chunks=2, checkpoint_every_s=1e9)
    assert not finished and checkpoint.iterations(tmp_path) == [6]
    state, finished = run_loop(PROGRAM, tmp_path, progress=False, resume=True, checkpoint_every_s=1e9)
    # no checkpoint between the resumed call's start (6) and its last chunk
    assert finished and checkpoint.iterations(tmp_path) == [6, checkpoint.latest_iteration(full_dir)]
    np.testing.assert_array_equal(np.asarray(state.runner.params["w"]), np.asarray(full_state.runner.params["w"]))
    assert lines_of(tmp_path) == lines_of(full_dir)


def test_timing_file_counts_every_phase_and_a_resume_adds_to_it(tmp_path):
    from vsfl.experiments.timing import read_timing

    run_loop(PROGRAM, tmp_path, progress=False, stop_after_chunks=1, on_chunk=lambda s, it, fin: None)
    first = read_timing(tmp_path)
    assert first["counts"]["first_chunk"] == 1 and first["counts"]["chunks"] == 0
    assert first["counts"]["first_evaluation"] == 1 and first["counts"]["evaluation"] == 1  # iteration 0 and 3
    assert first["counts"]["checkpoints"] == 1 and first["counts"]["setup"] == 1
    assert first["total_s"] == pytest.approx(sum(first["seconds"].values()), abs=1e-3)
    run_loop(PROGRAM, tmp_path, progress=False, resume=True, on_chunk=lambda s, it, fin: None)
    second = read_timing(tmp_path)
    chunks = second["counts"]["first_chunk"] + second["counts"]["chunks"]
    assert second["counts"]["setup"] == 2 and second["counts"]["first_chunk"] == 2  # one per process
    assert chunks == checkpoint.latest_iteration(tmp_path) // CONFIG.iterations_per_chunk
    assert second["seconds"]["chunks"] >= first["seconds"]["chunks"]
