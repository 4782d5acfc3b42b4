"""`vsfl report`: one self-contained HTML file from run and sweep folders.

- on real tiny runs (DR, V-SFL, a multi-task fine-tuning from the DR run; slow tier): the file
  points at nothing outside itself (every src is a data: URI, no href, link or script), holds
  every figure those runs allow (an <img> each) and the tables, the random-policy and solvable
  values of the sets' headroom files, the budget (steps, seeds, wall time) and the model and
  prompt that made the V-SFL run's pool;
- run folders found in sweep folders (a sweep.json, or run folders beneath); a `vsfl sweep`
  folder is one run per method (its seeds together), and its runs that have no evaluation yet
  (not started, or before their first) are named in the report and on stderr, not an error;
- the markdown tables of `vsfl plot` become HTML tables cell for cell;
- bad input (not a run folder, a sweep entry that is not one, -o a folder) is one line, exit 2,
  and an older report is left whole.
"""

from __future__ import annotations

import json
import os
from html.parser import HTMLParser
from pathlib import Path

import pytest
from cli_inprocess import run as cli
from cli_subprocess import run_all

from vsfl.experiments import plots as P
from vsfl.experiments import report as R
from vsfl.experiments.testsets import load_level_set
from vsfl.game.builtin import template

SUITES = "handmade,procedural-shift"


class Parsed(HTMLParser):
    """Every tag with its attributes, and the text."""

    def __init__(self, text: str):
        super().__init__()
        self.tags: list[tuple[str, dict]] = []
        self.text: list[str] = []
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))

    def handle_data(self, data):
        self.text.append(data)

    def count(self, tag: str) -> int:
        return sum(t == tag for t, _ in self.tags)


