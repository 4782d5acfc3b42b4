"""`vsfl train`, `vsfl eval`, `vsfl finetune` and `vsfl plot` through the real entry point, in
subprocesses: every method end to end on the tiny preset (2 seeds vmapped), resume after a stop
equals the uninterrupted run, evaluation of a checkpoint on a 2-level folder, fine-tuning
(multi-task with a swapped critic, single-task from scratch), the figures, and bad arguments
(one line on stderr, exit 2).

To keep this file to a few minutes on 2 loaded cores, the subprocesses compile with XLA's
cheapest optimisation level and share a persistent compilation cache for the session (the
runner's initialisation and the evaluator are the same program for every method). Neither
changes what is computed; runs compared with each other use the same settings.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from cli_subprocess import run, run_all
from PIL import Image

from vsfl.curriculum.registry import METHODS, POOL_METHODS
from vsfl.game.level import Level

# Every test here starts vsfl subprocesses (most of them train): all of it is the slow tier.
pytestmark = pytest.mark.slow

TINY_STEPS = 8 * 32 * 4  # the tiny preset's budget: 4 training iterations of 8 envs x 32 steps
FALLS = Level(blocks=(((100.0, 500.0), (200.0, 500.0)),), balls=((400.0, 100.0, 10.0),), eli=(0, 0), dynamic=(0, 1))
STUCK = Level(blocks=(((100.0, 500.0), (500.0, 500.0)),), balls=((300.0, 480.0, 10.0),), eli=(0, 0), dynamic=(0, 1))


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    cache = tmp_path_factory.mktemp("jax-cache")
    return dict(os.environ, PYTHONWARNINGS="ignore", COLUMNS="200", TF_CPP_MIN_LOG_LEVEL="3",
                XLA_FLAGS="--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true",
                JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")




def lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


@pytest.fixture(scope="module")
def levels_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("two-levels")
    FALLS.save(folder / "falls.json")
    STUCK.save(folder / "stuck.json")
    return folder


def train_args(method: str, out: Path, folder: Path, *extra) -> list:
    return ["train", "--method", method, "--preset", "tiny", "--seeds", 2, "--out", out, "--eval-suites", "none",
            "--eval-levels", folder, "--quiet", *extra]


@pytest.fixture(scope="module")
def runs(env, levels_folder, tmp_path_factory):
    """One tiny training run per method (2 seeds), plus a PLR run stopped after one chunk."""
    root = tmp_path_factory.mktemp("runs")
    commands = [train_args(m, root / m, levels_folder, *(["--tensorboard"] if m == "dr" else [])) for m in METHODS]
    commands.append(train_args("plr", root / "plr-split", levels_folder, "--stop-after-chunks", 1))
    results = run_all(env, commands)
    for args, result in zip(commands, results):
        assert result.returncode == 0, f"{args}: {result.stderr[-3000:]}"
    return root, dict(zip(METHODS, results[: len(METHODS)])), results[-1]


@pytest.mark.parametrize("method", METHODS)
def test_every_method_trains_end_to_end(runs, method):
    root, results, _ = runs
    run_dir = root / method
    assert "Traceback" not in results[method].stderr
    info = json.loads((run_dir / "run.json").read_text())
    assert info["method"] == method and info["seeds"] == [0, 1] and info["steps"] == TINY_STEPS
    assert info["ppo"]["num_envs"] == 8 and info["curriculum"]["type"]
    metric_lines = lines(run_dir / "metrics.jsonl")
    for seed in (0, 1):
        mine = [line for line in metric_lines if line["seed"] == seed]
        assert mine[-1]["charts/train_steps"] == TINY_STEPS  # the training budget, exactly
        assert mine[-1]["charts/train_iterations"] == 4
        if method in ("plr", "accel", "v-plr", "v-accel"):  # fresh-level iterations only score
            assert len(mine) > 4 and mine[-1]["charts/score_steps"] > 0
        if method in ("sfl", "v-sfl"):  # success estimates are scoring steps too
            assert mine[-1]["charts/score_steps"] > 0 and len(mine) == 4
        if method in ("dr", "v-uniform"):
            assert len(mine) == 4 and mine[-1]["charts/score_steps"] == 0
    assert (run_dir / "checkpoints").is_dir() and any((run_dir / "checkpoints").iterdir())
    if method == "dr":  # --tensorboard: event files per seed, beside the JSONL logs
        for seed in (0, 1):
            assert any((run_dir / "tensorboard" / f"seed-{seed}").glob("events.out.tfevents.*"))
    else:
        assert not (run_dir / "tensorboard").exists()
    evals = lines(run_dir / "eval.jsonl")
    name = f"eval/{Path(info['eval']['levels'][0]).name}/levels"
    assert {line["iteration"] for line in evals} >= {0}
    for line in evals:  # the ball that falls is solved by any policy, the stuck one never
        assert line[name] == [1.0, 0.0]
    if method in POOL_METHODS:
        assert info["pool"]["path"].endswith("default.jsonl") and info["pool"]["size"] > 0
        assert len(info["pool"]["hash"]) == 16 and (run_dir / "pool.json").is_file()
    else:
        assert info["pool"] is None
    check_buffer_record(run_dir, method, evals, info)


def check_buffer_record(run_dir: Path, method: str, evals: list[dict], info: dict) -> None:
    """buffer.jsonl: one line per eval line (same iteration and seed); what it names exists."""
    if method in ("dr", "v-uniform"):  # no buffer, no record
        assert not (run_dir / "buffer.jsonl").exists() and not (run_dir / "buffer_levels.jsonl").exists()
        return
    record = lines(run_dir / "buffer.jsonl")
    assert [(r["iteration"], r["seed"]) for r in record] == [(e["iteration"], e["seed"]) for e in evals]
    held = {entry["hash"]: entry for entry in lines(run_dir / "buffer_levels.jsonl")}
    assert len(held) == len(lines(run_dir / "buffer_levels.jsonl"))  # each level once
    for r in record:
        assert r["size"] == len(r["scores"]) and r["train_steps"] >= 0
        assert r["score"] == {"sfl": "learnability", "v-sfl": "weight"}.get(method, "positive_value_loss")
        if method == "v-sfl":  # pool indices, 16 per refresh (tiny preset), none before the first
            assert r["size"] == (0 if r["iteration"] == 0 else 16) and len(r["success"]) == r["size"]
            assert all(0 <= i < info["pool"]["size"] for i in r["pool_indices"])
            assert all(w >= 0 for w in r["scores"]) and all(0 <= p <= 1 for p in r["success"])
        else:  # levels by hash, each in buffer_levels.jsonl, no more than the buffer holds
            assert len(r["hashes"]) == r["size"] <= (4 if method == "sfl" else 32)
            assert all(digest in held for digest in r["hashes"])
            assert all(held[d]["iteration"] <= r["iteration"] for d in r["hashes"])
            if method != "sfl":
                assert len(r["staleness"]) == r["size"] and min(r["staleness"], default=0) >= 0
    assert record[-1]["size"] > 0  # by the end something was held


def test_resume_after_a_stop_equals_the_uninterrupted_run(env, runs):
    root, _, split = runs
    assert "stopped" in split.stderr
    result = run(env, "train", "--out", root / "plr-split", "--resume", "--quiet")
    assert result.returncode == 0, result.stderr
    from vsfl.ppo import checkpoint

    _, _, resumed, _ = checkpoint.load_policy(root / "plr-split")
    _, _, full, _ = checkpoint.load_policy(root / "plr")
    import jax

    for a, b in zip(jax.tree.leaves(resumed), jax.tree.leaves(full)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for name in ("metrics.jsonl", "eval.jsonl", "buffer.jsonl", "buffer_levels.jsonl"):
        assert (root / "plr-split" / name).read_text() == (root / "plr" / name).read_text()


def test_eval_of_a_checkpoint_on_a_two_level_folder(env, runs, levels_folder, tmp_path):
    root, _, _ = runs
    checkpoint_dir = max((root / "dr" / "checkpoints").iterdir(), key=lambda p: int(p.name))
    result = run(env, "eval", checkpoint_dir, "--levels", levels_folder, "--episodes", 3, "--out", tmp_path)
    assert result.returncode == 0, result.stderr
    data = json.loads((tmp_path / "eval.json").read_text())
    assert data["episodes"] == 3 and [lane["seed"] for lane in data["lanes"]] == [0, 1]
    per_level = data["sets"][levels_folder.name]
    assert per_level["levels"] == ["falls", "stuck"] and per_level["success"] == [[1.0, 0.0], [1.0, 0.0]]
    assert data["summary"][levels_folder.name]["mean"] == 0.5
    csv = (tmp_path / "eval.csv").read_text().splitlines()
    assert csv[0] == "set,level,lane,seed,success" and len(csv) == 5
    assert levels_folder.name in result.stdout and "50.0%" in result.stdout
    # the run folder form writes next to the checkpoints by default
    result = run(env, "eval", root / "dr", "--levels", levels_folder, "--episodes", 2)
    assert result.returncode == 0, result.stderr
    assert (root / "dr" / f"eval-{checkpoint_dir.name}" / "eval.json").is_file()


@pytest.fixture(scope="module")
def finetunes(env, runs, levels_folder, tmp_path_factory):
    root, _, _ = runs
    out = tmp_path_factory.mktemp("finetune")
    commands = [
        ["finetune", "--from", root / "dr", "--critic-from", root / "plr", "--levels", levels_folder,
         "--preset", "tiny", "--out", out / "multi", "--quiet"],
        ["finetune", "--from", "scratch", "--seeds", 1, "--mode", "single", "--levels", levels_folder,
         "--preset", "tiny", "--steps", 512, "--out", out / "single", "--quiet"],
    ]
    results = run_all(env, commands)
    for args, result in zip(commands, results):
        assert result.returncode == 0, f"{args}: {result.stderr[-3000:]}"
    return out


def test_finetune_multi_task_with_a_swapped_critic(finetunes):
    info = json.loads((finetunes / "multi" / "run.json").read_text())
    assert info["kind"] == "finetune" and info["mode"] == "multi"
    assert info["source_method"] == "dr" and info["critic_method"] == "plr" and info["seeds"] == [0, 1]
    assert info["level_set"]["size"] == 2
    metric_lines = lines(finetunes / "multi" / "metrics.jsonl")
    assert [line["charts/train_steps"] for line in metric_lines if line["seed"] == 0][-1] == TINY_STEPS
    evals = lines(finetunes / "multi" / "eval.jsonl")
    assert evals[0]["iteration"] == 0 and all(line["eval/finetune/levels"] == [1.0, 0.0] for line in evals)


def test_finetune_single_task_runs_one_lane_per_level(finetunes):
    metric_lines = lines(finetunes / "single" / "metrics.jsonl")
    assert {(line["seed"], line["level"]) for line in metric_lines} == {(0, "falls"), (0, "stuck")}
    evals = lines(finetunes / "single" / "eval.jsonl")
    by_level = {line["level"]: line["eval/finetune/success"] for line in evals}
    assert by_level == {"falls": 1.0, "stuck": 0.0}
    assert max(line["train_steps"] for line in evals) == 512


def test_plot_writes_every_figure(env, runs, finetunes, tmp_path):
    root, _, _ = runs
    result = run(env, "plot", *(root / m for m in METHODS), finetunes / "multi", finetunes / "single",
                 "--out", tmp_path)
    assert result.returncode == 0, result.stderr
    for name in ("zero_shot_curves", "zero_shot_box", "finetune_multi", "finetune_critic_swap", "finetune_single"):
        with Image.open(tmp_path / f"{name}.png") as image:
            assert image.size[0] > 300 and image.size[1] > 200
    summary = (tmp_path / "summary.md").read_text()
    for method in METHODS:
        assert f"| {method} | train | 50.0 ± 0.0 |" in summary
    assert "dr + plr critic" in summary


BAD_ARGUMENTS = [
    (["train", "--method", "gail", "--out", "{tmp}/a"], "unknown method 'gail'"),
    (["train", "--method", "v-sfl", "--pool", "{tmp}/nowhere.jsonl", "--out", "{tmp}/b"], "nowhere.jsonl"),
    (["train", "--method", "dr", "--pool", "{tmp}/nowhere.jsonl", "--out", "{tmp}/c"], "--pool is for the pool"),
    (["train", "--method", "dr", "--preset", "huge", "--out", "{tmp}/d"], "unknown preset 'huge'"),
    (["train", "--out", "{tmp}/empty", "--resume"], "nothing to resume"),
    (["train", "--method", "dr"], "--out RUN_DIR is required"),
    (["train", "--method", "dr", "--steps", "0", "--out", "{tmp}/e"], "--steps must be an integer >= 1, got 0"),
    (["eval", "{tmp}/empty"], "no checkpoint"),
    (["finetune", "--from", "{tmp}/empty", "--levels", "handmade", "--out", "{tmp}/f"], "no checkpoint"),
    (["finetune", "--from", "scratch", "--levels", "no-such-suite", "--out", "{tmp}/g"], "no-such-suite"),
    (["plot", "{tmp}/empty", "--out", "{tmp}/h"], "not a run folder"),
    (["tensorboard", "{tmp}/empty"], "not a run folder"),
]


def test_bad_arguments_are_one_line_and_exit_2(env, tmp_path):
    (tmp_path / "empty").mkdir()
    commands = [[a.format(tmp=tmp_path) for a in args] for args, _ in BAD_ARGUMENTS]
    for (args, expected), result in zip(BAD_ARGUMENTS, run_all(env, commands, parallel=4)):
        assert result.returncode == 2, (args, result.stdout, result.stderr)
        err = result.stderr.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("vsfl: error: "), (args, result.stderr)
        assert expected in err[0], (args, err[0])


def test_train_pool_with_a_number_python_cannot_read_is_one_line(env, tmp_path):
    """A pool line holds a level: a 400-digit integer (OverflowError in float()), a 5000-digit one
    (past Python's int-digit limit), NaN or nesting past the limit is one line naming the
    file, line and field, exit 2."""
    def record(attempt: int, level: Level) -> str:
        return json.dumps({"attempt": attempt, "status": "accepted", "level": level.to_dict(),
                           "level_hash": level.stable_hash()})  # fmt: skip

    good, second = record(0, FALLS), record(1, STUCK)
    assert '"ball": [[300.0, 480.0, 10.0]]' in second
    cases = {
        "digits400": (second.replace("480.0", "4" * 400), ":2: level.ball[0][1]: number out of range"),
        "digits5000": (second.replace("480.0", "4" * 5000), ":2: level.ball[0][1]: number out of range"),
        "nan": (second.replace("480.0", "NaN"), ":2: level.ball[0][1]: NaN is not a finite number"),
        "deep": (second.replace('"attempt": 1', '"x": ' + "[" * 100_000 + "]" * 100_000 + ', "attempt": 1'),
                 ":2: not a JSON record (nested deeper than 64"),
    }
    commands = []
    for name, (line, _) in cases.items():
        (tmp_path / f"{name}.jsonl").write_text(good + "\n" + line + "\n")
        commands.append(["train", "--method", "v-uniform", "--preset", "tiny", "--pool", tmp_path / f"{name}.jsonl",
                         "--eval-suites", "none", "--out", tmp_path / f"run-{name}"])
    for (name, (_, needle)), result in zip(cases.items(), run_all(env, commands)):
        err = result.stderr.strip().splitlines()
        assert result.returncode == 2 and "Traceback" not in result.stderr, (name, result.stderr[-2000:])
        assert len(err) == 1 and err[0].startswith(f"vsfl: error: {tmp_path / name}.jsonl{needle}"), (name, err)


def test_demo_solves_trains_v_sfl_on_the_default_pool_evaluates_and_plots(env, tmp_path):
    """The README's main job (`make demo` runs it with the cpu preset), here on the tiny preset:
    the plan, a finished V-SFL run on the shipped pool evaluated on every present suite, the
    figures; run again it resumes the finished run (same summary); another preset is refused."""
    result = run(env, "demo", "-o", tmp_path, "--preset", "tiny", "--quiet")
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads(result.stdout)
    assert len(report["solve"]["plan"]) == 2 and report["solve"]["pymunk"]["solved"]
    assert report["train"] == {"run": str(tmp_path / "v-sfl"), "finished": True}
    info = json.loads((tmp_path / "v-sfl" / "run.json").read_text())
    assert info["method"] == "v-sfl" and info["pool"]["path"].endswith("default.jsonl")
    assert {"procedural-shift", "procedural-rotate", "handmade"} <= set(report["summary"])
    assert all(0.0 <= v <= 1.0 for v in report["summary"].values())
    for name in ("zero_shot_curves.png", "zero_shot_box.png", "summary.md", "template_learning.png"):
        assert (tmp_path / "plots" / name).stat().st_size > 0
    template = report["template"]
    assert template["run"] == str(tmp_path / "ppo-template") and template["finished"]
    assert template["steps"] == 1024 and 0.0 <= template["success"] <= 1.0 and 0.0 <= template["random_policy"] <= 1.0
    # The closing sentence states the template's figures, each suite's success against the random
    # policy's (from the headroom files) and the paper-scale command.
    verdict = report["verdict"]
    assert f"{template['success']:.0%} after 1,024 steps" in verdict
    random = json.loads((tmp_path / "plots" / "summary.json").read_text())["headroom"]["procedural-shift"]
    gap = (report["summary"]["procedural-shift"] - random["random_policy"]) * 100
    assert "procedural-shift" in verdict
    assert (abs(gap) > 5) == (f"{abs(gap):.0f} points {'above' if gap > 0 else 'below'} it on procedural-shift" in verdict)
    assert verdict.endswith("(docs/experiments.md)") and "--preset paper" in verdict
    assert "The paper-scale experiment" in result.stderr
    again = run(env, "demo", "-o", tmp_path, "--preset", "tiny", "--quiet")
    assert again.returncode == 0, again.stderr[-3000:]
    assert "resuming" in again.stderr and json.loads(again.stdout)["summary"] == report["summary"]
    other = run(env, "demo", "-o", tmp_path, "--preset", "cpu", "--quiet")
    assert other.returncode == 2 and "pass the same --preset" in other.stderr
