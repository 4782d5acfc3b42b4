"""`vsfl view`: the JSON API on small pools, suites, a hand-written run and sweep (always run),
bad input (one line, exit 2), and the pages in a real headless Chromium driven by selenium:
every page loads with no console error, the gallery shows one tile per level, the replay's
frames advance, and a screenshot of every page is not blank. The browser tests skip, saying
why, only where selenium or the system's chromium and chromedriver are missing (.ci/run
installs them with apt). A tiny real training run (slow tier) checks the run page's API on
real files and a policy replay from its checkpoint, in the API and in the browser.
"""

from __future__ import annotations

import io
import json
import os
import re
import shutil
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from vsfl.errors import UserError
from vsfl.experiments.testsets import load_level_set
from vsfl.game.level import Level
from vsfl.game.plans import simulate_plan_pymunk
from vsfl.game.render import render_level
from vsfl.generators.suites import load_suite, suites_dir
from vsfl.view.app import App
from vsfl.view.server import make_server, serve_in_thread, url_of

POOLS = Path(__file__).resolve().parents[1] / "src" / "vsfl" / "data" / "pools"
LOG_LINES = 12  # the first 12 attempts of the shipped vlm-shift pool: 9 accepted, 3 rejected


def lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def get(app: App, url: str):
    status, kind, body, _ = app.handle(url)
    return status, (json.loads(body) if kind == "application/json" else body)


def ok(app: App, url: str):
    status, data = get(app, url)
    assert status == 200, data
    return data


# ------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def small_pool(tmp_path_factory) -> Path:
    """A pool of the first attempts of the shipped vlm-shift log: NAME.jsonl, NAME.log.jsonl,
    and a scores file with one level scored."""
    folder = tmp_path_factory.mktemp("pool")
    log = (POOLS / "vlm-shift.log.jsonl").read_text().splitlines(keepends=True)[:LOG_LINES]
    (folder / "small.log.jsonl").write_text("".join(log))
    (folder / "small.jsonl").write_text("".join(line for line in log if json.loads(line)["status"] == "accepted"))
    first = Level.from_dict(json.loads(log[0])["level"]).stable_hash()
    (folder / "small.scores.jsonl").write_text(json.dumps({"version": 1, "kind": "score", "level_hash": first,
                                                           "status": "scored", "score": 87}) + "\n")
    return folder / "small.jsonl"


def handmade_hash() -> str:
    return load_level_set("handmade").content_hash()


def write_run(folder: Path, method: str = "v-sfl", seeds=(0, 1)) -> Path:
    """A hand-written run folder: run.json, metrics.jsonl (4 iterations per seed), eval.jsonl
    (3 evaluations of the handmade suite per seed, per-level rates given below), pool.json (3
    handmade levels) and buffer.jsonl (V-SFL pool indices)."""
    folder.mkdir(parents=True)
    named = load_suite("handmade")
    (folder / "run.json").write_text(json.dumps({
        "kind": "train", "method": method, "preset": "tiny", "seeds": list(seeds), "steps": 1024,
        "curriculum": {"type": "VSFLConfig"}, "pool": {"path": "x", "size": 3, "hash": "h"},
        "eval": {"suites": ["handmade"], "levels": [], "episodes": 2, "every": 2, "greedy": False,
                 "sets": {"handmade": 15}, "hashes": {"handmade": handmade_hash()}}}))
    (folder / "pool.json").write_text(json.dumps({"name": "default", "levels": [
        {"name": f"default-{i:04d}", "level": named[i][1].to_dict()} for i in range(3)]}))
    metrics = []
    for it in range(1, 5):
        for seed in seeds:
            metrics.append({"iteration": it, "seed": seed, "charts/train_steps": 256 * it,
                            "losses/total": None if it == 2 else 1.0 / it + seed,
                            "curriculum/train_success_rate": 0.1 * it})
    (folder / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in metrics))
    evals = []
    for e, it in enumerate((0, 2, 4)):
        for seed in seeds:
            rates = [round((e + seed) / 4 if k == 0 else (0.5 if k == 1 else 0.0), 4) for k in range(15)]
            evals.append({"iteration": it, "seed": seed, "train_steps": 512 * e, "score_steps": 0, "episodes": 2,
                          "greedy": False, "eval/handmade/success": float(np.mean(rates)),
                          "eval/handmade/levels": rates})
    (folder / "eval.jsonl").write_text("".join(json.dumps(x) + "\n" for x in evals))
    buffer = []
    for it in (0, 2, 4):
        for seed in seeds:
            buffer.append({"iteration": it, "seed": seed, "train_steps": 128 * it, "score": "weight",
                           "size": 0 if it == 0 else 3, "scores": [] if it == 0 else [0.1, 0.5, 0.3],
                           "pool_indices": [] if it == 0 else [2, 0, 1],
                           "success": [] if it == 0 else [0.9, 0.3, 0.6]})
    (folder / "buffer.jsonl").write_text("".join(json.dumps(x) + "\n" for x in buffer))
    return folder


