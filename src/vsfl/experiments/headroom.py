"""Headroom per level: where 0 and the ceiling are on each level of a test set.

For every level of a set, two reference figures that every success rate is read against:

* **random policy** -- the success rate of the uniform random policy over the 7 actions at every
  0.4 s decision, `rollouts` (500) episodes on the training env: the grounding metric of
  `vsfl.grounding.sample_complexity.random_policy_success`, same action keys (level index =
  position in the set, `seed`). A policy at this rate has learned nothing.
* **solvable** -- ``"yes"`` when a click sequence a policy can play is known to solve the
  level, ``"no"`` when the search covered every action sequence a policy can play and none
  solves, else ``"unknown"``. ``"yes"`` is backed by one of these (`evidence`):

  - ``"search"``: the bounded plan search (`vsfl.experiments.solve.search_solution` with
    ``stop_at_first``: 0, 1, ... `max_clicks` clicks on the 0.4 s decision grid, distinct
    eliminable blocks, at most `time_budget_s` per level) found a plan that solves on the
    batched JAX plan simulator and on the pymunk reference;
  - ``"search (jax only)"``: the search found plans that solve on the JAX simulator but the
    pymunk replays of the first few of them did not solve (the plan kept is the first JAX one);
  - ``"random policy"``: at least one random rollout solved the level on the training env
    (the game the policies are evaluated on). The first such rollout's clicks are replayed as a
    plan, shortened while it still solves on the JAX simulator, and kept when pymunk confirms it.

  ``"no"`` needs `solve.covers_every_policy`: the search was not cut, reached as many clicks
  as the level has eliminable blocks, and no eliminable block contains another one's centre
  (so clicking a spot twice, or more often than there are blocks, changes nothing). It is a
  statement about the JAX game (the plan simulator runs the training env's physics, same
  parameters); pymunk is not asked. Otherwise the level stays ``"unknown"``: the search does
  not cover repeated clicks on a spot or more clicks than `max_clicks`. `searched_clicks` says
  how far it got: every plan with at most that many clicks was simulated without a confirmed
  solution (`max_clicks` 2 is exhaustive for plans of <= 2 clicks; for a "yes" found by search
  the plan has ``searched_clicks + 1`` clicks); `search_exhaustive` whether that covered
  everything a policy can play.

The share of "yes" is a lower bound on the achievable success rate of the set (the ceiling is
at least that; 1 - share "no" is an upper bound); the random rate is the floor.

Files: ``vsfl/data/suites/<suite>.headroom.json`` beside each suite (`vsfl headroom`), with
the suite's `LevelSet.content_hash`: `for_set` returns None (and `lookup` says why) when no file
matches the set's levels, so a changed suite never shows stale numbers, and a set without a
file (an arbitrary pool) shows "n/a".
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vsfl.experiments.solve import DECISION_S, covers_every_policy, search_solution
from vsfl.experiments.testsets import LevelSet
from vsfl.game.level import Level
from vsfl.game.plans import simulate_plan_pymunk, simulate_plans_jax

FORMAT = "vsfl-headroom/1"
SUFFIX = ".headroom.json"
DEFAULT_ROLLOUTS = 500
DEFAULT_MAX_CLICKS = 2
DEFAULT_TIME_BUDGET_S = 120.0
DEFAULT_SEED = 0
COMMAND = "vsfl headroom"
YES, NO, UNKNOWN = "yes", "no", "unknown"
SEARCH, SEARCH_JAX_ONLY, RANDOM_POLICY = "search", "search (jax only)", "random policy"

ProgressFactory = Callable[[str, int, str], Callable[[int], None]]
"""(description, total, unit) -> advance(n), as in `vsfl.grounding.run`."""


def _noop_progress(*_args) -> Callable[[int], None]:
    return lambda n: None


def headroom_path(name: str, directory: Path | None = None) -> Path:
    """Where the headroom file of suite `name` lives (beside the suite file)."""
    from vsfl.generators.suites import suites_dir

    return (directory or suites_dir()) / f"{name}{SUFFIX}"


# ------------------------------------------------------------------------------------ reading
@dataclasses.dataclass
class Headroom:
    """A headroom file matched to a set: per-level arrays in the set's level order.

    random_success: (n,) float, the random policy's success rate; solvable: (n,) bool, "yes";
    unsolvable: (n,) bool, "no" (the rest is "unknown"); data: the file's JSON."""

    name: str
    suite_hash: str
    names: list[str]
    random_success: np.ndarray
    solvable: np.ndarray
    data: dict
    unsolvable: np.ndarray | None = None

    def __post_init__(self):
        if self.unsolvable is None:
            self.unsolvable = np.zeros_like(self.solvable, dtype=bool)

    @property
    def random_mean(self) -> float:
        return float(self.random_success.mean())

    @property
    def solvable_share(self) -> float:
        """Share of levels with solvable "yes" (a lower bound on the reachable success)."""
        return float(self.solvable.mean())

    @property
    def unsolvable_share(self) -> float:
        """Share of levels with solvable "no"."""
        return float(self.unsolvable.mean())

    @property
    def unknown_share(self) -> float:
        return 1.0 - self.solvable_share - self.unsolvable_share

    def summary(self) -> dict[str, Any]:
        """{random_policy, solvable, no, unknown, levels, suite_hash}: what the tables show."""
        return {"random_policy": self.random_mean, "solvable": self.solvable_share, "no": self.unsolvable_share,
                "unknown": self.unknown_share, "levels": len(self.names), "suite_hash": self.suite_hash}