def assert_self_contained(text: str) -> Parsed:
    parsed = Parsed(text)
    for tag, attrs in parsed.tags:
        assert tag not in ("script", "link", "iframe", "object", "embed"), tag
        for name, value in attrs.items():
            if name in ("src", "href", "srcset", "poster", "data", "action"):
                assert name == "src" and value.startswith("data:image/png;base64,"), (tag, name, value[:60])
    assert "url(" not in text and "@import" not in text
    return parsed


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    cache = tmp_path_factory.mktemp("jax-cache")
    return dict(os.environ, PYTHONWARNINGS="ignore", COLUMNS="200", TF_CPP_MIN_LOG_LEVEL="3",
                XLA_FLAGS="--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true",
                JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")


@pytest.fixture(scope="module")
def tiny_runs(env, tmp_path_factory):
    """A sweep folder holding tiny DR and V-SFL runs (2 seeds), and a fine-tuning run from DR."""
    root = tmp_path_factory.mktemp("runs")
    sweep = root / "sweep"
    common = ["--preset", "tiny", "--seeds", "2", "--eval-suites", SUITES, "--eval-episodes", "2", "--quiet"]
    results = run_all(env, [["train", "--method", "dr", "--out", sweep / "dr", *common],
                            ["train", "--method", "v-sfl", "--out", sweep / "v-sfl", *common]])
    for result in results:
        assert result.returncode == 0, result.stderr
    (done,) = run_all(env, [["finetune", "--from", sweep / "dr", "--levels", "handmade", "--preset", "tiny",
                             "--out", root / "ft-dr", "--eval-episodes", "2", "--quiet"]])
    assert done.returncode == 0, done.stderr
    return sweep, root / "ft-dr"


@pytest.mark.slow
def test_the_report_of_tiny_runs_is_one_self_contained_file_with_every_figure_and_table(env, tiny_runs, tmp_path):
    sweep, finetuned = tiny_runs
    out = tmp_path / "report.html"
    (result,) = run_all(env, [["report", sweep, finetuned, "-o", out]])
    assert result.returncode == 0, result.stderr
    text = out.read_text()
    parsed = assert_self_contained(text)
    # Figures 5.3 and 5.4 (training runs), the pool's learnability (the V-SFL run), 5.7 (multi-task
    # fine-tuning): one <img> each, in report order.
    alts = [attrs.get("alt", "") for tag, attrs in parsed.tags if tag == "img"]
    assert [a.split(":")[0] for a in alts] == ["Figure 5.3", "Figure 5.4", "The training pool's learnability over training",
                                               "Figure 5.7"]
    runs = P.read_runs([sweep / "dr", sweep / "v-sfl"])
    headroom = P.headroom_rows(runs)
    body = " ".join(parsed.text)
    for name in SUITES.split(","):
        h = headroom[name]
        assert h is not None, name  # the shipped suites have current headroom files
        assert f"{100 * h['random_policy']:.1f}" in body and f"{100 * h['solvable']:.1f}" in body
    # the summary table and the bootstrap table of `vsfl plot`, the budget, headroom and pool tables
    assert parsed.count("table") >= 5 and "random policy" in body and "solvable (>=)" in body
    final = P.final_summary(runs[0], "handmade")
    assert f"{100 * final['mean']:.1f} ± {100 * final['se']:.1f}" in body
    steps = int(json.loads((sweep / "dr" / "run.json").read_text())["steps"])
    assert f"{steps:,}" in body and "0, 1" in body  # the budget and the seeds
    assert "wall time" in body
    # The V-SFL run's pool (the shipped default pool): the model and prompt variant that made it.
    assert "gemma-3-270m-q4_k_m" in body and "variation-think" in body
    assert "prompt of variant variation-think" in body and "hole_hard" in body


def test_runs_are_found_in_sweep_folders(tmp_path):
    for name in ("a", "b/c", "b/d"):
        (tmp_path / "tree" / name).mkdir(parents=True)
        (tmp_path / "tree" / name / "run.json").write_text("{}")
    tree = tmp_path / "tree"
    assert R.find_runs([tree]) == [tree / "a", tree / "b/c", tree / "b/d"]
    assert R.find_runs([tree / "b/d", tree]) == [tree / "b/d", tree / "a", tree / "b/c"]  # each once
    listed = tmp_path / "listed"
    listed.mkdir()
    (listed / "sweep.json").write_text(json.dumps({"runs": [{"path": str(tree / "b/c")}, "../tree/a"]}))
    assert R.find_runs([listed]) == [tree / "b/c", listed / "../tree/a"]
    (listed / "sweep.json").write_text(json.dumps([str(tree / "a")]))
    assert R.find_runs([listed]) == [tree / "a"]


def test_the_plot_tables_become_html_tables_cell_for_cell():
    text = ("| run | kind | a |\n|---|---|---:|\n| dr | train | 25.0 ± 0.0 |\n| random policy | headroom | 12.5 |\n\n"
            "Final success, %:\n\n| run | a |\n|---|---:|\n| dr | 25.0 [0.0, 50.0] |\n")
    parsed = Parsed(R.markdown_html(text))
    assert parsed.count("table") == 2 and parsed.count("p") == 1
    cells = [t for t in parsed.text if t.strip()]
    assert cells == ["run", "kind", "a", "dr", "train", "25.0 ± 0.0", "random policy", "headroom", "12.5",
                     "Final success, %:", "run", "a", "dr", "25.0 [0.0, 50.0]"]
    numeric = [attrs.get("class") for tag, attrs in parsed.tags if tag in ("th", "td")]
    assert numeric[:3] == [None, None, "num"]


def _hand_made_run(folder: Path, pool: Path | None = None, seeds=(0, 1)) -> Path:
    """A training run folder with two evaluations of the handmade suite (whose headroom file is
    shipped) by each of `seeds`, and a pool record when `pool` is given."""
    handmade = load_level_set("handmade")
    lines = [{"iteration": i, "seed": s, "train_steps": 512 * i, "score_steps": 0,
              "eval/handmade/success": 0.1 * i + 0.05 * s, "eval/handmade/levels": [0.1 * i + 0.05 * s] * 15}
             for i in (0, 1) for s in seeds]
    folder.mkdir(parents=True)
    info = {"kind": "train", "method": "v-sfl" if pool else "dr", "preset": "tiny", "seeds": list(seeds), "steps": 512,
            "eval": {"sets": {"handmade": 15}, "hashes": {"handmade": handmade.content_hash()}, "episodes": 2}}
    if pool is not None:
        from vsfl.experiments.testsets import level_set, write_levels

        info["pool"] = {"path": str(pool), "hash": "0", "size": 1, "left_out": []}
        write_levels(folder / "pool.json", level_set("pool", [("pool-0000", template())]))
    (folder / "run.json").write_text(json.dumps(info))
    (folder / "eval.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
    (folder / "timing.json").write_text(json.dumps({"seconds": {"chunks": 90.0}, "total_s": 120.0}))
    return folder


def test_a_report_of_hand_made_runs_shows_budget_headroom_and_the_pool_model(tmp_path):
    pool = tmp_path / "pool.jsonl"
    record = {"generator": "vlm", "variant": "shift", "model": "some-model", "base_url": "http://127.0.0.1:1/v1",
              "structured": None, "temperature": 0.7, "max_tokens": 300, "example_name": "hole_hard",
              "example_hash": template().stable_hash(), "images_sent": 0, "sampling": {}, "status": "accepted",
              "level": template().to_dict(), "level_hash": template().stable_hash(), "attempt": 0, "version": 1}
    pool.write_text(json.dumps(record) + "\n")
    runs = [_hand_made_run(tmp_path / "dr"), _hand_made_run(tmp_path / "v", pool)]
    out = R.write_report(runs, tmp_path / "out" / "report.html")
    parsed = assert_self_contained(out.read_text())
    body = " ".join(parsed.text)
    assert parsed.count("img") == 2  # Figures 5.3 and 5.4
    h = P.headroom_rows(P.read_runs(runs))["handmade"]
    assert f"{100 * h['random_policy']:.1f}" in body and f"{100 * h['solvable']:.1f}" in body
    assert "some-model" in body and "http://127.0.0.1:1/v1" in body and "prompt of variant shift" in body
    assert "2.0 min" in body and "4 seed lane(s), 2,048 training steps, 4.0 min" in body
    assert "1 of the 1 pool levels" in body


def test_a_sweep_is_one_run_per_method_and_its_runs_without_an_evaluation_are_named(tmp_path):
    from vsfl.experiments import sweep as sw

    sweep = tmp_path / "sweep"
    runs = [sw.SweepRun("dr", 0), sw.SweepRun("dr", 1), sw.SweepRun("dr", 2), sw.SweepRun("sfl", 0)]
    sw.write_manifest(sweep, sw.SweepSettings(preset="tiny"), runs)
    for run in runs[:3]:
        _hand_made_run(run.folder(sweep), seeds=(2 * run.seed, 2 * run.seed + 1))
    (runs[2].folder(sweep) / "eval.jsonl").write_text("")  # started, no evaluation yet; sfl/seed-0: not started
    out = tmp_path / "report.html"
    result = cli("report", sweep, "-o", out)
    assert result.code == 0, result.stderr
    body = " ".join(assert_self_contained(out.read_text()).text)
    waiting = {runs[2].folder(sweep): "no evaluation yet (eval.jsonl is empty or missing)",
               runs[3].folder(sweep): "has not started (no run.json)"}
    assert "2 run(s) have no evaluation yet" in body and "so they skip these runs" in body
    for folder, why in waiting.items():
        assert f"{folder} : {why}" in body  # <code>folder</code>: why
        assert f"{folder}: {why}" in result.stderr
    # dr is one run: its two evaluated seeds together (4 lanes of the hand-made runs), labelled "dr"
    merged = P.read_runs([sweep], skipped=[])
    assert [r.label for r in merged] == ["dr"] and len(merged[0].parts) == 2
    final = P.final_summary(merged[0], "handmade")
    assert final["lanes"] == 4 and f"{100 * final['mean']:.1f} ± {100 * final['se']:.1f}" in body
    assert "dr (seed-" not in body and "4.0 min" in body  # the two runs' wall times added up
    # nothing evaluated at all: the report says so, draws nothing, and still names the runs
    for run in runs[:2]:
        (run.folder(sweep) / "eval.jsonl").write_text("")
    R.write_report([sweep], out)
    parsed = assert_self_contained(out.read_text())
    assert parsed.count("img") == 0 and "4 run(s) have no evaluation yet" in " ".join(parsed.text)
    assert "there is nothing to draw" in " ".join(parsed.text)


def test_bad_input_is_one_line_and_exit_2_and_an_older_report_stays(tmp_path):
    out = tmp_path / "report.html"
    out.write_text("older report")
    empty = tmp_path / "empty"
    empty.mkdir()
    (tmp_path / "listed").mkdir()
    (tmp_path / "listed" / "sweep.json").write_text(json.dumps({"runs": [str(empty)]}))
    cases = {empty: "not a run folder, and no sweep.json or run folder beneath it",
             tmp_path / "missing": "no such run or sweep folder",
             tmp_path / "listed": "which is not a run folder"}
    for given, message in cases.items():
        result = cli("report", given, "-o", out)
        assert result.code == 2 and message in result.stderr, result.stderr
        assert len(result.stderr.strip().splitlines()) == 1 and "Traceback" not in result.stderr
    run = _hand_made_run(tmp_path / "dr")
    result = cli("report", run, "-o", tmp_path)
    assert result.code == 2 and "is a folder" in result.stderr
    result = cli("report", run)
    assert result.code == 2 and "-o REPORT.html is required" in result.stderr
    result = cli("report", run, "-o", out, "--ground", empty)
    assert result.code == 2 and "not a `vsfl ground` output folder" in result.stderr
    assert out.read_text() == "older report"


@pytest.mark.slow
def test_a_ground_folder_adds_its_histograms_and_comparison_table(tmp_path):
    ground = tmp_path / "ground"
    result = cli("ground", "random:3", "handmade", "--out", ground, "--rollouts", "5")
    assert result.code == 0, result.stderr
    run = _hand_made_run(tmp_path / "dr")
    out = R.write_report([run], tmp_path / "report.html", ground=[ground])
    parsed = assert_self_contained(out.read_text())
    alts = [attrs.get("alt", "") for tag, attrs in parsed.tags if tag == "img"]
    assert alts[:2] == [R.FIGURES["zero_shot_curves.png"], R.FIGURES["zero_shot_box.png"]]
    assert alts[2] == R.GROUND_FIGURES["histogram.png"] and len(alts) == 5  # all pools, then one per pool
    summary = json.loads((ground / "summary.json").read_text())
    body = " ".join(parsed.text)
    for row in summary["comparison"]:
        assert row["pool"] in body and f"{100 * row['random_mean_success']:.1f}%" in body