@pytest.fixture(scope="module")
def sweep(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("sweep")
    write_run(root / "a")
    write_run(root / "b", seeds=(0,))
    (root / "sweep.json").write_text(json.dumps({"runs": ["a", {"path": "b"}]}))
    return root


@pytest.fixture(scope="module")
def app(small_pool, sweep) -> App:
    return App([str(small_pool), "handmade", str(sweep / "a"), str(sweep)])


# ------------------------------------------------------------------------------ what an argument is
def test_each_argument_becomes_a_collection_run_or_sweep(app, small_pool, sweep):
    items = ok(app, "/api/items")
    kinds = {c["name"]: c["kind"] for c in items["collections"]}
    assert kinds == {"small": "pool", "handmade": "suite"}
    assert [r["name"] for r in items["runs"]] == ["a", "b"]  # run a given twice (alone, in the sweep): once
    assert [(w["name"], len(w["runs"])) for w in items["sweeps"]] == [(sweep.name, 2)]


def test_default_arguments_are_the_shipped_pool_and_every_suite():
    app = App([])
    names = [c.name for c in app.collections.values()]
    assert names[0] == "default" and app.collections["c0"].kind == "pool"
    present = sorted(p.stem for p in suites_dir().glob("*.json") if not p.name.endswith(".headroom.json"))
    assert sorted(names[1:]) == present


@pytest.mark.parametrize("spec, message", [
    ("no/such/pool.jsonl", "no such file or folder"),
    ("no-such-suite", "not a suite"),
])
def test_bad_arguments_are_one_line_errors(spec, message):
    with pytest.raises(UserError, match=message):
        App([spec])


def test_a_folder_with_no_run_and_a_file_of_another_kind_are_refused(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="not a pool, suite, run or sweep"):
        App([str(tmp_path / "empty")])
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(UserError, match="not a pool"):
        App([str(tmp_path / "notes.txt")])
    (tmp_path / "bad.json").write_text('{"block": []}')
    with pytest.raises(UserError):
        App([str(tmp_path / "bad.json")])


def test_command_line_bad_input_exits_2_with_one_line(tmp_path):
    from cli_inprocess import run

    result = run("view", tmp_path / "missing")
    assert result.code == 2
    assert result.stderr.strip().count("\n") == 0 and "no such file or folder" in result.stderr


@pytest.mark.slow
def test_the_command_serves_on_loopback_and_prints_its_url(tmp_path):
    import subprocess
    import sys

    process = subprocess.Popen([sys.executable, "-m", "vsfl.cli", "view", "handmade"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    try:
        line = process.stdout.readline()
        match = re.match(r"vsfl view: (http://127\.0\.0\.1:(\d+)/) ", line)
        assert match and int(match.group(2)) > 0, line + process.stderr.read() if process.poll() is not None else line
        items = json.loads(urllib.request.urlopen(match.group(1) + "api/items", timeout=60).read())
        assert [c["name"] for c in items["collections"]] == ["handmade"]
    finally:
        process.terminate()
        process.wait(timeout=60)


# ------------------------------------------------------------------------------ pools and suites
def test_pool_rows_carry_source_headroom_and_score(app, small_pool):
    data = ok(app, "/api/collection/c0")
    accepted = lines(small_pool)
    assert data["levels"] == len(data["rows"]) == len(accepted) == 9
    measured: dict[str, list[dict]] = {}  # every suite's headroom entries, by level hash
    for path in sorted(suites_dir().glob("*.headroom.json")):
        for entry in json.loads(path.read_text())["levels"]:
            measured.setdefault(entry["hash"], []).append(entry)
    for row, record in zip(data["rows"], accepted):
        assert row["hash"] == record["level_hash"] and row["generator"] == "vlm"
        assert row["model"] == "gemma-3-270m-q4_k_m" and row["variant"] == "shift"
        assert row["attempt"] == record["attempt"] and row["seed"] == record["seed"]
        # the same level is in the vlm-shift suite (some in another suite too): their headroom
        # files measured it, and the successes are pooled over all their rollouts
        entries = measured[row["hash"]]
        assert row["random_success"] == pytest.approx(sum(e["random_successes"] for e in entries) /
                                                      sum(e["random_rollouts"] for e in entries))
        assert row["solvable"] == ("yes" if any(e["solvable"] == "yes" for e in entries) else entries[0]["solvable"])
        assert row["blocks"] == len(record["level"]["block"])
    assert any(len(measured[row["hash"]]) > 1 for row in data["rows"])  # the pooled case is tested
    assert [row["vlm_score"] for row in data["rows"]] == [87] + [None] * 8
    assert data["vlm_score_known"] == 1 and data["vlm_score_mean"] == 87


def test_attempt_log_counts_every_attempt_and_reason(app, small_pool):
    log = ok(app, "/api/collection/c0/log")
    records = lines(small_pool.with_name("small.log.jsonl"))
    assert log["attempts"] == len(log["rows"]) == LOG_LINES
    assert log["by_status"] == {"accepted": 9, "rejected": 3}
    expected: dict[str, int] = {}
    for r in records:
        if r["status"] == "rejected":
            expected[r["reason"]] = expected.get(r["reason"], 0) + 1
    assert log["by_reason"] == expected
    assert [row["attempt"] for row in log["rows"]] == [r["attempt"] for r in records]
    assert all(row["reason"] and row["detail"] for row in log["rows"] if row["status"] == "rejected")


def test_suite_rows_match_its_headroom_file(app):
    data = ok(app, "/api/collection/c1")
    assert data["kind"] == "suite" and data["levels"] == 15
    entries = json.loads((suites_dir() / "handmade.headroom.json").read_text())["levels"]
    assert [r["name"] for r in data["rows"]] == [e["name"] for e in entries]
    assert data["rows"][0]["random_success"] == 0.116 and data["rows"][0]["solvable"] == "yes"
    assert data["rows"][0]["plan"] == [[0.0, 1], [2.8, 0]]
    assert data["solvable_yes"] == sum(e["solvable"] == "yes" for e in entries)
    assert data["random_success_mean"] == pytest.approx(np.mean([e["random_success"] for e in entries]))
    assert ok(app, "/api/collection/c1/log")["attempts"] == 0  # a suite has no attempt log


def test_ground_output_gives_pool_levels_their_random_success(tmp_path):
    pool = tmp_path / "two.jsonl"
    pool.write_text("".join((POOLS / "default.jsonl").read_text().splitlines(keepends=True)[:2]))
    digests = [r["level_hash"] for r in lines(pool)]
    ground = tmp_path / "ground"
    ground.mkdir()
    (ground / "two.levels.json").write_text(json.dumps({"levels": [{"index": 1, "hash": digests[1],
                                                                    "success_rate": 0.25}]}))
    app = App([str(pool)], ground=[ground])
    rows = ok(app, "/api/collection/c0")["rows"]
    assert [r["random_success"] for r in rows] == [None, 0.25] and rows[1]["solvable"] is None
    with pytest.raises(UserError, match="not a `vsfl ground` output folder"):
        App([str(pool)], ground=[tmp_path])


def test_level_endpoint_and_pictures(app):
    level = ok(app, "/api/collection/c1/level/0")
    assert level["row"]["name"] == "hm01-mirror"
    assert Level.from_dict(level["level"]) == load_suite("handmade")[0][1]
    assert level["plans"][0]["plan"] == [[0.0, 1], [2.8, 0]] and level["plans"][-1]["plan"] == []
    assert [p["run"] for p in level["policies"]] == []  # the hand-written runs hold no checkpoint
    status, png = get(app, "/api/collection/c1/level/0/picture.png?size=160")
    image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    assert status == 200 and image.shape == (160, 160, 3)
    assert np.array_equal(image, np.asarray(render_level(load_suite("handmade")[0][1], size=160)))  # vsfl render's picture
    assert get(app, "/api/collection/c1/level/15")[0] == 400  # past the end
    assert get(app, "/api/collection/c9")[0] == 404
    assert get(app, "/api/collection/c1/level/0/picture.png?size=5")[0] == 400


# ------------------------------------------------------------------------------ replays
def test_plan_replay_matches_the_pymunk_reference(app):
    plan = [[0.0, 1], [2.8, 0]]
    meta = ok(app, f"/api/replay?collection=c1&level=0&plan={json.dumps(plan)}")
    reference = simulate_plan_pymunk(load_suite("handmade")[0][1], plan)
    assert meta["solved"] and reference.solved
    assert meta["time_s"] == pytest.approx(reference.time_s, abs=1e-4)
    assert [(c["frame"], c["block"]) for c in meta["clicks"]] == [(0, 1), (168, 0)]
    assert meta["frames"] == len(meta["times"]) == -(-round(reference.time_s * 60) // 4) + 1
    assert meta["times"][0] == 0 and meta["times"][-1] == pytest.approx(reference.time_s, abs=1e-4)
    assert meta["clicks"][1]["shown_frame"] == 42  # physics frame 168 is shown frame 168 / 4
    first = get(app, f"/api/replay/{meta['id']}/frame/0.png")[1]
    last = get(app, f"/api/replay/{meta['id']}/frame/{meta['frames'] - 1}.png")[1]
    assert first != last and Image.open(io.BytesIO(first)).size == (300, 300)
    status, gif = get(app, f"/api/replay/{meta['id']}/replay.gif")
    assert status == 200 and gif[:6] == b"GIF89a" and Image.open(io.BytesIO(gif)).n_frames > 10


def test_replay_of_no_clicks_is_not_solved_and_lasts_15_s(app):
    meta = ok(app, "/api/replay?collection=c1&level=0&plan=[]")
    assert not meta["solved"] and meta["time_s"] == 15.0 and meta["clicks"] == [] and meta["frames"] == 226


@pytest.mark.parametrize("query, message", [
    ("collection=c1&level=0&plan=[[0.0,", "not JSON"),
    ("collection=c1&level=0&plan=[[0.0,2]]", "fixed"),
    ("collection=c1&level=0", "give plan"),
    ("collection=c1&level=0&run=r0", "no checkpoint"),
])
def test_bad_replay_requests_are_one_line_errors(app, query, message):
    status, data = get(app, f"/api/replay?{query}")
    assert status == 400 and message in data["error"] and "\n" not in data["error"]
    assert get(app, "/api/replay/p999/frame/0.png")[0] == 400


# ------------------------------------------------------------------------------ runs and sweeps
def test_run_training_curves(app):
    run = ok(app, "/api/run/r0")
    assert run["method"] == "v-sfl"
    assert run["metrics"] == ["charts/train_steps", "curriculum/train_success_rate", "losses/total"]
    assert run["final_success"]["handmade"] == pytest.approx(np.mean([
        np.mean([(2 + s) / 4, 0.5] + [0.0] * 13) for s in (0, 1)]))
    curve = ok(app, "/api/run/r0/metric?name=losses/total")
    by_lane = {s["lane"]: s["points"] for s in curve["series"]}
    assert by_lane == {"seed 0": [[256, 1.0], [768, 1 / 3], [1024, 0.25]],  # iteration 2's null is left out
                       "seed 1": [[256, 2.0], [768, 1 / 3 + 1], [1024, 1.25]]}
    assert get(app, "/api/run/r0/metric?name=nope")[0] == 400


def test_run_evaluations_and_heat_map(app):
    evals = ok(app, "/api/run/r0/evaluations")
    (handmade,) = evals["sets"]
    assert handmade["set"] == "handmade" and handmade["levels"] == 15 and evals["iterations"] == [0, 2, 4]
    assert [e["train_steps"] for e in handmade["evals"]] == [0, 512, 1024]
    mean = handmade["matrix"]["mean"]
    assert len(mean) == 15 and all(len(row) == 3 for row in mean)
    assert mean[0] == pytest.approx([(0 + 1) / 8, (1 + 2) / 8, (2 + 3) / 8])  # (e + seed) / 4, mean of 2 seeds
    assert mean[1] == [0.5] * 3 and mean[2] == [0.0] * 3
    assert handmade["matrix"]["seed 1"][0] == [0.25, 0.5, 0.75]
    run = ok(app, "/api/run/r0")
    cid = run["collections"]["sets"]["handmade"]
    assert cid == "c1"  # the same levels as the handmade suite given on the command line
    assert run["headroom"]["handmade"]["random_policy"] == pytest.approx(
        ok(app, "/api/collection/c1")["random_success_mean"])


def test_run_buffer_snapshots_point_at_pool_levels(app):
    data = ok(app, "/api/run/r0/buffer")
    assert [(s["iteration"], s["lane"], s["size"]) for s in data["snapshots"]] == [
        (0, "seed 0", 0), (0, "seed 1", 0), (2, "seed 0", 3), (2, "seed 1", 3), (4, "seed 0", 3), (4, "seed 1", 3)]
    last = data["snapshots"][-1]
    assert [e["score"] for e in last["entries"]] == [0.5, 0.3, 0.1]  # highest first
    assert [e["pool_index"] for e in last["entries"]] == [0, 1, 2]
    assert [e["success"] for e in last["entries"]] == [0.3, 0.6, 0.9]
    pool = data["collections"]["pool"]
    assert all(e["collection"] == pool and e["index"] == e["pool_index"] for e in last["entries"])
    assert last["mean_score"] == pytest.approx(0.3)
    assert ok(app, f"/api/collection/{pool}")["kind"] in ("suite", "run-pool")


def test_sweep_lists_its_runs(app):
    sweep = ok(app, "/api/sweep/w0")
    assert [r["name"] for r in sweep["runs"]] == ["a", "b"] and [len(r["seeds"]) for r in sweep["runs"]] == [2, 1]


def test_sweep_without_sweep_json_is_every_run_below_it(tmp_path):
    write_run(tmp_path / "x" / "one")
    write_run(tmp_path / "x" / "deeper" / "two")
    app = App([str(tmp_path / "x")])
    assert sorted(r.name for r in app.runs.values()) == ["one", "two"]


def test_a_vsfl_sweep_shows_its_started_runs_by_method_and_seed_and_names_the_others(tmp_path):
    from vsfl.experiments import sweep as sw

    runs = [sw.SweepRun("dr", 0), sw.SweepRun("dr", 1), sw.SweepRun("sfl", 0)]
    sw.write_manifest(tmp_path / "s", sw.SweepSettings(preset="tiny"), runs)
    write_run(runs[0].folder(tmp_path / "s"), method="dr", seeds=(0,))
    write_run(runs[2].folder(tmp_path / "s"), method="sfl", seeds=(0,))
    app = App([str(tmp_path / "s")])
    sweep = ok(app, "/api/sweep/w0")
    assert [r["name"] for r in sweep["runs"]] == ["dr/seed-0", "sfl/seed-0"] and sweep["not_started"] == ["dr/seed-1"]


def test_a_runs_iphyre_test_set_is_found_with_its_pymunk_games():
    from vsfl.view.app import _suite_levels

    iphyre = load_level_set("iphyre", allow_pymunk=True)  # as an evaluation during training holds it
    found = _suite_levels("iphyre")
    assert [n for n, _ in found] == iphyre.names and len(found) == 40
    assert [lv.stable_hash() for _, lv in found] == [lv.stable_hash() for lv in iphyre.levels]
    assert [n for n, _ in _suite_levels("handmade")] == load_level_set("handmade").names
    app = App(["iphyre"])  # the level page says which backend a policy replay plays on
    fast, slow = ok(app, "/api/collection/c0/level/0"), ok(app, "/api/collection/c0/level/30")
    assert fast["batched_backend"] and fast["batched_refusal"] is None
    assert not slow["batched_backend"] and "balls" in slow["batched_refusal"]


# ------------------------------------------------------------------------------ an online V-SFL run
def online_level(x: float) -> Level:
    from vsfl.game.builtin import template

    return Level.from_dict({**template().to_dict(), "ball": [[x, 120, 20]]})


ONLINE_LEVELS = [online_level(x) for x in (300, 310, 320)]


def write_online_run(folder: Path) -> Path:
    """`write_run`'s run as an online V-SFL run (`vsfl.experiments.online_files`'s files):
    online/levels.jsonl accepts three levels (the third still waits: not in the pool);
    online_pool.jsonl adds the first two as pool levels 3 and 4 (after iterations 2 and 3,
    prompted by the examples of iterations 0 and 2); the last buffer snapshot holds pool levels
    2, 0, 1, 3 and 4, and 5, which no file names."""
    from vsfl.experiments import online_files as F
    from vsfl.generators.vlm.pool import PoolWriter

    write_run(folder, seeds=(0,))
    pool = json.loads((folder / "pool.json").read_text())["levels"]
    example_hashes = [Level.from_dict(pool[2]["level"]).stable_hash(), Level.from_dict(pool[0]["level"]).stable_hash()]
    with PoolWriter(folder / F.LEVELS_FILE, folder / F.ATTEMPTS_FILE, checksum=True) as writer:
        for attempt, (level, examples_iteration) in enumerate(zip(ONLINE_LEVELS, (0, 2, 4))):
            writer.add({"attempt": attempt, "status": "accepted", "generator": "vlm-online", "variant": "online-think",
                        "model": "scripted", "seed": 100 + attempt, "level": level.to_dict(),
                        "level_hash": level.stable_hash(), "examples_iteration": examples_iteration,
                        "example_hashes": example_hashes, "example_success": [0.5, 0.25],
                        "random_success": 0.125 * (attempt + 1), "random_rollouts": 8})
    (folder / F.ADDED_FILE).write_text("".join(json.dumps(
        {"iteration": 2 + k, "index": 3 + k, "level_hash": level.stable_hash(), "entry": k,
         "examples_iteration": 2 * k, "random_success": 0.125 * (k + 1), "attempt": k}) + "\n"
        for k, level in enumerate(ONLINE_LEVELS[:2])))
    buffer = [{"iteration": 4, "seed": 0, "train_steps": 512, "score": "weight", "size": 6,
               "scores": [0.1, 0.5, 0.3, 0.9, 0.7, 0.2], "pool_indices": [2, 0, 1, 3, 4, 5],
               "success": [0.9, 0.3, 0.6, 0.5, 0.25, 0.0]}]
    (folder / "buffer.jsonl").write_text("".join(json.dumps(x) + "\n" for x in buffer))
    record = json.loads((folder / "run.json").read_text())
    record["online"] = {"base_url": None, "model": None, "capacity": 8}
    (folder / "run.json").write_text(json.dumps(record))
    return folder


@pytest.fixture(scope="module")
def online_run(tmp_path_factory) -> Path:
    return write_online_run(tmp_path_factory.mktemp("online") / "v-sfl-online")


def test_an_online_runs_buffer_entries_past_the_initial_pool_open_the_levels_added_online(online_run):
    app = App([str(online_run)])
    data = ok(app, "/api/run/r0/buffer")
    pool, online = data["collections"]["pool"], data["collections"]["online"]
    assert online is not None and ok(app, "/api/run/r0")["collections"]["online"] == online
    entries = {e["pool_index"]: e for e in data["snapshots"][-1]["entries"]}
    assert [(entries[i]["collection"], entries[i]["index"]) for i in (0, 1, 2)] == [(pool, 0), (pool, 1), (pool, 2)]
    assert [(entries[i]["collection"], entries[i]["index"]) for i in (3, 4)] == [(online, 0), (online, 1)]
    assert "collection" not in entries[5]  # no file names pool level 5
    collection = ok(app, f"/api/collection/{online}")
    assert collection["kind"] == "online" and collection["levels"] == 2  # the third level still waits
    rows = collection["rows"]
    assert [r["hash"] for r in rows] == [lv.stable_hash() for lv in ONLINE_LEVELS[:2]]
    assert [r["pool_index"] for r in rows] == [3, 4] and [r["added_after_iteration"] for r in rows] == [2, 3]
    assert [r["random_success"] for r in rows] == [0.125, 0.25]  # the worker's grounding
    assert [(r["generator"], r["seed"]) for r in rows] == [("vlm-online", 100), ("vlm-online", 101)]
    level = ok(app, f"/api/collection/{online}/level/1")
    assert Level.from_dict(level["level"]) == ONLINE_LEVELS[1]
    provenance = level["online"]
    assert (provenance["run"], provenance["pool_index"], provenance["added_after_iteration"],
            provenance["examples_iteration"]) == ("r0", 4, 3, 2)
    assert [(e["collection"], e["index"], e["success"]) for e in provenance["examples"]] == [(pool, 2, 0.5),
                                                                                                (pool, 0, 0.25)]
    assert ok(app, f"/api/collection/{pool}/level/0")["online"] is None
    status, png = get(app, f"/api/collection/{online}/level/0/picture.png?size=160")
    assert status == 200 and np.array_equal(np.asarray(Image.open(io.BytesIO(png)).convert("RGB")),
                                            np.asarray(render_level(ONLINE_LEVELS[0], size=160)))
    meta = ok(app, f"/api/replay?collection={online}&level=0&plan=[]")  # replayable like a pool level
    assert meta["mode"] == "plan" and meta["frames"] > 1


def test_an_online_runs_view_follows_the_levels_it_adds(tmp_path):
    from vsfl.experiments import online_files as F

    run = write_online_run(tmp_path / "run")
    app = App([str(run)])
    online = ok(app, "/api/run/r0/buffer")["collections"]["online"]
    assert ok(app, f"/api/collection/{online}")["levels"] == 2
    with open(run / F.ADDED_FILE, "a") as f:  # the trainer takes up the third level as pool level 5
        f.write(json.dumps({"iteration": 4, "index": 5, "level_hash": ONLINE_LEVELS[2].stable_hash(), "entry": 2,
                            "examples_iteration": 4}) + "\n")
    entries = {e["pool_index"]: e for e in ok(app, "/api/run/r0/buffer")["snapshots"][-1]["entries"]}
    assert (entries[5]["collection"], entries[5]["index"]) == (online, 2)
    assert ok(app, f"/api/collection/{online}/level/2")["online"]["examples_iteration"] == 4


def test_a_run_without_online_levels_has_no_online_collection(tmp_path):
    from vsfl.experiments import online_files as F

    app = App([str(write_run(tmp_path / "static"))])
    assert ok(app, "/api/run/r0/buffer")["collections"]["online"] is None
    run = write_online_run(tmp_path / "damaged")
    (run / F.LEVELS_FILE).write_text("")  # levels.jsonl lost: online_pool.jsonl's levels cannot be found
    app = App([str(run)])
    data = ok(app, "/api/run/r0/buffer")
    assert data["collections"]["online"] is None
    assert any("pool level 3" in note and "not in online/levels.jsonl" in note for note in data["collections"]["notes"])
    assert all("collection" not in e for e in data["snapshots"][-1]["entries"] if e["pool_index"] >= 3)


# ------------------------------------------------------------------------------ the server
def test_server_serves_the_page_static_files_and_api(app):
    server = make_server(app, port=0)
    serve_in_thread(server)
    try:
        url = url_of(server)
        assert url.startswith("http://127.0.0.1:")
        page = urllib.request.urlopen(url).read().decode()
        assert "/static/app.js" in page and "http://" not in page and "https://" not in page
        for name in ("app.js", "style.css", "favicon.svg"):
            assert urllib.request.urlopen(url + "static/" + name).status == 200
        assert json.loads(urllib.request.urlopen(url + "api/items").read())["runs"]
        for missing in ("static/../app.py", "static/nope.js", "elsewhere"):
            with pytest.raises(urllib.error.HTTPError) as caught:
                urllib.request.urlopen(url + missing)
            assert caught.value.code == 404
    finally:
        server.shutdown()
        server.server_close()
    assert server.errors == []


def test_the_static_files_load_nothing_from_the_network():
    from importlib import resources

    folder = resources.files("vsfl.view").joinpath("static")
    names = sorted(item.name for item in folder.iterdir())
    assert names == ["app.js", "favicon.svg", "index.html", "style.css"]
    for name in names:
        text = folder.joinpath(name).read_text()
        for found in ("https://", "http://", "//cdn", "@import"):
            assert found not in text.replace("http://www.w3.org/2000/svg", ""), (name, found)


# ------------------------------------------------------------------------------ the browser
def find_browser() -> tuple[str, str]:
    """(chromium, chromedriver) paths, or skip saying what is missing."""
    try:
        import selenium  # noqa: F401
    except ImportError:
        pytest.skip("selenium is not installed (pip install 'vsfl[test]')")
    chromium = next((p for p in (os.environ.get("VSFL_CHROMIUM"), shutil.which("chromium"),
                                 shutil.which("chromium-browser"), shutil.which("google-chrome")) if p), None)
    driver = next((p for p in (os.environ.get("VSFL_CHROMEDRIVER"), shutil.which("chromedriver"),
                               "/usr/lib/chromium/chromedriver") if p and os.path.exists(p)), None)
    if chromium is None or driver is None:
        pytest.skip(f"no headless browser: {'chromium' if chromium is None else 'chromedriver'} not found "
                    "(apt-get install chromium chromium-driver; .ci/run does)")
    return chromium, driver


@pytest.fixture(scope="module")
def browser():
    chromium, driver = find_browser()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for argument in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
                     "--window-size=1280,1000", "--no-first-run", "--disable-extensions"):
        options.add_argument(argument)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    os.environ.setdefault("SE_AVOID_STATS", "true")
    browser = webdriver.Chrome(service=Service(executable_path=driver), options=options)
    browser.set_page_load_timeout(120)
    yield browser
    browser.quit()


@pytest.fixture(scope="module")
def served(app):
    server = make_server(app, port=0)
    serve_in_thread(server)
    yield url_of(server), server
    server.shutdown()
    server.server_close()
    assert server.errors == []


def wait_for(browser, condition, timeout: float = 120.0, what: str = ""):
    from selenium.webdriver.support.ui import WebDriverWait

    return WebDriverWait(browser, timeout, poll_frequency=0.2).until(lambda d: condition(d), message=what)


def open_page(browser, url: str, ready: str) -> None:
    """Load `url` and wait until the element `ready` (CSS) or a page error is shown."""
    from selenium.webdriver.common.by import By

    browser.get(url)
    wait_for(browser, lambda d: d.find_elements(By.CSS_SELECTOR, ready) or d.find_elements(By.ID, "page-error"),
             what=f"{url}: {ready}")
    errors = browser.find_elements(By.ID, "page-error")
    assert not errors, errors[0].text


def images_loaded(browser, css: str) -> bool:
    return browser.execute_script(
        "const imgs = [...document.querySelectorAll(arguments[0])].filter(i => i.getBoundingClientRect().top < innerHeight);"
        "return imgs.length > 0 && imgs.every(i => i.complete && i.naturalWidth > 0);", css)


def check_clean_and_not_blank(browser, shots: Path, name: str, min_colours: int = 40) -> None:
    """No console error so far, and a screenshot of the page with more than `min_colours`
    colours (a blank or error page has a handful)."""
    severe = [entry for entry in browser.get_log("browser") if entry["level"] == "SEVERE"]
    assert not severe, severe
    from selenium.webdriver.common.by import By

    shown = re.findall(r"(?<![A-Za-z])(?:null|undefined|NaN|\[object)", browser.find_element(By.TAG_NAME, "main").text)
    assert not shown, f"{name}: a missing value printed as {shown[0]}"
    png = browser.get_screenshot_as_png()
    shots.mkdir(parents=True, exist_ok=True)
    (shots / f"{name}.png").write_bytes(png)
    image = Image.open(io.BytesIO(png)).convert("RGB")
    colours = image.getcolors(maxcolors=1 << 20)
    assert colours is not None and len(colours) > min_colours, f"{name}: {len(colours or [])} colours"
    counts = sorted(c for c, _ in colours)
    assert counts[-1] < 0.97 * image.width * image.height, f"{name}: one colour fills the page"


@pytest.mark.slow
def test_pages_in_a_headless_browser(browser, served, app, tmp_path):
    from selenium.webdriver.common.by import By

    url, _ = served
    shots = tmp_path / "screenshots"
    open_page(browser, url, "#collections")
    assert len(browser.find_elements(By.CSS_SELECTOR, "#collections tr")) == 1 + len(app.collections)
    check_clean_and_not_blank(browser, shots, "home")

    # the gallery: one tile per level; filters change the count
    open_page(browser, url + "#/collection/c0", "#gallery .tile")
    tiles = browser.find_elements(By.CSS_SELECTOR, "#gallery .tile")
    assert len(tiles) == app.collections["c0"].size == 9
    assert browser.find_element(By.ID, "shown-count").text == "9 of 9 levels shown"
    wait_for(browser, lambda d: images_loaded(d, "#gallery img"), what="thumbnails")
    check_clean_and_not_blank(browser, shots, "pool-gallery")
    vlm = browser.find_element(By.ID, "filter-vlm-min")
    vlm.send_keys("50")
    wait_for(browser, lambda d: len(d.find_elements(By.CSS_SELECTOR, "#gallery .tile")) == 1, what="filter")
    open_page(browser, url + "#/collection/c0/log", "#log-table tr")
    assert len(browser.find_elements(By.CSS_SELECTOR, "#log-table tr")) == 1 + LOG_LINES
    check_clean_and_not_blank(browser, shots, "pool-log")

    open_page(browser, url + "#/collection/c1", "#gallery .tile")
    assert len(browser.find_elements(By.CSS_SELECTOR, "#gallery .tile")) == 15
    wait_for(browser, lambda d: images_loaded(d, "#gallery img"), what="thumbnails")
    check_clean_and_not_blank(browser, shots, "suite-gallery")

    # a level: replay its solving plan; the frames advance
    open_page(browser, url + "#/level/c1/0", "#play-plan")
    assert json.loads(browser.find_element(By.ID, "level-json").text) == load_suite("handmade")[0][1].to_dict()
    browser.find_element(By.ID, "play-plan").click()

    def frame(d) -> int:
        return int(d.find_element(By.ID, "replay-frame").get_attribute("data-frame"))

    wait_for(browser, lambda d: frame(d) >= 0, what="replay")
    browser.set_script_timeout(30)
    # sampled in the page every 100 ms for 2 s: the index moves forward (the player loops at the end)
    seen = browser.execute_async_script(
        "const done = arguments[arguments.length - 1], img = document.getElementById('replay-frame'), out = [];"
        "const t = setInterval(() => { out.push(Number(img.dataset.frame));"
        " if (out.length >= 20) { clearInterval(t); done(out); } }, 100);")
    steps = np.diff(seen)
    assert len(set(seen)) >= 5 and (steps < 0).sum() <= 1 and (steps > 0).sum() >= 5, seen
    assert "/frame/" in browser.find_element(By.ID, "replay-frame").get_attribute("src")
    assert len(browser.find_elements(By.CSS_SELECTOR, "#timeline .click-mark")) == 2
    assert "solved at 7.57 s" in browser.find_element(By.ID, "replay-status").text
    gif = browser.find_element(By.ID, "gif-link").get_attribute("href")
    assert urllib.request.urlopen(gif).read()[:6] == b"GIF89a"
    wait_for(browser, lambda d: images_loaded(d, "#replay-frame"), what="frame picture")
    check_clean_and_not_blank(browser, shots, "level-replay")

    # a run and a sweep
    open_page(browser, url + "#/run/r0", "#heatmap-svg")
    wait_for(browser, lambda d: d.find_elements(By.CSS_SELECTOR, "#buffer-tiles .tile"), what="buffer tiles")
    assert len(browser.find_elements(By.CSS_SELECTOR, "#heatmap-svg rect.heat-cell")) == 15 * 3
    assert len(browser.find_elements(By.CSS_SELECTOR, "#training-curves svg")) == 2
    assert len(browser.find_elements(By.CSS_SELECTOR, "#buffer-tiles .tile")) == 3
    check_clean_and_not_blank(browser, shots, "run")
    open_page(browser, url + "#/sweep/w0", "#sweep-runs")
    assert len(browser.find_elements(By.CSS_SELECTOR, "#sweep-runs tr")) == 3
    check_clean_and_not_blank(browser, shots, "sweep", min_colours=20)


@pytest.mark.slow
def test_an_online_runs_buffer_and_level_pages_in_the_browser(browser, online_run, tmp_path):
    from selenium.webdriver.common.by import By

    app = App([str(online_run)])
    server = make_server(app, port=0)
    serve_in_thread(server)
    try:
        url, shots = url_of(server), tmp_path / "screenshots"
        open_page(browser, url + "#/run/r0", "#buffer-tiles .tile")
        online = app.run_collections(app.runs["r0"])["online"]
        tiles = browser.find_elements(By.CSS_SELECTOR, "#buffer-tiles .tile")
        assert len(tiles) == 6
        added = browser.find_elements(By.CSS_SELECTOR, f'#buffer-tiles a.tile[href^="#/level/{online}/"]')
        assert [t.get_attribute("href").split("#")[1] for t in added] == [f"/level/{online}/0", f"/level/{online}/1"]
        assert all("added online" in t.text for t in added)  # pool indices 3 and 4, highest score first
        assert browser.find_element(By.CSS_SELECTOR, "#online-levels a").get_attribute("href").endswith(
            f"#/collection/{online}")
        browser.execute_script("document.getElementById('buffer-tiles').scrollIntoView()")
        wait_for(browser, lambda d: images_loaded(d, "#buffer-tiles img"), what="buffer thumbnails")
        check_clean_and_not_blank(browser, shots, "online-run")
        added[1].click()
        wait_for(browser, lambda d: d.find_elements(By.ID, "level-online"), what="the level added online")
        note = browser.find_element(By.ID, "level-online").text
        assert "as pool level 4, after iteration 3" in note and "examples of policy iteration 2" in note, note
        assert json.loads(browser.find_element(By.ID, "level-json").text) == ONLINE_LEVELS[1].to_dict()
        assert len(browser.find_elements(By.CSS_SELECTOR, "#level-online a.online-example")) == 2
        browser.find_element(By.ID, "play-plan").click()
        wait_for(browser, lambda d: int(d.find_element(By.ID, "replay-frame").get_attribute("data-frame")) >= 0,
                 what="replay")
        wait_for(browser, lambda d: images_loaded(d, "#replay-frame"), what="frame picture")
        check_clean_and_not_blank(browser, shots, "online-level")
    finally:
        server.shutdown()
        server.server_close()
    assert server.errors == []


# ------------------------------------------------------------------------------ a real run (slow)
@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    from cli_inprocess import run

    out = tmp_path_factory.mktemp("tiny") / "v-sfl"
    result = run("train", "--method", "v-sfl", "--preset", "tiny", "--seeds", 1, "--out", out,
                 "--eval-suites", "handmade", "--quiet")
    assert result.code == 0, result.stderr
    return out


@pytest.mark.slow
def test_a_real_run_and_a_policy_replay(tiny_run):
    app = App(["handmade", str(tiny_run)])
    run = ok(app, "/api/run/r0")
    assert run["method"] == "v-sfl" and run["checkpoints"] and "losses/total" in run["metrics"]
    evals = ok(app, "/api/run/r0/evaluations")
    (handmade,) = evals["sets"]
    assert handmade["levels"] == 15 and run["collections"]["sets"]["handmade"] == "c0"
    record = lines(tiny_run / "eval.jsonl")
    assert [e["mean"] for e in handmade["evals"]] == [line["eval/handmade/success"] for line in record]
    buffer = ok(app, "/api/run/r0/buffer")
    assert len(buffer["snapshots"]) == len(record) and buffer["snapshots"][-1]["size"] == 16
    pool = buffer["collections"]["pool"]
    assert all(e["collection"] == pool for e in buffer["snapshots"][-1]["entries"])
    level = ok(app, "/api/collection/c0/level/1")
    assert [p["run"] for p in level["policies"]] == ["r0"]
    greedy = [ok(app, "/api/replay?collection=c0&level=1&run=r0&greedy=1") for _ in range(2)]
    assert greedy[0]["actions"] == greedy[1]["actions"] and 1 <= len(greedy[0]["actions"]) <= 38
    assert greedy[0]["mode"] == "policy" and greedy[0]["iteration"] == run["checkpoints"][-1]
    assert ("note" in greedy[0]) == (greedy[0]["jax_solved"] != greedy[0]["solved"])
    # each click is an action that names an eliminable block (an action past them clicks nothing)
    eliminable = len(level["eliminable_blocks"])
    clicks = [c["action"] for c in greedy[0]["clicks"]]
    assert clicks == [a for a in greedy[0]["actions"] if 0 < a <= eliminable][: len(clicks)]
    assert get(app, "/api/replay?collection=c0&level=1&run=r0&lane=3")[0] == 400  # one seed: lane 0 only


@pytest.mark.slow
def test_a_real_run_page_and_policy_replay_in_the_browser(browser, tiny_run, tmp_path):
    from selenium.webdriver.common.by import By

    app = App(["handmade", str(tiny_run)])
    server = make_server(app, port=0)
    serve_in_thread(server)
    try:
        url = url_of(server)
        shots = tmp_path / "screenshots"
        open_page(browser, url + "#/run/r0", "#heatmap-svg")
        wait_for(browser, lambda d: d.find_elements(By.CSS_SELECTOR, "#buffer-tiles .tile"), what="buffer tiles")
        assert len(browser.find_elements(By.CSS_SELECTOR, "#buffer-tiles .tile")) == 16
        check_clean_and_not_blank(browser, shots, "real-run")
        open_page(browser, url + "#/level/c0/1", "#play-policy")
        browser.find_element(By.ID, "play-policy").click()
        wait_for(browser, lambda d: int(d.find_element(By.ID, "replay-frame").get_attribute("data-frame")) >= 0,
                 timeout=300, what="policy replay")
        assert "checkpoint" in browser.find_element(By.ID, "replay-status").text
        check_clean_and_not_blank(browser, shots, "policy-replay")
    finally:
        server.shutdown()
        server.server_close()
    assert server.errors == []


@pytest.mark.slow
def test_a_vsfl_sweep_page_names_its_runs_not_started_in_the_browser(browser, tmp_path):
    from selenium.webdriver.common.by import By

    from vsfl.experiments import sweep as sw

    runs = [sw.SweepRun("dr", 0), sw.SweepRun("dr", 1)]
    sw.write_manifest(tmp_path / "s", sw.SweepSettings(preset="tiny"), runs)
    write_run(runs[0].folder(tmp_path / "s"), method="dr", seeds=(0,))
    server = make_server(App([str(tmp_path / "s")]), port=0)
    serve_in_thread(server)
    try:
        open_page(browser, url_of(server) + "#/sweep/w0", "#sweep-runs")
        cells = [td.text for td in browser.find_elements(By.CSS_SELECTOR, "#sweep-runs td:first-child")]
        assert cells == ["dr/seed-0"]
        assert browser.find_element(By.ID, "sweep-not-started").text.endswith("dr/seed-1")
        check_clean_and_not_blank(browser, tmp_path / "screenshots", "sweep-not-started", min_colours=20)
    finally:
        server.shutdown()
        server.server_close()
    assert server.errors == []