def read(path: Path) -> dict | None:
    """The JSON of a headroom file, or None when absent or not one."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    if not isinstance(data, Mapping) or data.get("format") != FORMAT or not isinstance(data.get("levels"), list):
        return None
    return dict(data)


def _headroom_of(data: dict) -> Headroom:
    levels = data["levels"]
    return Headroom(name=str(data["suite"]), suite_hash=str(data["suite_hash"]), names=[e["name"] for e in levels],
                    random_success=np.array([e["random_success"] for e in levels], float),
                    solvable=np.array([e["solvable"] == YES for e in levels], bool), data=data,
                    unsolvable=np.array([e["solvable"] == NO for e in levels], bool))


def for_name(name: str, content_hash: str | None, directory: Path | None = None) -> tuple[Headroom | None, str | None]:
    """(headroom, None) when `name`'s headroom file is complete and was computed for the levels
    of hash `content_hash`; else (None, why) -- why is None when there is simply no file."""
    path = headroom_path(name, directory)
    if content_hash is None or not path.is_file():
        return None, None
    data = read(path)
    if data is None:
        return None, f"{name}: {path.name} is not a headroom file; headroom n/a"
    if data.get("suite_hash") != content_hash:
        return None, (f"{name}: {path.name} is stale (computed for levels {data.get('suite_hash')}, the set is "
                      f"{content_hash}); headroom n/a until `{COMMAND} {name}` is run again")
    if not data.get("complete"):
        return None, f"{name}: {path.name} is incomplete; headroom n/a until `{COMMAND} {name}` finishes"
    return _headroom_of(data), None


def for_hash(content_hash: str | None, name: str | None = None,
             directory: Path | None = None) -> Headroom | None:
    """The complete headroom file computed for the levels of hash `content_hash`, whatever set
    name they were evaluated under (`name`'s own file is tried first); None when there is none.
    This is how figures drawn from run folders find it: the runs record their sets' hashes."""
    from vsfl.generators.suites import suites_dir

    if content_hash is None:
        return None
    if name is not None:
        found, _ = for_name(name, content_hash, directory)
        if found is not None:
            return found
    for path in sorted((directory or suites_dir()).glob(f"*{SUFFIX}")):
        data = read(path)
        if data is not None and data.get("suite_hash") == content_hash and data.get("complete"):
            return _headroom_of(data)
    return None


def lookup(level_set: LevelSet, directory: Path | None = None) -> tuple[Headroom | None, str | None]:
    """`for_name` for a set: its name and content hash."""
    return for_name(level_set.name, level_set.content_hash(), directory)


def parts_of(level_set: LevelSet) -> dict[str, list[int]]:
    """The source sets of a merged set (`testsets.merge_sets`: level names "<set>/<name>"):
    {set name: level positions}; {} when the set is not a merge."""
    if not level_set.names or not all("/" in n for n in level_set.names):
        return {}
    parts: dict[str, list[int]] = {}
    for i, n in enumerate(level_set.names):
        parts.setdefault(n.split("/", 1)[0], []).append(i)
    return parts


def for_set(level_set: LevelSet, directory: Path | None = None) -> Headroom | None:
    """The set's headroom, per-level arrays in its level order: the complete file whose levels
    have the set's content hash (its own name's first, then any); for a merged set
    (`parts_of`), its parts' files put together. None when a file is missing or stale."""
    from vsfl.experiments.testsets import content_hash

    found = for_hash(level_set.content_hash(), level_set.name, directory)
    if found is not None:
        return dataclasses.replace(found, name=level_set.name, names=list(level_set.names))
    parts = parts_of(level_set)
    if not parts:
        return None
    random_success = np.zeros(level_set.size)
    solvable = np.zeros(level_set.size, bool)
    unsolvable = np.zeros(level_set.size, bool)
    hashes = {}
    for part, index in parts.items():
        one = for_hash(content_hash([level_set.levels[i] for i in index]), part, directory)
        if one is None:
            return None
        random_success[index], solvable[index], unsolvable[index] = one.random_success, one.solvable, one.unsolvable
        hashes[part] = one.suite_hash
    return Headroom(name=level_set.name, suite_hash=level_set.content_hash(), names=list(level_set.names),
                    random_success=random_success, solvable=solvable, data={"parts": hashes},
                    unsolvable=unsolvable)


def subset(found: Headroom, index: Sequence[int], name: str) -> Headroom:
    """The headroom of some of a set's levels (a source set of a merged one)."""
    index = list(index)
    return Headroom(name=name, suite_hash=found.suite_hash, names=[found.names[i] for i in index],
                    random_success=found.random_success[index], solvable=found.solvable[index], data=found.data,
                    unsolvable=found.unsolvable[index])


def summaries(sets: Sequence[LevelSet], directory: Path | None = None) -> tuple[dict[str, dict | None], list[str]]:
    """{set name: `Headroom.summary()` (`for_set`) or None}, and one note per stale or broken
    file."""
    out, notes = {}, []
    for s in sets:
        found = for_set(s, directory)
        out[s.name] = None if found is None else found.summary()
        why = lookup(s, directory)[1]
        if found is None and why:
            notes.append(why)
    return out, notes


def describe(summary: Mapping[str, Any] | None) -> str:
    """"random 3.1%, solvable >= 87.0%" or "random n/a, solvable n/a"."""
    if summary is None:
        return "random n/a, solvable n/a"
    return f"random {100 * summary['random_policy']:.1f}%, solvable >= {100 * summary['solvable']:.1f}%"


# ------------------------------------------------------------------------------------ computing
def random_rollout_plan(level: Level, level_index: int, rollout: int, seed: int, decisions: int) -> list[list[float]]:
    """The clicks of random rollout (`level_index`, `rollout`) as a plan: decision d's action k
    >= 1 clicks the centre of the k-th eliminable block at d * 0.4 s (what `rules.action_points`
    clicks); the no-op and padding actions are left out."""
    import jax

    from vsfl.grounding.random_policy import job_key, random_action

    key = job_key(seed, level_index, rollout)
    actions = np.asarray(jax.vmap(lambda d: random_action(key, d))(np.arange(decisions)))
    eliminable = level.eliminable_blocks
    return [[round(d * DECISION_S, 6), eliminable[a - 1]] for d, a in enumerate(actions.tolist())
            if 1 <= a <= len(eliminable)]


def shorten_plan(level: Level, plan: list[list[float]]) -> list[list[float]] | None:
    """`plan` with clicks dropped one at a time while it still solves on the JAX simulator (each
    round simulates every one-click-shorter plan as one batch and keeps the first that solves);
    None when `plan` itself does not solve there. Batches keep one compiled shape (64 plans;
    the plan length is data, `vsfl.game.plans.plan_removals`)."""

    def run(plans):
        return [r.solved for r in simulate_plans_jax(level, plans, pad_to=64)]

    if not run([plan])[0]:
        return None
    while plan:
        shorter = [plan[:i] + plan[i + 1:] for i in range(len(plan))]
        solved = run(shorter)
        if not any(solved):
            break
        plan = shorter[solved.index(True)]
    return plan


def level_headroom(level: Level, name: str, successes: int, rollouts: int, first_success: int, level_index: int,
                   seed: int, max_clicks: int, time_budget_s: float | None,
                   progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """One level's entry (see the module docstring) from its random-policy successes."""
    from vsfl.game.env import EnvParams

    start = time.perf_counter()
    solution = search_solution(level, max_clicks, progress=progress, stop_at_first=True, time_budget_s=time_budget_s)
    entry: dict[str, Any] = {"name": name, "hash": level.stable_hash(), "random_success": successes / rollouts,
                             "random_successes": int(successes), "random_rollouts": int(rollouts)}
    evidence, plan, pymunk = [], None, None
    if solution.plan is not None:
        pymunk = bool(solution.reference.solved)
        evidence.append(SEARCH if pymunk else SEARCH_JAX_ONLY)
        plan = solution.plan
    if successes > 0:
        evidence.append(RANDOM_POLICY)
        if not pymunk and first_success >= 0:
            replay = random_rollout_plan(level, level_index, first_success, seed, EnvParams().max_decisions)
            short = shorten_plan(level, replay)
            if short is not None and simulate_plan_pymunk(level, short).solved:
                plan, pymunk = short, True
    exhaustive = not solution.cut and covers_every_policy(level, solution.searched_clicks)
    entry.update({
        "solvable": YES if evidence else (NO if exhaustive else UNKNOWN),
        "search_exhaustive": exhaustive,
        "evidence": evidence,
        "plan": plan,
        "plan_pymunk": pymunk,
        "searched_clicks": solution.searched_clicks,
        "search_cut": solution.cut,
        "candidates_tried": solution.candidates_tried,
        "seconds": round(time.perf_counter() - start, 2),
    })
    return entry


def shorten_plan_pymunk(level: Level, plan: list[list[float]]) -> list[list[float]]:
    """A solving `plan` with clicks dropped, latest first, one pass: each click whose removal
    still solves on pymunk goes (len(plan) pymunk replays; the result still solves)."""
    plan = list(plan)
    for i in reversed(range(len(plan))):
        shorter = plan[:i] + plan[i + 1:]
        if simulate_plan_pymunk(level, shorter).solved:
            plan = shorter
    return plan


PYMUNK_NO_SEARCH = ("not run: the plan search simulates plans on the batched JAX simulator, which cannot run "
                    "this level; solvable is 'yes' only when a random rollout solved it on pymunk")
"""The "search" field of a level played on pymunk (`pymunk_level_headroom`)."""


def pymunk_level_headroom(level: Level, name: str, successes: int, rollouts: int, first_success: int,
                          level_index: int, seed: int) -> dict[str, Any]:
    """The entry of a level the batched simulator refuses, which the evaluation plays on pymunk
    (`LevelSet.pymunk`; its random rollouts were played there, `sample_complexity`). The plan
    search needs the JAX simulator, so it is not run (`PYMUNK_NO_SEARCH`): the level is "yes"
    when a random rollout solved it (evidence "random policy"; that rollout's clicks, shortened
    on pymunk by `shorten_plan_pymunk`, are the plan when pymunk replays them to a solve), else
    "unknown", never "no"; searched_clicks is None."""
    from vsfl.game.env import EnvParams
    from vsfl.game.level import LevelFormatError

    start = time.perf_counter()
    plan, pymunk = None, None
    if successes > 0 and first_success >= 0:
        replay = random_rollout_plan(level, level_index, first_success, seed, EnvParams().max_decisions)
        try:
            if simulate_plan_pymunk(level, replay).solved:
                plan, pymunk = shorten_plan_pymunk(level, replay), True
        except (LevelFormatError, ValueError):
            pass  # a replay the plan format cannot express: the random successes still prove it
    return {"name": name, "hash": level.stable_hash(), "random_success": successes / rollouts,
            "random_successes": int(successes), "random_rollouts": int(rollouts), "backend": "pymunk",
            "solvable": YES if successes > 0 else UNKNOWN, "search_exhaustive": False,
            "evidence": [RANDOM_POLICY] if successes > 0 else [], "plan": plan, "plan_pymunk": pymunk,
            "searched_clicks": None, "search_cut": False, "candidates_tried": 0, "search": PYMUNK_NO_SEARCH,
            "seconds": round(time.perf_counter() - start, 2)}


def summary_of(entries: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Aggregates over level entries: mean random success, shares solvable yes / unknown, how
    the yes levels are backed, how far the search got on the unknown ones (levels played on
    pymunk, which are not searched, are left out of that and counted in "levels_on_pymunk",
    present only when there are any)."""
    n = len(entries)
    yes = [e for e in entries if e["solvable"] == YES]
    no = [e for e in entries if e["solvable"] == NO]
    unknown = [e for e in entries if e["solvable"] == UNKNOWN]
    rates = np.array([e["random_success"] for e in entries], float)
    on_pymunk = sum(e.get("backend") == "pymunk" for e in entries)
    return {
        "levels": n,
        "random_mean_success": float(rates.mean()) if n else None,
        "random_share_zero": float(np.mean(rates == 0)) if n else None,
        "solvable_yes_share": len(yes) / n if n else None,
        "solvable_no_share": len(no) / n if n else None,
        "solvable_unknown_share": len(unknown) / n if n else None,
        "yes_by_search": sum(SEARCH in e["evidence"] for e in yes),
        "yes_by_search_jax_only": sum(SEARCH_JAX_ONLY in e["evidence"] for e in yes),
        "yes_by_random_policy_only": sum(e["evidence"] == [RANDOM_POLICY] for e in yes),
        "yes_with_pymunk_plan": sum(bool(e["plan_pymunk"]) for e in yes),
        "unknown_searched_clicks": sorted({e["searched_clicks"] for e in unknown if e["searched_clicks"] is not None}),
        "unknown_search_cut": sum(bool(e["search_cut"]) for e in unknown),
        **({"levels_on_pymunk": on_pymunk} if on_pymunk else {}),
    }


def _settings(rollouts: int, seed: int, max_clicks: int, time_budget_s: float | None,
              on_pymunk: bool = False) -> dict[str, Any]:
    settings = {
        "random_policy": {"rollouts": rollouts, "seed": seed,
                          "policy": "uniform random over the 7 actions at every 0.4 s decision (env defaults), 15 s; "
                                    "vsfl.grounding.sample_complexity.random_policy_success, action keys by level "
                                    "position in the set"},
        "search": {"max_clicks": max_clicks, "time_budget_s": time_budget_s, "decision_grid_s": DECISION_S,
                   "plans": "0..max_clicks clicks, distinct eliminable blocks, strictly increasing grid times; "
                            "stops at the first plan that solves on the JAX plan simulator and on pymunk"},
    }
    if on_pymunk:
        settings["pymunk"] = {"levels": "the levels the batched simulator refuses (entries with backend 'pymunk'): "
                                        "random rollouts played on the pymunk reference (PymunkEnv, the same action "
                                        "keys); no plan search (see each entry's 'search')"}
    return settings


def _dump(data: Mapping[str, Any]) -> str:
    """JSON with one level entry per line (readable diffs), as the suite files."""
    head = {k: v for k, v in data.items() if k != "levels"}
    text = json.dumps(head, indent=2)[:-2] + ',\n  "levels": [\n'
    body = ",\n".join("    " + json.dumps(entry, separators=(", ", ": ")) for entry in data["levels"])
    return text + body + ("\n" if body else "") + "  ]\n}\n"


def _write(path: Path, data: Mapping[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as handle:
        handle.write(_dump(data))
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def compute(level_set: LevelSet, *, rollouts: int = DEFAULT_ROLLOUTS, seed: int = DEFAULT_SEED,
            max_clicks: int = DEFAULT_MAX_CLICKS, time_budget_s: float | None = DEFAULT_TIME_BUDGET_S,
            directory: Path | None = None, progress: ProgressFactory = _noop_progress,
            log: Callable[[str], None] = lambda line: None) -> dict[str, Any]:
    """Compute the set's headroom and write ``<name>.headroom.json`` (in `directory`, default
    the suites folder) after the random-policy part on the batched simulator, after each level's
    random rollouts on pymunk (`LevelSet.pymunk`) and after every level's entry, so that a
    killed run resumes: a rerun with the same levels and settings keeps what the file already
    holds."""
    from vsfl import __version__
    from vsfl.grounding.sample_complexity import random_policy_success

    path = headroom_path(level_set.name, directory)
    content_hash = level_set.content_hash()
    on_pymunk = set(level_set.pymunk)
    settings = _settings(rollouts, seed, max_clicks, time_budget_s, bool(on_pymunk))
    old = read(path) if path.is_file() else None
    resumable = (old is not None and old.get("suite_hash") == content_hash
                 and {k: old.get(k) for k in settings} == json.loads(json.dumps(settings)))
    done = {e["name"]: e for e in old["levels"]} if resumable else {}
    random_part = old.get("random_part") if resumable else None
    if resumable:
        log(f"{level_set.name}: resuming {path.name} ({len(done)} of {level_set.size} levels done)")

    if random_part is None and resumable and all(
            done.get(n, {}).get("hash") == lv.stable_hash() for n, lv in zip(level_set.names, level_set.levels)):
        # a complete file: every level is kept, so its successes are all the random part needed
        random_part = {"successes": [done[n]["random_successes"] for n in level_set.names],
                       "first_success": [-1] * level_set.size}
    if random_part is None:
        # The batched simulator's levels at once; the pymunk ones (skipped here) one by one below.
        sc = random_policy_success(level_set.levels, rollouts=rollouts, seed=seed,
                                   progress=progress(f"{level_set.name}: random-policy rollouts",
                                                     level_set.size * rollouts, "episodes"))
        random_part = {"successes": [int(v) for v in sc.successes], "first_success": [int(v) for v in sc.first_success],
                       "seconds": round(sc.seconds, 2), "pymunk_pending": sorted(on_pymunk)}
    data: dict[str, Any] = {
        "format": FORMAT,
        "suite": level_set.name,
        "suite_hash": content_hash,
        "complete": False,
        **settings,
        "made_by": {"command": f"{COMMAND} {level_set.name} --rollouts {rollouts} --max-clicks {max_clicks} "
                               f"--time-budget {time_budget_s} --seed {seed}", "vsfl_version": __version__},
        "left_out": list(level_set.notes),
        "summary": None,
        "random_part": random_part,
        "levels": [done[n] for n in level_set.names if n in done],  # kept until the loop below replaces them
    }
    _write(path, data)
    pending = list(random_part.get("pymunk_pending") or [])
    if pending:
        from vsfl.grounding.sample_complexity import pymunk_outcomes

        rollout_done = progress(f"{level_set.name}: random-policy rollouts on pymunk", len(pending) * rollouts,
                                "episodes")
        for i in list(pending):
            solved = pymunk_outcomes(level_set.levels[i], i, rollouts, seed, rollout_done)
            random_part["successes"][i] = int(solved.sum())
            random_part["first_success"][i] = int(np.argmax(solved)) if solved.any() else -1
            pending.remove(i)
            random_part["pymunk_pending"] = list(pending)
            _write(path, data)  # a killed run resumes after the last finished level
    data["levels"] = []
    advance = progress(f"{level_set.name}: plan search (<= {max_clicks} clicks)", level_set.size, "levels")
    for i, (name, level) in enumerate(zip(level_set.names, level_set.levels)):
        entry = done.get(name)
        if entry is None or entry.get("hash") != level.stable_hash():
            if i in on_pymunk:
                entry = pymunk_level_headroom(level, name, random_part["successes"][i], rollouts,
                                              random_part["first_success"][i], i, seed)
            else:
                entry = level_headroom(level, name, random_part["successes"][i], rollouts,
                                       random_part["first_success"][i], i, seed, max_clicks, time_budget_s)
        data["levels"].append(entry)
        data["summary"] = summary_of(data["levels"])
        _write(path, data)
        advance(1)
    data["complete"] = True
    data["summary"] = summary_of(data["levels"])
    del data["random_part"]  # only a resume needs it; the entries hold the successes
    _write(path, data)
    return data
