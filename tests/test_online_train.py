"""`vsfl train --method v-sfl --online` through the real entry point (subprocesses), its worker
talking to a real OpenAI-compatible server on loopback with scripted replies: the pool grows
while training and every added level records the policy iteration whose examples prompted it;
a kill -9 of the worker (the trainer starts another) and of the trainer (the worker dies with
it; the same command resumes) loses no accepted level and adds none twice.

Tiny preset, XLA's cheapest optimisation level and a persistent compilation cache shared by the
trainer and its workers, as tests/test_cli_checkpoints.py does."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from cli_subprocess import VSFL
from vlm_http_server import Answer, FakeOpenAIServer

from vsfl.experiments import online_files as F
from vsfl.experiments import train_run
from vsfl.game.level_arrays import unstack
from vsfl.ppo import checkpoint

pytestmark = pytest.mark.slow

BLOCKS = [[[[100, 150], [330, 200]], 1], [[[160, 100], [160, 130]], 1],
          [[[100, 400], [250, 400]], 0], [[[350, 400], [500, 400]], 0]]
INITIAL = 1001  # the shipped default pool
REPO = Path(__file__).resolve().parents[1]


def distinct_levels(number: int, body: dict) -> Answer:
    """Request n: the template's first blocks with the ball at x = 130 + n (the random policy
    solves these about half of the time: inside the acceptance band)."""
    config = {"block": BLOCKS, "ball": [[130 + number % 200, 120, 20]]}
    return Answer(text=f"<think>shift</think><description>ball at {130 + number}</description>"
                       f"<new_game_config>{json.dumps(config)}</new_game_config>")


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    cache = tmp_path_factory.mktemp("jax-cache")
    return dict(os.environ, PYTHONPATH=str(REPO / "src"), PYTHONWARNINGS="ignore", COLUMNS="200",
                TF_CPP_MIN_LOG_LEVEL="3",
                XLA_FLAGS="--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true",
                JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")


@pytest.fixture(scope="module")
def server():
    with FakeOpenAIServer(distinct_levels) as s:
        yield s


def train_args(out: Path, server: FakeOpenAIServer, steps: int) -> list[str]:
    return ["train", "--method", "v-sfl", "--preset", "tiny", "--steps", str(steps), "--eval-suites", "none",
            "--out", str(out), "--quiet", "--online", "--base-url", server.base_url, "--model", "fake-model",
            "--api-key-env", ""]


def wait_for(condition, what: str, timeout: float = 600.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"gave up waiting for {what}")
        time.sleep(0.2)


def lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def final_pool(run_dir: Path):
    """(pool_count, consumed, hashes of the pool's levels) of the newest checkpoint, lane 0."""
    spec, pool = train_run.load_run(run_dir)
    program = train_run.make_program(spec, pool)
    state, _, _, _ = checkpoint.resume_from(run_dir, checkpoint.abstract_of(program.initial_state()))
    cs = jax.device_get(state.curriculum_state)
    count, consumed = int(np.asarray(cs.pool_count)[0]), int(np.asarray(cs.consumed)[0])
    levels = unstack(jax.tree.map(lambda x: np.asarray(x)[0, :count], cs.pool))
    return count, consumed, [level.stable_hash() for level in levels]


def check_pool(run_dir: Path) -> tuple[list, list]:
    """The invariants of a finished online run: the pool is the initial pool and then the first
    `consumed` entries of levels.jsonl, in order, each once; online_pool.jsonl lists exactly
    the added ones. Returns (entries, added lines)."""
    entries = F.AcceptedLevels(run_dir / F.LEVELS_FILE).poll()
    count, consumed, hashes = final_pool(run_dir)
    added = lines(run_dir / F.ADDED_FILE)
    assert count == INITIAL + consumed == INITIAL + len(added)
    assert hashes[INITIAL:] == [e.level_hash for e in entries[:consumed]] == [a["level_hash"] for a in added]
    assert len(set(hashes)) == len(hashes)
    assert [a["index"] for a in added] == list(range(INITIAL, count))
    for line, entry in zip(added, entries, strict=False):
        assert line["examples_iteration"] == entry.record["examples_iteration"] <= line["iteration"]
    return entries, added


def test_the_pool_grows_with_levels_that_record_the_iteration_of_their_examples(env, server, tmp_path):
    out = tmp_path / "run"
    args = train_args(out, server, steps=8 * 32 * 6)  # 3 chunks of 2 iterations
    first = subprocess.run(check=False, args=[*VSFL, *args, "--stop-after-chunks", "1"], env=env, capture_output=True, text=True,
                           timeout=900)
    assert first.returncode == 0, first.stderr
    assert F.read_examples(out / F.EXAMPLES_FILE)["iteration"] == 2
    before = len(F.AcceptedLevels(out / F.LEVELS_FILE).poll())
    # the worker alone, between the two parts of the run: its levels answer the examples of iteration 2
    worker = subprocess.run(check=False, args=[sys.executable, "-m", "vsfl.experiments.online_worker", str(out), "--max-attempts", "3"],
                            env=dict(env, **{F.BASE_URL_ENV: server.base_url}), capture_output=True, text=True,
                            timeout=600)
    assert worker.returncode == 0, worker.stderr
    entries = F.AcceptedLevels(out / F.LEVELS_FILE).poll()
    assert len(entries) == before + 3
    assert all(e.record["examples_iteration"] == 2 for e in entries[before:])
    second = subprocess.run(check=False, args=[*VSFL, *args], env=env, capture_output=True, text=True, timeout=900)
    assert second.returncode == 0, second.stderr
    entries, added = check_pool(out)
    assert len(added) >= before + 3
    assert {a["examples_iteration"] for a in added[before:before + 3]} == {2}
    sizes = [m["curriculum/vsfl_pool_size"] for m in lines(out / "metrics.jsonl")]
    assert sizes == sorted(sizes) and sizes[0] == INITIAL and sizes[-1] > INITIAL
    run = json.loads((out / "run.json").read_text())
    assert run["online"]["base_url"] == server.base_url and run["online"]["variant"] == "online-think"
    prompt = server.requests[-1]["messages"][0]["content"]
    assert "The current agent solves it in" in prompt and "Game name: learnable_1" in prompt


def worker_pids(run_dir: Path) -> list[int]:
    text = (run_dir / F.WORKER_LOG).read_text() if (run_dir / F.WORKER_LOG).exists() else ""
    return [int(pid) for pid in re.findall(r"worker (\d+) started", text)]


def gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    with open(f"/proc/{pid}/stat") as f:  # a zombie is gone too
        return f.read().split(") ")[1].startswith("Z")


def test_kill_9_of_the_worker_and_of_the_trainer_loses_no_level_and_duplicates_none(env, server, tmp_path):
    out = tmp_path / "run"
    args = train_args(out, server, steps=8 * 32 * 80)
    with open(tmp_path / "trainer.err", "w") as log:
        trainer = subprocess.Popen([*VSFL, *args], env=env, stdout=subprocess.DEVNULL, stderr=log, text=True)
    try:
        wait_for(lambda: lines(out / F.ADDED_FILE), "the first level added to the pool")
        (first_worker,) = worker_pids(out)
        os.kill(first_worker, signal.SIGKILL)
        wait_for(lambda: len(worker_pids(out)) == 2, "the trainer to start another worker")
        second_worker = worker_pids(out)[1]
        taken = len(lines(out / F.ADDED_FILE))
        wait_for(lambda: len(lines(out / F.ADDED_FILE)) > taken, "a level of the second worker")
        assert trainer.poll() is None, "the run ended before the kills: give it more steps"
        os.kill(trainer.pid, signal.SIGKILL)
        trainer.wait()
        wait_for(lambda: gone(second_worker), "the worker to die with the trainer", timeout=60)
    finally:
        if trainer.poll() is None:
            trainer.kill()
    assert "the online generator worker exited" in (tmp_path / "trainer.err").read_text()
    before = [e.level_hash for e in F.AcceptedLevels(out / F.LEVELS_FILE).poll()]
    resumed = subprocess.run(check=False, args=[*VSFL, *args], env=env, capture_output=True, text=True, timeout=1200)
    assert resumed.returncode == 0, resumed.stderr
    assert "resuming it" in resumed.stderr
    _, added = check_pool(out)
    assert set(before) <= {a["level_hash"] for a in added}  # nothing accepted before the kill is lost


def test_a_dead_model_server_never_stops_training(env, tmp_path):
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    out = tmp_path / "run"
    args = ["train", "--method", "v-sfl", "--preset", "tiny", "--steps", str(8 * 32 * 8), "--eval-suites", "none",
            "--out", str(out), "--quiet", "--online", "--base-url", f"http://127.0.0.1:{port}/v1", "--model", "m",
            "--api-key-env", ""]
    result = subprocess.run(check=False, args=[*VSFL, *args], env=env, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr
    assert "finished" in result.stderr and "Traceback" not in result.stderr
    wait_for(lambda: "model unavailable: cannot reach the model server" in (out / F.WORKER_LOG).read_text(),
             "the worker's line about the dead server", timeout=60)
    assert lines(out / F.ADDED_FILE) == [] and F.read_examples(out / F.EXAMPLES_FILE)["iteration"] == 8
