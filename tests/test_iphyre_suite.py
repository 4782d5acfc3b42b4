"""The iphyre suite: I-PHYRE's 40 games in their four splits, evaluated on the batched simulator
where it runs them and on the pymunk reference elsewhere.

- the shipped file is the iphyre package's games (same levels, order, splits; its licence kept)
  and what `vsfl suites --regenerate iphyre` writes;
- it is on request: not among "every present suite"; named, it keeps the 28 pymunk games
  (training sets leave them out);
- parity: on the 12 games both backends run, the same seeded action sequences solve on both or
  on neither; the greedy policy's success per game is the same from both evaluators;
- a pymunk-only game runs, and each episode's outcome is what its actions give on a fresh env;
- the mixed evaluator puts each level's rate back in place; per-split summaries by hand;
- `vsfl eval --suite iphyre` prints a row per split next to the random policy, a note on the
  games played on pymunk and a progress bar of their env decisions (rate, ETA), also for a sweep;
- a policy episode on a pymunk-only game (`vsfl view`'s replay) is played on pymunk, as the
  evaluation plays it.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cli_inprocess import run as cli

from vsfl.experiments import evaluate as ev
from vsfl.experiments.presets import get_preset
from vsfl.experiments.pymunk_eval import PymunkEvaluator, replay
from vsfl.experiments.testsets import LevelSet, level_set, load_level_set, suite_sets
from vsfl.game import env as E
from vsfl.game.builtin import iphyre_games, iphyre_splits
from vsfl.game.level import fast_backend_refusal
from vsfl.generators import suites as S
from vsfl.grounding.random_policy import job_key, random_action
from vsfl.grounding.sample_complexity import pymunk_outcomes
from vsfl.ppo import checkpoint
from vsfl.ppo.networks import make_networks
from vsfl.ppo.runner import init_runner
from vsfl.ppo.train import TrainState

SPLITS = ["basic", "noisy", "compositional", "multi_ball"]
CONFIG = get_preset("tiny").ppo_config()
ENV_PARAMS = E.EnvParams(kernel="xla")
"""The batched simulator's XLA kernel: these tests compare the game on the two backends; the
native CPU kernel is checked against the XLA one by tests/test_native_kernel.py."""


@pytest.fixture(scope="module")
def iphyre() -> LevelSet:
    return load_level_set("iphyre", allow_pymunk=True)


def test_the_suite_is_the_packages_forty_games_in_four_splits_of_ten(iphyre):
    data = S.read_suite("iphyre")
    games = iphyre_games()
    assert iphyre.size == 40 and iphyre.names == list(games)
    assert [level.stable_hash() for level in iphyre.levels] == [level.stable_hash() for level in games.values()]
    assert iphyre.splits == [iphyre_splits()[name] for name in games]
    assert data["splits"] == SPLITS and iphyre.splits == [s for s in SPLITS for _ in range(10)]
    backends = [entry["backend"] for entry in data["levels"]]
    assert backends == ["jax" if fast_backend_refusal(lv) is None else "pymunk" for lv in games.values()]
    assert backends.count("jax") == 12 and iphyre.pymunk == [i for i, b in enumerate(backends) if b == "pymunk"]
    assert data["pymunk_fallback"] is True and data["license"]["name"] == "MIT"
    assert "Copyright (c) 2022 CoRe" in data["license"]["text"]


def test_the_file_is_what_the_regenerate_command_writes(tmp_path):
    from vsfl.commands.suites import remake

    (path,) = remake("iphyre", None, tmp_path)
    fresh, shipped = json.loads(path.read_text()), S.read_suite("iphyre")
    assert fresh["levels"] == shipped["levels"]
    assert {k: v for k, v in fresh.items() if k not in ("made_by", "levels")} == \
        {k: v for k, v in shipped.items() if k not in ("made_by", "levels")}
    assert shipped["made_by"]["command"] == S.REGENERATE_IPHYRE == "vsfl suites --regenerate iphyre"


def test_iphyre_is_evaluated_only_on_request_and_never_trained_on_pymunk():
    infos = {info.name: info for info in S.list_suites()}
    assert infos["iphyre"].on_request and not any(i.on_request for n, i in infos.items() if n != "iphyre")
    default, _ = suite_sets(None)
    assert "iphyre" not in [s.name for s in default] and all(not s.pymunk for s in default)
    (named,), _ = suite_sets(["iphyre"])
    assert named.size == 40 and len(named.pymunk) == 28 and named.arrays.ball.shape[0] == 12
    training = load_level_set("iphyre")  # a fine-tuning or pool set: only what the batched simulator plays
    assert training.size == 12 and not training.pymunk and len(training.notes) == 28


def test_both_backends_agree_on_seeded_action_sequences_of_the_fast_games(iphyre):
    fast = iphyre.fast_part()
    rollouts, seed = 24, 3
    decisions = ENV_PARAMS.max_decisions
    solved_both = []
    for index in range(fast.size):
        level_arrays = jax.tree.map(lambda x, i=index: x[i], fast.arrays)
        actions = jax.vmap(lambda r, i=index: jax.vmap(lambda d: random_action(job_key(seed, i, r), d))(
            jnp.arange(decisions)))(jnp.arange(rollouts))

        def play(sequence, level=level_arrays):
            _, state = E.reset_to_level(jax.random.PRNGKey(0), level, ENV_PARAMS)

            def step(carry, action):
                state, done, solved = carry
                _, state, _, terminated, truncated, _ = E.step(jax.random.PRNGKey(0), state, action, ENV_PARAMS)
                solved = solved | (terminated & ~done)
                return (state, done | terminated | truncated, solved), None

            (_, _, solved), _ = jax.lax.scan(step, (state, False, False), sequence)
            return solved

        on_jax = np.asarray(jax.jit(jax.vmap(play))(actions))
        on_pymunk = pymunk_outcomes(fast.levels[index], index, rollouts, seed)
        assert on_jax.tolist() == on_pymunk.tolist(), fast.names[index]
        solved_both.append(on_jax)
    solved_both = np.concatenate(solved_both)
    assert solved_both.any() and not solved_both.all()  # the sequences tell the games apart


def _lanes(seeds=(7, 8)):
    networks = make_networks(CONFIG)
    keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
    runner = jax.vmap(lambda k: init_runner(CONFIG, networks, k))(keys)
    return networks, runner.params, keys, runner


def test_greedy_success_is_the_same_from_the_batched_and_the_pymunk_evaluator(iphyre):
    networks, params, _, _ = _lanes()
    fast = iphyre.fast_part()
    batched = ev.Evaluator(networks, ENV_PARAMS, [fast], greedy=True)(params, jax.random.PRNGKey(0))[fast.name]
    reference = PymunkEvaluator(networks, ENV_PARAMS, fast.levels, greedy=True)(params, jax.random.PRNGKey(0))
    assert batched.shape == reference.shape == (2, 12)
    assert batched.tolist() == reference.tolist()


def test_a_pymunk_only_game_runs_and_its_outcomes_are_its_actions_outcomes(iphyre):
    networks, params, _, _ = _lanes()
    picked = [iphyre.splits.index("multi_ball"), next(i for i in iphyre.pymunk if iphyre.levels[i].joints)]
    levels = [iphyre.levels[i] for i in picked]
    assert all(fast_backend_refusal(level) for level in levels)
    told: list[int] = []
    evaluator = PymunkEvaluator(networks, ENV_PARAMS, levels, episodes=3, progress=told.append)
    solved, actions = evaluator.play(params, jax.random.PRNGKey(1))
    # the progress bar's count: every env decision, an episode that ended early counting the rest as done
    assert sum(told) == evaluator.total_steps(2) == 2 * 6 * ENV_PARAMS.max_decisions
    assert told[0] == 12 and len(told) == max((actions >= 0).sum(axis=2).max(), 1)
    assert solved.shape == (2, 2, 3) and actions.shape == (2, 6, ENV_PARAMS.max_decisions)
    assert (actions[:, :, 0] >= 0).all() and ((actions >= -1) & (actions < 7)).all()
    for lane in range(2):
        for pair in range(6):
            assert replay(levels[pair // 3], ENV_PARAMS, actions[lane, pair]) == solved[lane, pair // 3, pair % 3]
    again, same_actions = evaluator.play(params, jax.random.PRNGKey(1))
    assert (again == solved).all() and (same_actions == actions).all()  # reproducible


def test_the_mixed_evaluator_puts_every_rate_in_its_place(iphyre, monkeypatch):
    networks, params, _, _ = _lanes()
    names = [0, 1, iphyre.pymunk[0], 2, iphyre.pymunk[1]]  # fast, fast, pymunk, fast, pymunk
    mixed = level_set("mixed", [(iphyre.names[i], iphyre.levels[i]) for i in names], pymunk_fallback=True)
    assert mixed.pymunk == [2, 4] and mixed.fast == [0, 1, 3]
    # Stand-ins with known answers for the two parts: the merge must put each where it belongs.
    monkeypatch.setattr(ev.Evaluator, "_batched", lambda self, p, k: {"mixed": np.array([[0.1, 0.2, 0.3]] * 2)})
    monkeypatch.setattr(PymunkEvaluator, "__call__", lambda self, p, k: np.array([[0.7, 0.9]] * 2, np.float32))
    rates = ev.Evaluator(networks, ENV_PARAMS, [mixed], episodes=1)(params, jax.random.PRNGKey(0))["mixed"]
    np.testing.assert_allclose(rates, [[0.1, 0.2, 0.7, 0.3, 0.9]] * 2, rtol=1e-6)


def test_split_summaries_by_hand():
    two = level_set("two", [(n, lv) for n, lv in list(iphyre_games().items())[:3]], splits=["a", "b", "a"])
    success = {"two": np.array([[1.0, 0.5, 0.0], [0.5, 0.0, 0.5]])}
    parts = ev.split_summaries([two], success)["two"]
    assert list(parts) == ["a", "b"] and parts["a"]["levels"] == 2 and parts["b"]["levels"] == 1
    assert parts["a"]["per_lane"] == [0.5, 0.5] and parts["a"]["mean"] == 0.5 and parts["a"]["se"] == 0.0
    assert parts["b"]["per_lane"] == [0.5, 0.0] and parts["b"]["mean"] == 0.25
    assert parts["b"]["se"] == pytest.approx(0.25)
    assert parts["a"]["headroom"] is None  # no headroom file holds these three levels


def test_vsfl_eval_suite_iphyre_prints_each_split_next_to_the_random_policy(tmp_path, monkeypatch):
    from vsfl.experiments import headroom as H

    monkeypatch.setenv("COLUMNS", "200")  # one table row per line: the rows are parsed below

    _, _, keys, runner = _lanes()
    state = TrainState(runner=runner, curriculum_state=None, key=keys)
    checkpoint.save_checkpoint(tmp_path / "run", 1, state, CONFIG,
                               {"method": "dr", "seeds": [0, 1], "num_seeds": 2, "lanes": [{"seed": 0}, {"seed": 1}]})
    result = cli("eval", tmp_path / "run", "--suite", "iphyre", "--greedy", "--out", tmp_path / "eval")
    assert result.code == 0, result.stderr
    found = H.for_set(load_level_set("iphyre", allow_pymunk=True))
    assert found is not None, "no current iphyre.headroom.json: run `vsfl headroom iphyre`"
    splits = np.array(S.suite_splits(S.read_suite("iphyre")))
    rows = {line.split("│")[1].strip(): line for line in result.stdout.splitlines() if line.startswith("│ iphyre")}
    assert list(rows) == ["iphyre"] + [f"iphyre / {s}" for s in SPLITS]
    for split in SPLITS:
        random_rate = float(found.random_success[splits == split].mean())
        assert f"{100 * random_rate:.1f}%" in rows[f"iphyre / {split}"]
    stored = json.loads((tmp_path / "eval" / "eval.json").read_text())
    assert stored["sets"]["iphyre"]["pymunk"] == load_level_set("iphyre", allow_pymunk=True).pymunk
    assert list(stored["splits"]["iphyre"]) == SPLITS
    for split, part in stored["splits"]["iphyre"].items():
        rates = np.array(stored["sets"]["iphyre"]["success"])[:, splits == split]
        assert part["per_lane"] == pytest.approx(rates.mean(axis=1).tolist())
    assert "28 of 40 levels played on the pymunk reference" in result.stderr
    assert "episodes on pymunk" in result.stderr and "decisions/s" in result.stderr  # the bar, with its rate
    steps = ev.pymunk_steps([load_level_set("iphyre", allow_pymunk=True)], lanes=2, greedy=True)
    assert steps == 2 * 28 * ENV_PARAMS.max_decisions and f"{steps}/{steps}" in result.stderr


def test_vsfl_eval_of_a_sweep_on_iphyre_notes_the_pymunk_games_and_shows_one_bar(tmp_path, monkeypatch):
    from vsfl.experiments import sweep as sw

    monkeypatch.setenv("COLUMNS", "200")
    sweep = tmp_path / "sweep"
    runs = [sw.SweepRun("dr", 0), sw.SweepRun("sfl", 0)]
    sw.write_manifest(sweep, sw.SweepSettings(preset="tiny"), runs)
    for run in runs:
        _, _, keys, runner = _lanes((run.seed + 3,))
        state = TrainState(runner=runner, curriculum_state=None, key=keys)
        checkpoint.save_checkpoint(run.folder(sweep), 1, state, CONFIG, {"method": run.method, "seeds": [run.seed],
                                                                        "num_seeds": 1, "lanes": [{"seed": run.seed}]})
    result = cli("eval", sweep, "--suite", "iphyre", "--greedy")
    assert result.code == 0, result.stderr
    notes = [line for line in result.stderr.splitlines() if line.startswith("note: iphyre:")]
    assert len(notes) == 1 and "28 of 40 levels played on the pymunk reference" in notes[0]
    assert "for each of the 2 runs" in notes[0]
    steps = 2 * ev.pymunk_steps([load_level_set("iphyre", allow_pymunk=True)], lanes=1, greedy=True)
    assert result.stderr.count("episodes on pymunk") == 1 and f"{steps}/{steps}" in result.stderr
    assert "decisions/s" in result.stderr
    rows = [line.split("│")[1].strip() for line in result.stdout.splitlines() if line.startswith("│ iphyre")]
    assert rows == (["iphyre"] + [f"iphyre / {s}" for s in SPLITS]) * 2  # a table per method
    for run in runs:
        stored = json.loads((sweep / "eval" / run.method / "eval.json").read_text())
        assert len(stored["sets"]["iphyre"]["levels"]) == 40 and any("pymunk" in n for n in stored["notes"])


def test_a_policy_episode_on_a_pymunk_game_is_played_on_pymunk_as_the_evaluation_plays_it(iphyre, tmp_path):
    from vsfl.experiments.episodes import PolicyPlayer

    networks, params, keys, runner = _lanes()
    state = TrainState(runner=runner, curriculum_state=None, key=keys)
    checkpoint.save_checkpoint(tmp_path / "run", 1, state, CONFIG,
                               {"method": "dr", "seeds": [7, 8], "num_seeds": 2, "lanes": [{"seed": 7}, {"seed": 8}]})
    player = PolicyPlayer(tmp_path / "run")
    level = iphyre.levels[iphyre.splits.index("multi_ball")]
    assert fast_backend_refusal(level)
    for greedy in (True, False):
        episode = player.play(level, lane=1, greedy=greedy, seed=5)
        lane = jax.tree.map(lambda x: x[1:2], params)
        solved, actions = PymunkEvaluator(networks, player.env_params, [level], episodes=1,
                                          greedy=greedy).play(lane, jax.random.PRNGKey(5))
        assert episode.backend == "pymunk" and episode.actions == [int(a) for a in actions[0, 0] if a >= 0]
        assert episode.solved == bool(solved[0, 0, 0]) == replay(level, player.env_params, episode.actions)
    fast = player.play(iphyre.levels[iphyre.fast[0]], lane=0, greedy=True)
    assert fast.backend == "jax"
    # `vsfl view`'s replay of it: the pymunk episode's actions, drawn on pymunk (the same outcome)
    from vsfl.view.replays import ReplayStore

    meta = ReplayStore().policy(level, checkpoint.checkpoint_root(tmp_path / "run") / "1", lane=1, greedy=True,
                                seed=5, label={})
    assert meta["backend"] == "pymunk" and meta["actions"] == player.play(level, lane=1, greedy=True).actions
    assert meta["solved"] == meta["played_solved"] and "played it on the pymunk reference" in meta["note"]
