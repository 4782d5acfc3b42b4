"""`vsfl sweep`: a grid of training runs as Ray tasks, one run folder per (method, seed).

The slow tests use real Ray: the command's own local Ray on 127.0.0.1 (the default), and a
cluster of a head (no CPU) and a worker node (one CPU) started with `ray start` on 127.0.0.1
as subprocesses, whose worker node's raylet is killed (-9) while a run is part-way: the sweep
must end with every run whole, none written twice, each equal to the same (method, seed) run
uninterrupted in its own task, and the first sweep's dr/seed-0 equal to `vsfl train` of seed 0.
A rerun of the command then changes nothing; a run stopped part-way resumes, one whose only
checkpoint was cut off mid-save starts again. The fast tests: bad input (one line, exit 2), the
run lock, `train_run.continuation`, the merged evaluation and `vsfl plot` of a sweep.

The clusters are torn down by killing the process groups of the `ray start` commands this
module started, and any process left whose command line names their temporary folder: `ray
stop` would stop every Ray of the machine, not only these. Ray's token authentication (on by
default) uses a token written into that folder."""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from cli_inprocess import run as cli
from cli_subprocess import VSFL, run_all
from cli_subprocess import run as run_vsfl

import vsfl
from vsfl.errors import UserError
from vsfl.experiments import sweep as sw
from vsfl.experiments import train_run
from vsfl.experiments.evaluate import merge_results
from vsfl.experiments.loop import run_finished
from vsfl.experiments.plots import make_plots, read_runs
from vsfl.experiments.presets import get_preset
from vsfl.game.level import Level
from vsfl.ppo import checkpoint

