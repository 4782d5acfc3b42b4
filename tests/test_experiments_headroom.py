"""Headroom per level (`vsfl.experiments.headroom`): the random policy's success and solvability
on hand-made levels whose answers are known, stale files refused, the shipped files current,
and the tables and figures showing the numbers of the file (n/a without one)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsfl.experiments import evaluate as ev
from vsfl.experiments import headroom as H
from vsfl.experiments import plots
from vsfl.experiments.solve import DECISION_S, candidate_plans, covers_every_policy, search_solution
from vsfl.experiments.testsets import level_set, load_level_set
from vsfl.game.level import Level
from vsfl.generators import suites as S

# The ball falls out whatever is clicked: random success 1, solvable with the empty plan.
FALLS = Level(blocks=(((450.0, 100.0), (550.0, 100.0)),), balls=((200.0, 100.0, 10.0),), eli=(1, 0), dynamic=(0, 1))
# The ball rests on eliminable block 1 between two fixed walls; block 0 is a decoy far away.
# Only a click on block 1 frees it; the first such candidate plan clicks it at 0 s.
ONE_CLICK = Level(
    blocks=(((450.0, 100.0), (550.0, 100.0)), ((250.0, 400.0), (350.0, 400.0)),
            ((230.0, 330.0), (230.0, 390.0)), ((370.0, 330.0), (370.0, 390.0))),
    balls=((300.0, 380.0, 10.0),), eli=(1, 1, 0, 0, 0), dynamic=(0, 0, 0, 0, 1))
# The ball rests on a wide fixed block; one eliminable decoy: nothing a policy plays solves it.
STUCK_ONE = Level(blocks=(((100.0, 500.0), (500.0, 500.0)), ((450.0, 100.0), (550.0, 100.0))),
                  balls=((300.0, 480.0, 10.0),), eli=(0, 1, 0), dynamic=(0, 0, 1))
# The same with three decoys: a search of <= 1 click cannot cover every policy, so "unknown".
STUCK_THREE = Level(
    blocks=(((100.0, 500.0), (500.0, 500.0)), ((450.0, 100.0), (550.0, 100.0)), ((50.0, 100.0), (150.0, 100.0)),
            ((450.0, 200.0), (550.0, 200.0))),
    balls=((300.0, 480.0, 10.0),), eli=(0, 1, 1, 1, 0), dynamic=(0, 0, 0, 0, 1))
ROLLOUTS = 40


@pytest.fixture(scope="module")
def computed(tmp_path_factory):
    folder = tmp_path_factory.mktemp("headroom")
    tiny = level_set("tiny", [("falls", FALLS), ("one-click", ONE_CLICK), ("stuck-one", STUCK_ONE),
                              ("stuck-three", STUCK_THREE)])
    data = H.compute(tiny, rollouts=ROLLOUTS, seed=0, max_clicks=1, time_budget_s=60, directory=folder)
    return tiny, folder, data


@pytest.mark.slow
def test_headroom_of_levels_with_known_answers(computed):
    tiny, folder, data = computed
    entries = {e["name"]: e for e in data["levels"]}
    falls, one, stuck, unknown = (entries[n] for n in ("falls", "one-click", "stuck-one", "stuck-three"))
    assert falls["random_success"] == 1.0 and falls["random_rollouts"] == ROLLOUTS
    assert falls["solvable"] == "yes" and falls["plan"] == [] and falls["plan_pymunk"] is True
    assert falls["evidence"] == [H.SEARCH, H.RANDOM_POLICY]
    assert one["solvable"] == "yes" and one["plan"] == [[0.0, 1]] and one["plan_pymunk"] is True
    assert one["random_success"] > 0
    for entry in (stuck, unknown):
        assert entry["random_success"] == 0.0 and entry["plan"] is None and entry["searched_clicks"] == 1
    assert stuck["solvable"] == "no" and stuck["search_exhaustive"] is True
    assert unknown["solvable"] == "unknown" and unknown["search_exhaustive"] is False
    summary = data["summary"]
    assert summary["levels"] == 4 and summary["solvable_yes_share"] == 0.5
    assert summary["solvable_no_share"] == 0.25 and summary["solvable_unknown_share"] == 0.25
    assert summary["random_mean_success"] == pytest.approx((1.0 + one["random_success"]) / 4)
    assert data["suite_hash"] == tiny.content_hash() and data["complete"] is True
    assert data["random_policy"]["seed"] == 0 and data["search"]["max_clicks"] == 1

    found = H.for_set(tiny, folder)
    np.testing.assert_allclose(found.random_success, [1.0, one["random_success"], 0.0, 0.0])
    assert found.solvable.tolist() == [True, True, False, False]
    assert found.unsolvable.tolist() == [False, False, True, False]
    assert found.summary()["unknown"] == pytest.approx(0.25)


@pytest.mark.slow
def test_the_random_rate_is_the_grounding_metric(computed):
    from vsfl.grounding.sample_complexity import random_policy_success

    tiny, _, data = computed
    sc = random_policy_success(tiny.levels, rollouts=ROLLOUTS, seed=0)
    assert [e["random_successes"] for e in data["levels"]] == sc.successes.tolist()


@pytest.mark.slow
def test_a_rerun_resumes_from_the_file(computed, monkeypatch):
    tiny, folder, data = computed
    monkeypatch.setattr(H, "level_headroom", lambda *a, **k: pytest.fail("a finished level was searched again"))
    import vsfl.grounding.sample_complexity as SC

    monkeypatch.setattr(SC, "random_policy_success", lambda *a, **k: pytest.fail("the rollouts were played again"))
    again = H.compute(tiny, rollouts=ROLLOUTS, seed=0, max_clicks=1, time_budget_s=60, directory=folder)
    assert again["levels"] == data["levels"]


@pytest.mark.slow
def test_a_stale_or_incomplete_file_is_refused(computed, tmp_path):
    tiny, folder, _ = computed
    changed = level_set("tiny", [("falls", FALLS), ("one-click", ONE_CLICK), ("stuck-one", STUCK_ONE),
                                 ("stuck-three", STUCK_THREE.replace(balls=((301.0, 480.0, 10.0),)))])
    found, why = H.lookup(changed, folder)
    assert found is None and "stale" in why and tiny.content_hash() in why
    assert H.for_set(changed, folder) is None
    assert H.summaries([changed], folder) == ({"tiny": None}, [why])
    incomplete = json.loads((folder / "tiny.headroom.json").read_text())
    incomplete["complete"] = False
    (tmp_path / "tiny.headroom.json").write_text(json.dumps(incomplete))
    found, why = H.lookup(tiny, tmp_path)
    assert found is None and "incomplete" in why
    assert H.lookup(level_set("other", [("falls", FALLS)]), folder) == (None, None)  # no file: n/a, no note


@pytest.mark.slow
def test_a_merged_set_takes_its_parts_headroom(computed):
    from vsfl.experiments.testsets import merge_sets

    tiny, folder, _ = computed
    merged = merge_sets([tiny, level_set("other", [("falls", FALLS)])], "tiny+other")
    assert H.for_set(merged, folder) is None  # "other" has no file
    single = merge_sets([tiny], "just-tiny")
    found = H.for_set(single, folder)
    assert found.names == single.names and found.solvable.tolist() == [True, True, False, False]


def test_covering_every_policy_needs_enough_clicks_and_no_shared_click_points():
    assert covers_every_policy(STUCK_ONE, 1) and not covers_every_policy(STUCK_ONE, 0)
    assert not covers_every_policy(STUCK_THREE, 2) and covers_every_policy(STUCK_THREE, 3)
    # a second eliminable block under block 1's centre: clicking that spot twice removes both
    overlap = ONE_CLICK.replace(blocks=ONE_CLICK.blocks[:1] + (((280.0, 404.0), (330.0, 404.0)),) + ONE_CLICK.blocks[1:],
                                eli=(1, 1, 1, 0, 0, 0), dynamic=(0, 0, 0, 0, 0, 1))
    assert not covers_every_policy(overlap, 6)


def test_stop_at_first_and_the_time_budget():
    best = search_solution(ONE_CLICK, 1)
    first = search_solution(ONE_CLICK, 1, batch_size=8, stop_at_first=True)
    assert best.plan == first.plan == [[0.0, 1]] and first.searched_clicks == 0
    assert first.candidates_tried < sum(1 for k in (0, 1) for _ in candidate_plans(ONE_CLICK, k))
    cut = search_solution(STUCK_THREE, 2, stop_at_first=True, time_budget_s=0.0)
    assert cut.plan is None and cut.cut and cut.searched_clicks == -1


def test_the_plan_simulator_plays_the_training_env():
    """"no" is read off the plan simulator: its outcome for a plan is the training env's for
    the same clicks as actions (a slice of procedural-shift-001's candidates)."""
    from vsfl.game import env as E
    from vsfl.game.level_arrays import from_level
    from vsfl.game.plans import simulate_plans_jax

    level = load_level_set("procedural-shift").levels[1]
    plans = [p for k in (0, 1) for p in candidate_plans(level, k)][:48]
    params = E.EnvParams()
    actions = np.zeros((len(plans), params.max_decisions), np.int32)
    for i, plan in enumerate(plans):
        for t, b in plan:
            actions[i, int(round(t / DECISION_S))] = level.eliminable_blocks.index(b) + 1
    arrays = jax.tree.map(jnp.asarray, from_level(level))

    def solved(acts):
        _, state = E.reset_to_level(jax.random.PRNGKey(0), arrays, params)

        def decide(carry, action):
            state, won = carry
            _, state, _, terminated, _, _ = E.step(jax.random.PRNGKey(0), state, action, params)
            return (state, won | terminated), None

        return jax.lax.scan(decide, (state, jnp.bool_(False)), acts)[0][1]

    env = np.asarray(jax.jit(jax.vmap(solved))(jnp.asarray(actions)))
    sim = np.array([r.solved for r in simulate_plans_jax(level, plans)])
    assert env.any() and not env.all()
    assert env.tolist() == sim.tolist()


@pytest.mark.parametrize("name", [info.name for info in S.list_suites() if info.present])
def test_every_shipped_suite_has_a_current_headroom_file(name):
    found, why = H.lookup(load_level_set(name, allow_pymunk=True))  # iphyre: its pymunk games too
    assert found is not None, why or f"no {name}.headroom.json: run `vsfl headroom {name}`"
    data = found.data
    assert data["random_policy"]["rollouts"] == 500 and data["search"]["max_clicks"] >= 2
    assert data["summary"] == H.summary_of(data["levels"])
    for entry in data["levels"]:
        assert entry["solvable"] in ("yes", "no", "unknown")
        assert entry["random_successes"] == 0 or entry["solvable"] == "yes"  # a random success proves it
        assert (entry["solvable"] == "no") <= entry["search_exhaustive"]


def test_dr_fresh_is_what_its_seed_makes():
    data = S.read_suite("dr-fresh")
    assert data["made_by"]["seed"] == S.DR_FRESH_SEED and data["made_by"]["generator"] == "random"
    assert data["made_by"]["command"] == S.REGENERATE_DR_FRESH and len(data["levels"]) == S.DR_FRESH_COUNT
    fresh = S.dr_fresh_entries(S.DR_FRESH_COUNT)
    assert [e["name"] for e in data["levels"]] == [e["name"] for e in fresh]
    assert [e["level"] for e in data["levels"]] == [e["level"].to_dict() for e in fresh]
    assert "dr-fresh" in S.KNOWN_SUITES and load_level_set("dr-fresh").size == 200


def _fake_headroom(folder, name, level_set_, random_success, solvable):
    entries = [{"name": n, "hash": lv.stable_hash(), "random_success": r, "random_successes": int(r * 10),
                "random_rollouts": 10, "solvable": "yes" if s else "unknown", "evidence": [], "plan": None,
                "plan_pymunk": None, "searched_clicks": 2, "search_exhaustive": False, "search_cut": False,
                "candidates_tried": 1, "seconds": 0.0}
               for n, lv, r, s in zip(level_set_.names, level_set_.levels, random_success, solvable)]
    data = {"format": H.FORMAT, "suite": name, "suite_hash": level_set_.content_hash(), "complete": True,
            "summary": H.summary_of(entries), "levels": entries}
    (folder / f"{name}{H.SUFFIX}").write_text(json.dumps(data))


def test_plots_and_summaries_show_the_headroom_file(tmp_path, monkeypatch):
    suites_dir = tmp_path / "suites"
    suites_dir.mkdir()
    monkeypatch.setattr(S, "suites_dir", lambda: suites_dir)
    two = level_set("two", [("falls", FALLS), ("stuck", STUCK_ONE)])
    _fake_headroom(suites_dir, "two", two, [0.5, 0.0], [True, False])
    lines = [{"iteration": i, "seed": 0, "train_steps": 100 * i, "eval/two/success": 0.25 * i,
              "eval/two/levels": [0.5 * i, 0.0], "eval/pool/success": 0.1, "eval/pool/levels": [0.1]} for i in (0, 1)]
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "run.json").write_text(json.dumps({"kind": "train", "method": "dr", "eval": {
        "sets": {"two": 2, "pool": 1}, "hashes": {"two": two.content_hash(), "pool": "0123456789abcdef"}}}))
    (run_dir / "eval.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
    written = plots.make_plots([run_dir], tmp_path / "plots")
    markdown = (tmp_path / "plots" / "summary.md").read_text()
    assert "| dr | train | 25.0 ± 0.0 | 10.0 ± 0.0 |" in markdown
    assert "| random policy | headroom | 25.0 | n/a |" in markdown
    assert "| solvable (>=) | headroom | 50.0 | n/a |" in markdown
    summary = json.loads((tmp_path / "plots" / "summary.json").read_text())
    assert summary["headroom"]["two"]["random_policy"] == 0.25 and summary["headroom"]["two"]["solvable"] == 0.5
    assert summary["headroom"]["pool"] is None
    assert tmp_path / "plots" / "zero_shot_curves.png" in written

    import matplotlib.axes

    drawn = []
    monkeypatch.setattr(matplotlib.axes.Axes, "axhline", lambda self, y=0, **kw: drawn.append((y, kw.get("label"))))
    plots.plot_zero_shot_curves(plots.read_runs([run_dir]), tmp_path / "curves.png")
    plots.plot_zero_shot_box(plots.read_runs([run_dir]), tmp_path / "box.png")
    assert drawn == [(0.25, plots.RANDOM_LABEL), (0.5, plots.SOLVABLE_LABEL)] * 2  # panel "two" only

    # the set changed since: the run's hash no longer matches the file, so n/a
    _fake_headroom(suites_dir, "two", level_set("two", [("falls", FALLS)]), [1.0], [True])
    assert "| random policy | headroom | n/a | n/a |" in plots.summary_markdown(plots.read_runs([run_dir]))


def test_the_eval_table_shows_random_policy_and_solvable_next_to_success():
    from rich.console import Console

    result = {"lanes": [{"seed": 0}], "greedy": False, "episodes": 4, "iteration": 7,
              "sets": {"a": {"levels": ["x", "y"]}, "b": {"levels": ["z"]}},
              "summary": {"a": {"mean": 0.5, "se": 0.0, "per_lane": [0.5]}, "b": {"mean": 1.0, "se": 0.0,
                                                                                 "per_lane": [1.0]}},
              "headroom": {"a": {"random_policy": 0.125, "solvable": 0.75}, "b": None}}
    console = Console(record=True, width=200)
    console.print(ev.result_table(result))
    text = console.export_text()
    row_a = next(line for line in text.splitlines() if line.startswith("│ a "))
    row_b = next(line for line in text.splitlines() if line.startswith("│ b "))
    assert "50.0%" in row_a and "12.5%" in row_a and "75.0%" in row_a
    assert row_b.count("n/a") == 2
    assert H.describe(result["headroom"]["a"]) == "random 12.5%, solvable >= 75.0%"
    assert H.describe(None) == "random n/a, solvable n/a"
