"""Damaged checkpoints and bad arguments through the real entry point (subprocesses): `vsfl eval`
and `vsfl finetune` on a damaged checkpoint are one line on stderr naming the file, exit 2; a
legacy checkpoint (no manifest) still evaluates; the same `vsfl train` command run again resumes
from the newest intact checkpoint (saying which one was damaged) or starts again when no
checkpoint was written (or the only one was cut off mid-save), and refuses another command with the one to use; `--eval-suites none`
alone trains without evaluation; float options refuse NaN, infinities and out-of-range values.

Training runs use the tiny preset with XLA's cheapest optimisation level and a persistent
compilation cache, as tests/test_cli_learning.py does."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest
from cli_subprocess import run_all

from vsfl.experiments.presets import get_preset
from vsfl.game.level import Level
from vsfl.ppo import checkpoint
from vsfl.ppo.networks import make_networks
from vsfl.ppo.runner import init_runner
from vsfl.ppo.train import TrainState

# Every test here starts vsfl subprocesses (most of them train): all of it is the slow tier.
pytestmark = pytest.mark.slow

CONFIG = get_preset("tiny").ppo_config()
FALLS = Level(blocks=(((100.0, 500.0), (200.0, 500.0)),), balls=((400.0, 100.0, 10.0),), eli=(0, 0), dynamic=(0, 1))
STEPS = 8 * 32 * 6  # 6 tiny iterations: 3 chunks of 2, checkpoints 2, 4 and 6


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    cache = tmp_path_factory.mktemp("jax-cache")
    return dict(os.environ, PYTHONWARNINGS="ignore", COLUMNS="200", TF_CPP_MIN_LOG_LEVEL="3",
                XLA_FLAGS="--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true",
                JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")




def one_error_line(result, alone: bool = True) -> str:
    """The error line of a failed command: exit 2, the last line of stderr, the only one unless
    `alone` is False (a command that said what it starts before failing)."""
    assert result.returncode == 2, (result.args, result.stdout, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert lines[-1].startswith("vsfl: error: "), result.stderr
    assert len(lines) == 1 or not alone, result.stderr
    assert "Traceback" not in result.stderr and sum("error" in line for line in lines) == 1, result.stderr
    return lines[-1]


def largest(folder: Path) -> Path:
    return max((p for p in folder.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


def garble(path: Path, count: int = 2000, offset: int = 1000) -> None:
    data = bytearray(path.read_bytes())
    start = min(offset, max(len(data) - count, 0))
    for i in range(start, min(start + count, len(data))):
        data[i] ^= 0x5A
    path.write_bytes(bytes(data))


@pytest.fixture(scope="module")
def levels_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("one-level")
    FALLS.save(folder / "falls.json")
    return folder


@pytest.fixture(scope="module")
def source_run(tmp_path_factory):
    """A run folder with checkpoints 2 and 4 of freshly initialised tiny networks (2 seeds)."""
    path = tmp_path_factory.mktemp("source")
    networks = make_networks(CONFIG)
    keys = jnp.stack([jax.random.PRNGKey(7 + s) for s in (0, 1)])
    runner = jax.vmap(lambda k: init_runner(CONFIG, networks, k))(keys)
    state = TrainState(runner=runner, curriculum_state=None, key=keys)
    info = {"method": "dr", "seeds": [0, 1], "num_seeds": 2, "lanes": [{"seed": 0}, {"seed": 1}]}
    for step in (2, 4):
        checkpoint.save_checkpoint(path, step, state, CONFIG, info)
    return path


def damaged_copy(source: Path, target: Path, case: str) -> tuple[Path, str]:
    """A copy of `source` whose checkpoint 4 is damaged as `case` says; (the copy, the text
    the error must hold)."""
    shutil.copytree(source, target)
    folder = target / "checkpoints" / "4"
    if case == "garbled":
        path = largest(folder / "policy")
        garble(path)
        return target, f"({path.relative_to(folder).as_posix()}: checksum mismatch (SHA-256))"
    if case == "truncated":
        path = largest(folder / "policy")
        size = path.stat().st_size
        with open(path, "r+b") as f:
            f.truncate(100)
        return target, f"({path.relative_to(folder).as_posix()}: truncated: 100 of {size} bytes)"
    if case == "no-policy":
        shutil.rmtree(folder / "policy")
        return target, "(policy/: folder missing)"
    if case == "garbled-metadata":
        garble(folder / "config" / "metadata", count=10, offset=3)
        return target, "(config/metadata: checksum mismatch (SHA-256))"
    if case == "legacy-nan":  # a checkpoint from before manifests whose weights read back as NaN
        ocp = checkpoint._orbax()
        shutil.rmtree(folder)
        config, _, params, info = checkpoint.load_policy(source / "checkpoints" / "2")
        params = jax.tree.map(lambda x: x, params)
        params["critic"] = jax.tree.map(lambda x: jnp.full_like(x, jnp.nan), params["critic"])
        state = TrainState(runner=init_runner(CONFIG, make_networks(CONFIG), jax.random.PRNGKey(0)).replace(
            params=params), curriculum_state=None, key=jnp.zeros(2, jnp.uint32))
        manager = checkpoint._manager(folder.parent)
        manager.save(4, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                                policy=ocp.args.StandardSave(params),
                                                config=ocp.args.JsonSave({"ppo": config.to_dict(), "run": info})),
                     force=True)
        manager.wait_until_finished()
        manager.close()
        return target, "(policy: "
    raise AssertionError(case)


def make_legacy(run_dir: Path) -> None:
    """Make every checkpoint of `run_dir` look as vsfl wrote them before manifests."""
    for folder in (run_dir / "checkpoints").iterdir():
        (folder / checkpoint.MANIFEST).unlink()
        meta = json.loads((folder / "config" / "metadata").read_text())
        meta.pop("integrity")
        (folder / "config" / "metadata").write_text(json.dumps(meta))


DAMAGE = ["garbled", "truncated", "no-policy", "garbled-metadata", "legacy-nan"]


def test_eval_and_finetune_of_a_damaged_checkpoint_are_one_line_and_exit_2(env, source_run, levels_folder, tmp_path):
    commands, expected = [], []
    for case in DAMAGE:
        run_dir, text = damaged_copy(source_run, tmp_path / case, case)
        commands.append(["eval", run_dir, "--levels", levels_folder, "--episodes", 1, "--out", tmp_path / f"e-{case}"])
        expected.append((case, text, str(run_dir / "checkpoints" / "4")))
    run_dir, text = damaged_copy(source_run, tmp_path / "ft-source", "garbled")
    commands.append(["finetune", "--from", run_dir, "--levels", levels_folder, "--preset", "tiny",
                     "--out", tmp_path / "ft", "--quiet"])
    expected.append(("finetune", text, str(run_dir / "checkpoints" / "4")))
    commands.append(["finetune", "--from", "scratch", "--critic-from", run_dir, "--levels", levels_folder,
                     "--preset", "tiny", "--out", tmp_path / "ft2", "--quiet"])
    expected.append(("critic", text, str(run_dir / "checkpoints" / "4")))
    for (case, text, folder), result in zip(expected, run_all(env, commands, parallel=3)):
        line = one_error_line(result)
        assert f"checkpoint {folder} is damaged {text}" in line, (case, line)
        if case != "legacy-nan":
            assert line.endswith(f"the older checkpoint {Path(folder).parent / '2'} is intact"), line
    assert not (tmp_path / "e-garbled").exists() and not (tmp_path / "ft").exists()


def test_a_legacy_checkpoint_still_evaluates(env, source_run, levels_folder, tmp_path):
    shutil.copytree(source_run, tmp_path / "legacy")
    make_legacy(tmp_path / "legacy")
    result, = run_all(env, [["eval", tmp_path / "legacy", "--levels", levels_folder, "--episodes", 1,
                             "--out", tmp_path / "out"]])
    assert result.returncode == 0, result.stderr[-3000:]
    data = json.loads((tmp_path / "out" / "eval.json").read_text())
    assert data["iteration"] == 4 and data["sets"][levels_folder.name]["success"] == [[1.0], [1.0]]


def train_command(out: Path, *extra) -> list:
    return ["train", "--method", "dr", "--preset", "tiny", "--steps", STEPS, "--out", out, "--eval-suites", "none",
            "--quiet", *extra]


@pytest.fixture(scope="module")
def stopped_run(env, tmp_path_factory):
    """A tiny DR run stopped after 2 of its 3 chunks (checkpoints 2 and 4), without evaluation."""
    out = tmp_path_factory.mktemp("train") / "run"
    result, = run_all(env, [train_command(out, "--stop-after-chunks", 2)])
    assert result.returncode == 0, result.stderr[-3000:]
    return out, result


def test_eval_suites_none_alone_trains_without_evaluation(stopped_run):
    out, result = stopped_run
    assert "no zero-shot evaluation" in result.stderr and "stopped" in result.stderr
    assert (out / "eval.jsonl").read_text() == ""
    assert checkpoint.iterations(out) == [2, 4]
    assert json.loads((out / "run.json").read_text())["eval"]["suites"] == []


def test_the_same_command_again_resumes_from_the_newest_intact_checkpoint(env, stopped_run, tmp_path):
    out, _ = stopped_run
    fallback = tmp_path / "fallback"
    shutil.copytree(out, fallback)
    damaged = largest(fallback / "checkpoints" / "4" / "policy")
    garble(damaged)
    name = damaged.relative_to(fallback / "checkpoints" / "4").as_posix()
    unstarted = tmp_path / "unstarted"  # killed before its first checkpoint: run.json and empty logs
    unstarted.mkdir()
    for file in ("run.json", "metrics.jsonl", "eval.jsonl"):
        shutil.copy(out / file, unstarted / file)
    (unstarted / "metrics.jsonl").write_text("")
    cut = tmp_path / "cut"  # killed while saving its first checkpoint: orbax committed it, no manifest yet
    shutil.copytree(unstarted, cut)
    shutil.copytree(out / "checkpoints" / "2", cut / "checkpoints" / "2")
    (cut / "checkpoints" / "2" / checkpoint.MANIFEST).unlink()
    resumed, restarted, cut_again = run_all(env, [train_command(fallback), train_command(unstarted, "--stop-after-chunks", 1),
                                                  train_command(cut, "--stop-after-chunks", 1)])
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert f"checkpoint step 4 is damaged ({name}: checksum mismatch (SHA-256)); resuming from step 2" in resumed.stderr
    assert "resuming it" in resumed.stderr and "finished" in resumed.stderr
    assert checkpoint.iterations(fallback) == [4, 6]
    assert checkpoint.verify(fallback / "checkpoints" / "6") == "verified"
    assert (fallback / checkpoint.DAMAGED_DIR / "4" / name).is_file()  # kept, not deleted
    metric_lines = [json.loads(line) for line in (fallback / "metrics.jsonl").read_text().splitlines()]
    assert [line["iteration"] for line in metric_lines] == [1, 2, 3, 4, 5, 6]
    assert metric_lines[-1]["charts/train_steps"] == STEPS
    assert restarted.returncode == 0, restarted.stderr[-3000:]
    assert "no checkpoint yet: starting it again" in restarted.stderr
    assert checkpoint.iterations(unstarted) == [2]
    assert cut_again.returncode == 0, cut_again.stderr[-3000:]
    assert "checkpoint step 2 of" in cut_again.stderr and "was cut off while being saved" in cut_again.stderr
    assert "no checkpoint yet: starting it again" in cut_again.stderr
    assert checkpoint.verify(cut / "checkpoints" / "2") == "verified"
    assert (cut / checkpoint.DAMAGED_DIR / "2" / "config").is_dir()  # kept, not deleted


def test_another_command_on_a_run_folder_is_refused_with_the_command_to_use(env, stopped_run, tmp_path):
    out, _ = stopped_run
    all_damaged = tmp_path / "all-damaged"
    shutil.copytree(out, all_damaged)
    for step in (2, 4):
        garble(largest(all_damaged / "checkpoints" / str(step) / "state"))
    other, resume_damaged = run_all(env, [train_command(out, "--lr", "0.001"),
                                          ["train", "--out", all_damaged, "--resume", "--quiet"]])
    line = one_error_line(other)
    assert f"{out} holds another run (ppo.learning_rate: 0.00025 -> 0.001)" in line
    assert line.endswith(f"continue that run with `vsfl train --out {out} --resume`, or give another --out")
    line = one_error_line(resume_damaged, alone=False)
    assert f"cannot resume {all_damaged}: no intact checkpoint (step 4: state/" in line and "; step 2: state/" in line
    assert checkpoint.iterations(all_damaged) == [2, 4]


BAD_ARGUMENTS = [
    (["train", "--method", "dr", "--lr", "nan", "--out", "{tmp}/a"], "--lr must be a finite number in (0, 1], got nan"),
    (["train", "--method", "dr", "--lr", "inf", "--out", "{tmp}/a"], "--lr must be a finite number in (0, 1], got inf"),
    (["train", "--method", "dr", "--lr", "0", "--out", "{tmp}/a"], "--lr must be a finite number in (0, 1], got 0"),
    (["finetune", "--from", "scratch", "--levels", "handmade", "--lr", "-1", "--out", "{tmp}/b"], "--lr must be"),
    (["train", "--method", "dr", "--out", "{tmp}/file"], "--out {tmp}/file is a file; a run folder is expected"),
    (["finetune", "--from", "scratch", "--levels", "handmade", "--out", "{tmp}/file"], "is a file"),
    (["eval", "{tmp}/nowhere", "--episodes", "0"], "--episodes must be an integer >= 1, got 0"),
    (["generate", "-o", "{tmp}/p.jsonl", "-g", "random", "--temperature", "nan"], "--temperature must be a finite"),
    (["generate", "-o", "{tmp}/p.jsonl", "-g", "random", "--temperature", "-1"], "in [0, 2], got -1"),
    (["generate", "-o", "{tmp}/p.jsonl", "-g", "random", "--max-tokens", "-1"], "--max-tokens must be an integer >= 1"),
    (["generate", "-o", "{tmp}/p.jsonl", "-g", "random", "--max-retries", "-1"], "--max-retries must be an integer"),
    (["generate", "-o", "{tmp}/p.jsonl", "-g", "random", "--timeout", "0"], "--timeout must be a finite number in (0,"),
    (["generate", "-o", "{tmp}/p.jsonl", "-g", "random", "--price-input", "nan"], "--price-input must be a finite"),
    (["generate", "-o", "{tmp}/dir", "-g", "random", "-n", "2"], "{tmp}/dir: is a folder, not a pool file"),
    (["score", "{tmp}/p.jsonl", "--temperature", "inf"], "--temperature must be a finite number in [0, 2], got inf"),
    (["score", "{tmp}/p.jsonl", "--timeout", "-5"], "--timeout must be"),
    (["bench", "sim", "--reference-seconds", "nan"], "--reference-seconds must be a finite number"),
    (["bench", "train", "--learning-rate", "nan"], "--learning-rate must be a finite number in (0, 1]"),
]


def test_bad_numbers_and_paths_are_one_line_and_exit_2(env, tmp_path):
    (tmp_path / "file").write_text("not a folder")
    (tmp_path / "dir").mkdir()
    commands = [[a.format(tmp=tmp_path) for a in args] for args, _ in BAD_ARGUMENTS]
    for (args, expected), result in zip(BAD_ARGUMENTS, run_all(env, commands, parallel=4)):
        line = one_error_line(result)
        assert expected.format(tmp=tmp_path) in line, (args, line)
    assert not (tmp_path / "a").exists() and not list((tmp_path / "dir").iterdir())