RAY = Path(sys.executable).with_name("ray")
FALLS = Level(blocks=(((100.0, 500.0), (200.0, 500.0)),), balls=((400.0, 100.0, 10.0),), eli=(0, 0), dynamic=(0, 1))
STEPS = 8 * 32 * 8  # 8 tiny iterations of DR (4 chunks, a checkpoint after each); PLR⊥ needs about twice as many
METHODS = ("dr", "plr")
SEEDS = 2


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def one_error_line(result) -> str:
    assert result.code == 2, (result.code, result.stdout, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vsfl: error: "), result.stderr
    return lines[0]


# ------------------------------------------------------------------------------------ fast: bad input
def test_unknown_method_is_one_line(tmp_path):
    line = one_error_line(cli("sweep", "--methods", "dr,nope", "--out", tmp_path / "s"))
    assert "unknown method 'nope'" in line and "dr, plr" in line
    assert not (tmp_path / "s").exists()


def test_unreachable_or_malformed_address_is_one_line(tmp_path):
    port = free_port()  # nothing listens there once the socket is closed
    line = one_error_line(cli("sweep", "--methods", "dr", "--address", f"127.0.0.1:{port}", "--out", tmp_path / "s"))
    assert f"--address 127.0.0.1:{port}: no Ray cluster answers there" in line
    line = one_error_line(cli("sweep", "--methods", "dr", "--address", "nonsense", "--out", tmp_path / "s"))
    assert "expected auto, HOST:PORT" in line
    line = one_error_line(cli("sweep", "--methods", "dr", "--address", "auto", "--tasks", "2", "--out", tmp_path / "s"))
    assert "--tasks is for the Ray this command starts" in line
    assert not (tmp_path / "s").exists()


def settings_for(levels: Path) -> sw.SweepSettings:
    """The settings `vsfl sweep` makes of SETTINGS (below)."""
    return sw.SweepSettings(preset="tiny", steps=STEPS, eval_suites=(), eval_levels=(str(levels),)).absolute()


def test_plan_refuses_other_settings_and_other_folders(tmp_path):
    levels = tmp_path / "levels"
    levels.mkdir()
    FALLS.save(levels / "falls.json")
    out = tmp_path / "s"
    planned = sw.plan(out, ["dr"], 2, settings_for(levels))
    assert [p.run.name for p in planned] == ["dr/seed-0", "dr/seed-1"]
    assert [p.spec.seeds for p in planned] == [[0], [1]]
    assert not any(p.finished or p.partial for p in planned)
    manifest = json.loads((out / sw.MANIFEST).read_text())
    assert manifest["format"] == sw.FORMAT and [r["path"] for r in manifest["runs"]] == ["dr/seed-0", "dr/seed-1"]
    # a rerun adding a method keeps the runs there first
    planned = sw.plan(out, ["plr", "dr"], 1, settings_for(levels))
    assert [p.run.name for p in planned] == ["dr/seed-0", "dr/seed-1", "plr/seed-0"]
    with pytest.raises(UserError, match=r"holds a sweep with other settings \(steps: 2048 -> 4096\)"):
        sw.plan(out, ["dr"], 1, sw.SweepSettings(preset="tiny", steps=2 * STEPS, eval_suites=(),
                                                 eval_levels=(str(levels.resolve()),)))
    # a run folder of the sweep that holds another run
    other, _ = train_run.resolve_spec("dr", preset="tiny", steps=STEPS, seeds=1, eval_suites=[],
                                      eval_levels=[str(levels.resolve())], lr=0.001)
    folder = out / "dr" / "seed-0"
    folder.mkdir(parents=True)
    (folder / "run.json").write_text(json.dumps(other.to_json()))
    with pytest.raises(UserError, match=r"dr/seed-0 holds another run \(ppo.learning_rate: 0.001 -> 0.00025.*"
                                        "give another --out"):
        sw.plan(out, ["dr"], 1, settings_for(levels))
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    with pytest.raises(UserError, match="is not empty and holds no sweep.json"):
        sw.plan(tmp_path / "busy", ["dr"], 1, settings_for(levels))
    (tmp_path / "file").write_text("")
    with pytest.raises(UserError, match="is a file"):
        sw.plan(tmp_path / "file", ["dr"], 1, settings_for(levels))
    with pytest.raises(UserError, match="unknown method 'x'"):
        sw.parse_methods("dr,x")
    assert sw.parse_methods("all")[:2] == ["dr", "plr"] and sw.parse_methods("sfl, dr,sfl") == ["sfl", "dr"]


def test_run_lock_waits_for_its_holder(tmp_path):
    lock = tmp_path / "locks" / "a.lock"
    events = []
    holding, waiting = threading.Event(), threading.Event()

    def holder():
        with sw.run_lock(lock):
            holding.set()
            waiting.wait(30)
            events.append("holder done")

    thread = threading.Thread(target=holder)
    thread.start()
    holding.wait(30)

    def on_wait(who: str) -> None:
        events.append(f"waited for {who}")
        waiting.set()

    with sw.run_lock(lock, on_wait=on_wait, poll_s=0.01):
        events.append("second holds it")
    thread.join(30)
    assert events == [f"waited for {socket.gethostname()} {os.getpid()}", "holder done", "second holds it"]


def test_continuation_restarts_a_run_whose_only_checkpoint_was_cut(tmp_path):
    spec, _ = train_run.resolve_spec("dr", preset="tiny", steps=STEPS, seeds=1, eval_suites=[],
                                     eval_levels=[str(tmp_path)])
    run = tmp_path / "run"
    assert train_run.continuation(run, spec) == "fresh"
    run.mkdir()
    (run / "run.json").write_text(json.dumps(spec.to_json()))
    assert train_run.continuation(run, spec) == "restart"  # killed before its first checkpoint
    config = run / "checkpoints" / "2" / "config"
    config.mkdir(parents=True)
    (config / "metadata").write_text(json.dumps({"ppo": spec.ppo.to_dict(), "run": {}, "integrity": "sha256-manifest"}))
    notes = []
    assert train_run.continuation(run, spec, note=notes.append) == "restart"  # orbax committed, no manifest
    assert (run / "checkpoints-damaged" / "2" / "config" / "metadata").is_file()
    assert not (run / "checkpoints" / "2").exists()
    assert len(notes) == 1 and "checkpoint step 2" in notes[0] and "cut off while being saved" in notes[0]
    config.mkdir(parents=True)
    (config / "metadata").write_text(json.dumps({"ppo": spec.ppo.to_dict(), "run": {}, "integrity": "sha256-manifest"}))
    (run / "checkpoints" / "2" / checkpoint.MANIFEST).write_text("{}")
    assert train_run.continuation(run, spec) == "resume"  # a finished save (whether intact: resume_from checks)
    other = train_run.resolve_spec("dr", preset="tiny", steps=2 * STEPS, seeds=1, eval_suites=[],
                                   eval_levels=[str(tmp_path)])[0]
    with pytest.raises(train_run.OtherRun, match="holds another run"):
        train_run.continuation(run, other)


def result(seeds: list[int], success: dict[str, list[list[float]]], iteration: int) -> dict:
    return {"checkpoint": f"c{seeds[0]}", "iteration": iteration, "method": "dr",
            "lanes": [{"seed": s} for s in seeds], "train_steps": [100] * len(seeds), "score_steps": [0] * len(seeds),
            "episodes": 2, "greedy": False, "devices": 1, "seed": 0, "notes": [],
            "sets": {name: {"levels": ["a", "b"], "hash": "h", "success": rows} for name, rows in success.items()},
            "summary": {}, "headroom": {}}


def test_merge_results_puts_the_seeds_side_by_side():
    merged = merge_results([result([0], {"x": [[1.0, 0.5]]}, 8), result([1], {"x": [[0.0, 0.5]]}, 6)])
    assert merged["lanes"] == [{"seed": 0}, {"seed": 1}] and merged["iteration"] == [8, 6]
    assert merged["train_steps"] == [100, 100]
    summary = merged["summary"]["x"]
    assert summary["per_lane"] == [0.75, 0.25]
    assert summary["mean"] == pytest.approx(0.5)
    assert summary["se"] == pytest.approx(np.std([0.75, 0.25], ddof=1) / np.sqrt(2))
    other = result([2], {"x": [[0.0, 0.5]]}, 6)
    other["sets"]["x"]["hash"] = "other"
    with pytest.raises(UserError, match="other levels"):
        merge_results([result([0], {"x": [[1.0, 0.5]]}, 8), other])


def test_plot_reads_a_sweep_as_one_run_per_method(tmp_path):
    out = tmp_path / "s"
    runs = [sw.SweepRun("dr", 0), sw.SweepRun("dr", 1), sw.SweepRun("sfl", 0)]
    sw.write_manifest(out, sw.SweepSettings(preset="tiny"), runs)
    finals = {("dr", 0): 0.5, ("dr", 1): 0.25, ("sfl", 0): 1.0}
    for run in runs:
        folder = run.folder(out)
        folder.mkdir(parents=True)
        (folder / "run.json").write_text(json.dumps({"kind": "train", "method": run.method, "seeds": [run.seed],
                                                     "eval": {"hashes": {}}}))
        lines = [{"iteration": i, "seed": run.seed, "train_steps": 256 * i, "eval/x/success": value,
                  "eval/x/levels": [value, value]}
                 for i, value in ((0, 0.0), (2, finals[run.method, run.seed]))]
        (folder / "eval.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
    merged = read_runs([out])
    assert [r.label for r in merged] == ["dr", "sfl"] and merged[0].info["seeds"] == [0, 1]
    assert merged[0].parts == [runs[0].folder(out), runs[1].folder(out)]
    make_plots([out], tmp_path / "plots")
    summary = json.loads((tmp_path / "plots" / "summary.json").read_text())
    dr = next(row for row in summary["runs"] if row["label"] == "dr")["sets"]["x"]
    assert dr["lanes"] == 2 and dr["mean"] == pytest.approx(0.375)
    assert dr["se"] == pytest.approx(np.std([0.5, 0.25], ddof=1) / np.sqrt(2))
    (runs[2].folder(out) / "eval.jsonl").write_text("")
    with pytest.raises(UserError, match=r"sweep .*: .*sfl/seed-0: no evaluations yet .*rerun its `vsfl sweep`"):
        read_runs([out])


# ------------------------------------------------------------------------------------ slow: real Ray
@pytest.fixture(scope="module")
def ray_root():
    """A short temporary folder (Ray's socket paths must fit 107 bytes) for Ray's files and the
    token; at the end every process left whose command line names it is killed."""
    root = Path(tempfile.mkdtemp(prefix="vsfl-ray-", dir="/tmp" if Path("/tmp").is_dir() else None))
    try:
        yield root
    finally:
        kill_processes_naming(root)
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(scope="module")
def env(ray_root, tmp_path_factory):
    token = ray_root / "token"
    token.write_text(secrets.token_hex(32))
    cache = tmp_path_factory.mktemp("jax-cache")
    src = str(Path(vsfl.__file__).resolve().parents[1])  # the Ray workers import this checkout's vsfl
    return dict(os.environ, PYTHONWARNINGS="ignore", COLUMNS="200", TF_CPP_MIN_LOG_LEVEL="3",
                PYTHONPATH=os.pathsep.join(p for p in (src, os.environ.get("PYTHONPATH")) if p),
                XLA_FLAGS="--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true",
                JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0", TMPDIR=str(ray_root), RAY_AUTH_TOKEN_PATH=str(token),
                RAY_USAGE_STATS_ENABLED="0",
                # the head declares a lost node dead after ~3 s instead of ~15 s
                RAY_health_check_period_ms="1000", RAY_health_check_failure_threshold="3",
                RAY_health_check_timeout_ms="1000")


@pytest.fixture(scope="module")
def levels(tmp_path_factory):
    folder = tmp_path_factory.mktemp("one-level")
    FALLS.save(folder / "falls.json")
    return folder


def options(levels: Path) -> list:
    return ["--preset", "tiny", "--steps", STEPS, "--eval-suites", "none", "--eval-levels", levels]


def kill_processes_naming(text: Path) -> None:
    """SIGKILL every process (by id) whose command line holds `text`: what this module started."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            if str(text).encode() in (entry / "cmdline").read_bytes():
                os.kill(int(entry.name), signal.SIGKILL)
        except (OSError, ProcessLookupError):
            continue


def children(pid: int) -> list[tuple[int, str]]:
    """(pid, name) of the processes whose parent is `pid`."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        name, rest = stat[stat.index("(") + 1:stat.rindex(")")], stat[stat.rindex(")") + 2:].split()
        if int(rest[1]) == pid:
            found.append((int(entry.name), name))
    return found


class RayCluster:
    """A Ray head (no CPU) and worker nodes (1 CPU each) on 127.0.0.1, each a `ray start --block`
    subprocess in its own process group, with their own ports (other Rays may run here)."""

    def __init__(self, root: Path, env: dict):
        self.root, self.env, self.nodes = root, env, []
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"

    def _ports(self) -> list[str]:
        names = ("--node-manager-port", "--object-manager-port", "--dashboard-agent-listen-port",
                 "--dashboard-agent-grpc-port", "--metrics-export-port", "--runtime-env-agent-port")
        return [x for name in names for x in (name, str(free_port()))]

    def _start(self, name: str, args: list[str]) -> subprocess.Popen:
        log = self.root / f"{name}-{len(self.nodes)}.log"
        with open(log, "w") as f:
            node = subprocess.Popen([str(RAY), "start", *args, "--node-ip-address", "127.0.0.1", "--block",
                                     *self._ports()], stdout=f, stderr=subprocess.STDOUT, env=self.env,
                                    start_new_session=True)
        self.nodes.append(node)
        deadline = time.monotonic() + 300
        while "Ray runtime started" not in log.read_text():
            assert node.poll() is None and time.monotonic() < deadline, log.read_text()[-3000:]
            time.sleep(0.2)
        return node

    def start_head(self) -> subprocess.Popen:
        return self._start("head", ["--head", "--port", str(self.port), "--num-cpus", "0",
                                    "--temp-dir", str(self.root / "cluster"), "--include-dashboard", "false",
                                    "--dashboard-port", str(free_port()), "--ray-client-server-port",
                                    str(free_port()), "--disable-usage-stats"])

    def add_worker(self) -> subprocess.Popen:
        return self._start("worker", ["--address", self.address, "--num-cpus", "1"])

    def raylet(self, node: subprocess.Popen) -> int:
        pids = [pid for pid, name in children(node.pid) if name == "raylet"]
        assert len(pids) == 1, children(node.pid)
        return pids[0]

    def lose(self, node: subprocess.Popen) -> None:
        """The node's machine is lost: SIGKILL its raylet and, at the same instant, every process
        under the raylet (the task's worker among them). Killing the raylet alone leaves its worker
        running for a moment, long enough on a loaded machine to finish a tiny run and hand its
        result straight to the driver (Ray returns results worker to owner), so no retry happens."""
        raylet = self.raylet(node)
        doomed, frontier = [raylet], [raylet]
        while frontier:
            frontier = [pid for parent in frontier for pid, _ in children(parent)]
            doomed += frontier
        for pid in doomed:
            try:
                os.kill(pid, signal.SIGSTOP)  # frozen first, so none finishes while the others die
            except ProcessLookupError:
                pass
        for pid in doomed:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass

    def shutdown(self) -> None:
        for node in self.nodes:
            try:
                os.killpg(node.pid, signal.SIGKILL)  # the node's raylet, GCS, agents and workers
            except ProcessLookupError:
                pass
            node.wait(timeout=30)
        kill_processes_naming(self.root / "cluster")  # a worker that left its group


def lines_of(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def assert_whole(folder: Path, method: str, seed: int) -> None:
    """A finished run of one seed: the metric line of every iteration it trained once, the
    evaluations at 0 and every 2 iterations once, its last checkpoint intact."""
    info = json.loads((folder / "run.json").read_text())
    assert info["method"] == method and info["seeds"] == [seed], info
    assert run_finished(folder), folder
    last = checkpoint.latest_iteration(folder)
    assert checkpoint.verify(checkpoint.checkpoint_root(folder) / str(last)) == "verified"
    metrics = lines_of(folder / "metrics.jsonl")
    # the lane stops at the iteration that spends its budget, maybe inside the last chunk (PLR⊥)
    trained = len(metrics)
    assert last - get_preset("tiny").ppo_config().iterations_per_chunk < trained <= last, (folder, trained, last)
    assert [(m["iteration"], m["seed"]) for m in metrics] == [(i, seed) for i in range(1, trained + 1)], folder
    evals = lines_of(folder / "eval.jsonl")
    assert [e["iteration"] for e in evals] == list(range(0, last + 1, 2)), folder


def assert_same_run(a: Path, b: Path) -> None:
    """The same metric and evaluation lines and the same final parameters, bit for bit."""
    assert lines_of(a / "metrics.jsonl") == lines_of(b / "metrics.jsonl"), (a, b)
    assert lines_of(a / "eval.jsonl") == lines_of(b / "eval.jsonl"), (a, b)
    assert checkpoint.latest_iteration(a) == checkpoint.latest_iteration(b)
    pa, pb = checkpoint.load_policy(a)[2], checkpoint.load_policy(b)[2]
    import jax

    for x, y in zip(jax.tree.leaves(pa), jax.tree.leaves(pb), strict=True):
        assert np.array_equal(np.asarray(x), np.asarray(y)), (a, b)


def files_of(out: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(out)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(out.rglob("*"))
            if p.is_file()}


@pytest.fixture(scope="module")
def local_sweep(env, levels, tmp_path_factory):
    """The grid run by `vsfl sweep` with its default Ray (on 127.0.0.1), one task at a time: each
    (method, seed) alone in its own process, uninterrupted (the reference of the tests below)."""
    out = tmp_path_factory.mktemp("local") / "sweep"
    done = run_vsfl(env, "sweep", "--methods", ",".join(METHODS), "--seeds", SEEDS, *options(levels), "--tasks", 1,
                    "--quiet", "--out", out, timeout=3600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "a local Ray on 127.0.0.1 with 1 CPU(s)" in done.stderr and f"finished: 4 run(s) in {out}" in done.stderr
    return out


@pytest.mark.slow
def test_local_sweep_runs_equal_vsfl_train(env, levels, local_sweep, tmp_path):
    for method in METHODS:
        assert sorted(p.name for p in (local_sweep / method).iterdir()) == [f"seed-{s}" for s in range(SEEDS)]
        for seed in range(SEEDS):
            assert_whole(local_sweep / method / f"seed-{seed}", method, seed)
    assert not (local_sweep / "dr" / "seed-0" / "checkpoints-damaged").exists()
    trained = run_vsfl(env, "train", "--method", "dr", "--seeds", 1, *options(levels), "--quiet", "--out",
                       tmp_path / "train")
    assert trained.returncode == 0, trained.stderr[-3000:]
    assert_same_run(local_sweep / "dr" / "seed-0", tmp_path / "train")
    evaluated = run_vsfl(env, "eval", local_sweep, "--levels", levels, "--episodes", 1, "--out", tmp_path / "eval")
    assert evaluated.returncode == 0, evaluated.stderr[-3000:]
    merged = json.loads((tmp_path / "eval" / "dr" / "eval.json").read_text())
    assert merged["lanes"] == [{"seed": 0}, {"seed": 1}] and list(merged["sets"]) == [levels.name]
    for seed in range(SEEDS):
        alone = json.loads((tmp_path / "eval" / "dr" / f"seed-{seed}" / "eval.json").read_text())
        assert merged["sets"][levels.name]["success"][seed] == alone["sets"][levels.name]["success"][0]
    assert "dr: zero-shot success" in evaluated.stdout and "plr: zero-shot success" in evaluated.stdout


@pytest.mark.slow
def test_cluster_sweep_survives_a_lost_node(env, levels, local_sweep, ray_root, tmp_path):
    out = tmp_path / "sweep"
    command = ["sweep", "--methods", ",".join(METHODS), "--seeds", SEEDS, *options(levels), "--quiet", "--out", out]
    cluster = RayCluster(ray_root, env)
    driver = None
    try:
        cluster.start_head()
        first = cluster.add_worker()
        driver = subprocess.Popen([*VSFL, *map(str, command), "--address", cluster.address], stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True, env=env)
        runs = [(m, s, out / m / f"seed-{s}", out / sw.LOG_DIR / f"{m}-seed-{s}.log") for m in METHODS
                for s in range(SEEDS)]

        def part_way(folder: Path, log: Path) -> bool:
            return bool(checkpoint.iterations(folder)) and log.is_file() and "finished at" not in log.read_text()

        deadline = time.monotonic() + 1800
        while not any(part_way(folder, log) for _, _, folder, log in runs):
            assert driver.poll() is None, driver.communicate()
            assert time.monotonic() < deadline, "no run got part-way"
            time.sleep(0.05)
        cluster.lose(first)
        first.wait(timeout=120)  # `ray start --block` ends once its raylet is gone
        cluster.add_worker()
        _, stderr = driver.communicate(timeout=3600)
        assert driver.returncode == 0, stderr[-3000:]
        assert f"finished: 4 run(s) in {out}" in stderr
        attempts = {}
        for method, seed, folder, log in runs:
            assert_whole(folder, method, seed)
            assert_same_run(folder, local_sweep / method / f"seed-{seed}")
            attempts[folder.name, method] = log.read_text().count(": task on ")
        for method in METHODS:  # no other run folder
            assert sorted(p.name for p in (out / method).iterdir()) == [f"seed-{s}" for s in range(SEEDS)]
        assert max(attempts.values()) >= 2, attempts  # the task on the lost node ran again
        # The same command again: every run finished, nothing touched.
        before = files_of(out)
        again = run_vsfl(env, *command, "--address", cluster.address)
        assert again.returncode == 0, again.stderr[-3000:]
        assert "4 finished (skipped), 0 to resume" in again.stderr
        assert files_of(out) == before
        assert json.loads((out / "sweep.json").read_text())["runs"] == [
            {"method": m, "seed": s, "path": f"{m}/seed-{s}"} for m in METHODS for s in range(SEEDS)]
    finally:
        if driver is not None and driver.poll() is None:
            driver.kill()
            driver.communicate()
        cluster.shutdown()


@pytest.mark.slow
def test_rerun_resumes_a_partial_run_and_restarts_a_cut_one(env, levels, local_sweep, tmp_path):
    out = tmp_path / "sweep"
    sw.plan(out, list(METHODS), 1, settings_for(levels))  # the manifest `vsfl sweep` writes, before the runs
    stopped = run_all(env, [["train", "--method", m, "--seeds", 1, *options(levels), "--quiet", "--stop-after-chunks",
                             1, "--out", out / m / "seed-0"] for m in METHODS])
    assert all(r.returncode == 0 for r in stopped), [r.stderr[-2000:] for r in stopped]
    assert checkpoint.iterations(out / "dr" / "seed-0") == [2] == checkpoint.iterations(out / "plr" / "seed-0")
    (out / "plr" / "seed-0" / "checkpoints" / "2" / checkpoint.MANIFEST).unlink()  # killed before its manifest
    done = run_vsfl(env, "sweep", "--methods", ",".join(METHODS), "--seeds", 1, *options(levels), "--tasks", 2,
                    "--quiet", "--out", out, timeout=3600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "2 run(s) (dr, plr x seeds), 0 finished (skipped), 2 to resume" in done.stderr
    for method in METHODS:
        assert_whole(out / method / "seed-0", method, 0)
        assert_same_run(out / method / "seed-0", local_sweep / method / "seed-0")
    dr_log = (out / sw.LOG_DIR / "dr-seed-0.log").read_text()
    plr_log = (out / sw.LOG_DIR / "plr-seed-0.log").read_text()
    assert "dr/seed-0: resume" in dr_log, dr_log
    assert "cut off while being saved" in plr_log and "plr/seed-0: restart" in plr_log, plr_log
    assert (out / "plr" / "seed-0" / "checkpoints-damaged" / "2" / "config").is_dir()
