"""Zero-shot evaluation: success rate per level and per test set, for every lane (seed) of a run.

Protocol (thesis §5.2, 20 episodes per level by default): every (level, episode) pair is a fresh
environment on that level, played by the policy to the end of its first episode (at most
`EnvParams.max_decisions` decisions = 15 s); a level's success rate is the fraction of its
episodes that were solved. Actions are sampled from the policy (stochastic, the thesis'
protocol) or its argmax (`greedy`; the game is deterministic, so one greedy episode per level
says all and `episodes` is set to 1).

All pairs of all sets go through the batched env at once: the pair axis is cut into one shard
per JAX device (`jax.pmap` over the accelerators; on a CPU one device, `default_devices`) and, on each device, into
chunks of at most `chunk_size` envs played one after another (`lax.map`) to bound memory; the
lanes (seeds) are vmapped. Random draws depend on the key, the pair layout and the number of
devices, so an evaluation is reproducible on the same machine.

    evaluator = Evaluator(networks, env_params, sets, episodes=20)
    success = evaluator(params, key)   # {set name: f32 [lanes, levels]}, params with a lane axis
    success = evaluator(params, key, progress=advance)  # the same, one chunk at a time

With `progress`, the chunks are played one call per chunk index (every device's chunk of that
index together), each with the key it gets in the one-call program, and `progress(n)` is told of
each call's real (level, episode) pairs: the same results, bit for bit, as the one call, with a
progress report between chunks. The chunk's shape is fixed (the last is padded), so that program
is compiled once.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vsfl.errors import UserError
from vsfl.experiments.testsets import LevelSet
from vsfl.game.level_arrays import LevelArrays
from vsfl.ppo.networks import Networks
from vsfl.ppo.rollout import make_play
from vsfl.ppo.scoring import episode_index

EVAL_FILE = "eval.jsonl"
"""Zero-shot evaluations during a run: one line per evaluation and lane."""


def make_first_episode_solved(env_params, networks: Networks, greedy: bool = False):
    """`solved(params, key, levels[N]) -> bool[N]`: whether each env's first episode was solved
    (one lane's params, no lane axis)."""
    play = make_play(env_params, networks, env_params.max_decisions, record=False, greedy=greedy)

    def solved(params, key, levels):
        outcomes, _ = play(params, key, levels)
        first = episode_index(outcomes.done) == 0
        return jnp.any(jnp.logical_and(outcomes.solved, first), axis=0)

    return solved


def _take(levels: LevelArrays, index: np.ndarray) -> LevelArrays:
    return jax.tree.map(lambda x: jnp.asarray(np.asarray(x)[index]), levels)


def default_devices() -> int:
    """Devices an evaluation is sharded over by default: every local accelerator, but one CPU
    device: on the 2-core machine one jitted program (whose simulator and network kernels use
    both cores) evaluated faster than the same work pmapped over the two host devices, and its
    compiled program, unlike the pmapped one, is kept by JAX's persistent compilation cache
    (benchmarks/RESULTS.md, "A whole run against its updates and SB3")."""
    return 1 if jax.default_backend() == "cpu" else jax.local_device_count()


class Evaluator:
    """Success rates of every level of `sets` (shared by all lanes) or, with `lane_levels`, of
    one level per lane (single-task fine-tuning: lane i plays only `lane_levels[i]`).

    __call__(params, key) -> {set name: np.ndarray f32 [lanes, levels of the set]}; params have a
    leading lane axis. With `lane_levels` the result is {name: [lanes, 1]}.

    The levels of a set that are played on pymunk (`LevelSet.pymunk`, a ``pymunk_fallback``
    suite) go to a `PymunkEvaluator` (same protocol, host-side, slow; its key is
    ``fold_in(key, PYMUNK_KEY)``), the others to the batched env; the rates are put back in
    the set's level order. `pymunk_progress(n)` is told of the pymunk part's env decisions
    (`PymunkEvaluator`).
    """

    PYMUNK_KEY = 0x70796D
    """Folded into the evaluation key for the episodes played on pymunk."""

    def __init__(self, networks: Networks, env_params, sets: Sequence[LevelSet] = (), *, episodes: int = 20,
                 greedy: bool = False, chunk_size: int = 2048, lane_levels: LevelArrays | None = None,
                 lane_set_name: str = "level", devices: int | None = None,
                 pymunk_progress: Callable[[int], None] | None = None):
        if episodes < 1:
            raise UserError(f"--episodes must be at least 1, got {episodes}")
        self.greedy = greedy
        self.episodes = 1 if greedy else episodes
        self.per_lane = lane_levels is not None
        sets = list(sets)
        self.pymunk, self._layout = None, None
        if not self.per_lane and any(s.pymunk for s in sets):
            from vsfl.experiments.pymunk_eval import PymunkEvaluator

            self._layout = [(s.name, s.size, s.fast, list(s.pymunk)) for s in sets]
            self.pymunk = PymunkEvaluator(networks, env_params, [s.levels[i] for s in sets for i in s.pymunk],
                                          episodes=episodes, greedy=greedy, progress=pymunk_progress)
            sets = [part for part in (s.fast_part() for s in sets) if part is not None]
            if not sets:  # every level is played on pymunk
                self.sizes, self.num_pairs, self.devices, self.chunk, self._run = {}, 0, 1, 0, None
                return
        if self.per_lane:
            self.sizes = {lane_set_name: 1}
            base = lane_levels
            level_index = np.zeros(1, np.int64)
        else:
            if not sets:
                raise UserError("nothing to evaluate: no test set")
            self.sizes = {s.name: s.size for s in sets}
            base = jax.tree.map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *[s.arrays for s in sets])
            level_index = np.arange(sum(self.sizes.values()))
        pairs = np.repeat(level_index, self.episodes)  # pair p plays level pairs[p]
        self.num_pairs = len(pairs)
        self.devices = devices or default_devices()
        if self.num_pairs < self.devices:
            self.devices = 1
        per_device = -(-self.num_pairs // self.devices)
        self.chunk = min(chunk_size, per_device)
        num_chunks = -(-per_device // self.chunk)
        padded = self.devices * num_chunks * self.chunk
        pairs = np.concatenate([pairs, np.full(padded - self.num_pairs, pairs[0])])
        shape = (self.devices, num_chunks, self.chunk)
        if self.per_lane:  # [lanes, D, chunks, chunk] -> the lane axis after the device axis
            self.levels = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)[:, None][:, pairs].reshape(
                (x.shape[0],) + shape + x.shape[1:]).swapaxes(0, 1)), base)
        else:
            self.levels = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)[pairs].reshape(shape + x.shape[1:])), base)
        solved = make_first_episode_solved(env_params, networks, greedy)

        def one_lane(params, key, levels):  # levels [chunks, chunk]
            keys = jax.random.split(key, levels.ball.shape[0])
            return jax.lax.map(lambda args: solved(params, args[1], args[0]), (levels, keys))

        lanes = jax.vmap(one_lane, in_axes=(0, 0, 0 if self.per_lane else None))

        def on_device(params, key, levels, device):
            # Every lane and device draws its own episodes (lanes of untrained, near-uniform
            # policies would otherwise play the same actions).
            num_lanes = jax.tree.leaves(params)[0].shape[0]
            keys = jax.vmap(lambda lane: jax.random.fold_in(jax.random.fold_in(key, device), lane))(
                jnp.arange(num_lanes))
            return lanes(params, keys, levels)

        def chunk_on_device(params, key, levels, device, c):
            # Chunk c of one device: the keys and levels that lax.map gives it in `on_device`.
            num_lanes = jax.tree.leaves(params)[0].shape[0]
            keys = jax.vmap(lambda lane: jax.random.split(jax.random.fold_in(jax.random.fold_in(key, device), lane),
                                                          num_chunks)[c])(jnp.arange(num_lanes))
            chunk = jax.tree.map(lambda x: x[:, c] if self.per_lane else x[c], levels)
            return jax.vmap(solved, in_axes=(0, 0, 0 if self.per_lane else None))(params, keys, chunk)

        self.num_chunks = num_chunks
        if self.devices > 1:
            self._run = jax.pmap(on_device, in_axes=(None, None, 0, 0))
            self._run_chunk = jax.pmap(chunk_on_device, in_axes=(None, None, 0, 0, None))
        else:
            self._run = jax.jit(lambda p, k, lv, d: on_device(p, k, jax.tree.map(lambda x: x[0], lv), d[0])[None])
            self._run_chunk = jax.jit(lambda p, k, lv, d, c: chunk_on_device(
                p, k, jax.tree.map(lambda x: x[0], lv), d[0], c)[None])

    def __call__(self, params, key, progress: Callable[[int], None] | None = None) -> dict[str, np.ndarray]:
        """The success rates (class docstring). With `progress`, the batched env's part is
        played one chunk index at a time, `progress(n)` told of each one's n real (level,
        episode) pairs (`num_pairs` in all), with results equal to those without it (module
        docstring); the pymunk part reports through `pymunk_progress`."""
        params = jax.device_get(params)  # replicated by pmap; may arrive sharded by the training loop
        if self._run is None:
            result = {}
        elif progress is None:
            result = self._batched(params, key)
        else:
            result = self._chunked(params, key, progress)
        if self.pymunk is None:
            return result
        rates = self.pymunk(params, jax.random.fold_in(key, self.PYMUNK_KEY))
        merged, start = {}, 0
        for name, size, fast, on_pymunk in self._layout:
            full = np.zeros((rates.shape[0], size), np.float32)
            if fast:
                full[:, fast] = result[name]
            full[:, on_pymunk] = rates[:, start:start + len(on_pymunk)]
            start += len(on_pymunk)
            merged[name] = full
        return merged

    def _batched(self, params, key) -> dict[str, np.ndarray]:
        out = self._run(params, key, self.levels, jnp.arange(self.devices))  # [D, lanes, chunks, chunk]
        return self._rates(np.asarray(jax.device_get(out)))

    def _chunked(self, params, key, progress: Callable[[int], None]) -> dict[str, np.ndarray]:
        devices = jnp.arange(self.devices)
        # real pairs in chunk index c: device d's chunk c holds pairs (d * chunks + c) * chunk + [0, chunk)
        starts = (np.arange(self.devices)[:, None] * self.num_chunks + np.arange(self.num_chunks)[None]) * self.chunk
        real = np.clip(self.num_pairs - starts, 0, self.chunk).sum(axis=0)
        parts = []
        for c in range(self.num_chunks):
            out = self._run_chunk(params, key, self.levels, devices, c)  # [D, lanes, chunk]
            parts.append(np.asarray(jax.device_get(out)))
            progress(int(real[c]))
        return self._rates(np.stack(parts, axis=2))

    def _rates(self, out: np.ndarray) -> dict[str, np.ndarray]:
        """Per set, per lane and level, the solved share of its episodes, from the solved flags
        [D, lanes, chunks, chunk] of every padded pair."""
        out = out.swapaxes(0, 1)
        lanes = out.shape[0]
        solved = out.reshape(lanes, -1)[:, : self.num_pairs].reshape(lanes, -1, self.episodes)
        rates = solved.mean(axis=2).astype(np.float32)
        result, start = {}, 0
        for name, size in self.sizes.items():
            result[name] = rates[:, start:start + size]
            start += size
        return result


def summarise(success: dict[str, np.ndarray]) -> dict[str, dict[str, Any]]:
    """Per set: mean success per lane, its mean over lanes and the standard error over lanes
    (0 with one lane)."""
    out = {}
    for name, rates in success.items():
        per_lane = rates.mean(axis=1)
        se = float(per_lane.std(ddof=1) / math.sqrt(len(per_lane))) if len(per_lane) > 1 else 0.0
        out[name] = {"per_lane": per_lane.tolist(), "mean": float(per_lane.mean()), "se": se}
    return out


def eval_lines(iteration: int, lanes: Sequence[dict], success: dict[str, np.ndarray],
               progress: dict[str, Sequence[int]], episodes: int, greedy: bool) -> list[dict]:
    """The eval.jsonl lines of one evaluation: one per lane, with its label fields (seed, ...),
    its step counters (`progress`: name -> per-lane values), `eval/<set>/success` (the set's
    mean) and `eval/<set>/levels` (per-level success rates)."""
    lines = []
    for i, lane in enumerate(lanes):
        line: dict[str, Any] = {"iteration": int(iteration), **lane}
        line.update({k: int(v[i]) for k, v in progress.items()})
        line.update({"episodes": episodes, "greedy": greedy})
        for name, rates in success.items():
            line[f"eval/{name}/success"] = float(rates[i].mean())
            line[f"eval/{name}/levels"] = [round(float(v), 4) for v in rates[i]]
        lines.append(line)
    return lines


# ------------------------------------------------------------------------------ from a checkpoint
def lane_params(params, run_info: dict):
    """The checkpoint's params with a lane axis (a run that did not vmap gets one of size 1)."""
    if "lanes" in run_info or "num_seeds" in run_info:
        return params
    return jax.tree.map(lambda x: jnp.asarray(x)[None], params)


def lane_labels(run_info: dict, lanes: int) -> list[dict]:
    """The label of each lane of a checkpoint: run info "lanes", else {"seed": s}."""
    if "lanes" in run_info:
        return [dict(lane) for lane in run_info["lanes"]]
    seeds = run_info.get("seeds") or list(range(lanes))
    return [{"seed": int(s)} for s in seeds]


def split_summaries(sets: Sequence[LevelSet], success: dict[str, np.ndarray]) -> dict[str, dict[str, dict]]:
    """Per set with splits (`LevelSet.splits`), per split in first-seen order: its level count,
    `summarise`'s mean / s.e. / per-lane means over its levels, and its headroom (`random_policy`
    and `solvable`, from the set's headroom file; None without one). Sets without splits are
    left out."""
    from vsfl.experiments import headroom

    out = {}
    for s in sets:
        if not s.splits:
            continue
        found = headroom.for_set(s)
        parts = {}
        for split in dict.fromkeys(s.splits):
            index = [i for i, one in enumerate(s.splits) if one == split]
            summary = summarise({split: success[s.name][:, index]})[split]
            reference = None if found is None else headroom.subset(found, index, split).summary()
            parts[split] = {"levels": len(index), **summary, "headroom": reference}
        out[s.name] = parts
    return out


def evaluate_checkpoint(path: str | Path, sets: Sequence[LevelSet], episodes: int = 20, greedy: bool = False,
                        seed: int = 0, notes: Sequence[str] = (),
                        pymunk_progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Evaluate every lane of a checkpoint (a run folder's latest, or one checkpoint folder) on
    `sets`. Returns the result object `write_result` stores (checkpoint, iteration, lanes, their
    step counters, per set: level names, content hash, per-lane per-level success, the positions
    of the levels played on pymunk and the splits where the set has them, summary, per split
    summary (`split_summaries`), and the set's headroom -- random-policy success and solvable
    share, None when no headroom file matches the set, `vsfl.experiments.headroom`).
    `pymunk_progress(n)`: told of n more env decisions done on pymunk (`pymunk_steps` in all)."""
    from vsfl.experiments import headroom
    from vsfl.ppo import checkpoint

    config, networks, params, run_info = checkpoint.load_policy(path)
    root, iteration = checkpoint.locate(path)
    params = lane_params(params, run_info)
    lanes = int(jax.tree.leaves(params)[0].shape[0])
    evaluator = Evaluator(networks, config.env_params(), sets, episodes=episodes, greedy=greedy,
                          pymunk_progress=pymunk_progress)
    success = evaluator(params, jax.random.PRNGKey(seed))
    reference, stale = headroom.summaries(sets)
    return {
        "checkpoint": str(root / str(iteration)),
        "iteration": iteration,
        "method": run_info.get("method"),
        "lanes": lane_labels(run_info, lanes),
        "train_steps": run_info.get("train_steps"),
        "score_steps": run_info.get("score_steps"),
        "episodes": evaluator.episodes,
        "greedy": greedy,
        "devices": evaluator.devices,
        "seed": seed,
        "notes": list(notes) + stale,
        "sets": {s.name: {"levels": s.names, "hash": s.content_hash(), "success": success[s.name].round(4).tolist(),
                          **({"pymunk": list(s.pymunk)} if s.pymunk else {}),
                          **({"splits": list(s.splits)} if s.splits else {})}
                 for s in sets},
        "summary": summarise(success),
        "splits": split_summaries(sets, success),
        "headroom": reference,
    }


def checkpoint_lanes(run_info: dict) -> int:
    """Lanes of a checkpoint from its run info (`checkpoint.load_config`), without loading it:
    its "lanes", else "num_seeds", else one."""
    if "lanes" in run_info:
        return len(run_info["lanes"])
    return int(run_info.get("num_seeds") or 1)


def pymunk_levels(sets: Sequence[LevelSet]) -> int:
    """Levels of `sets` played on the pymunk reference."""
    return sum(len(s.pymunk) for s in sets)


def pymunk_steps(sets: Sequence[LevelSet], lanes: int, episodes: int = 20, greedy: bool = False) -> int:
    """Env decisions the pymunk part of an evaluation of `sets` by a checkpoint with `lanes`
    lanes reports to `pymunk_progress` in all (`PymunkEvaluator.total_steps`; 0 without a
    pymunk level)."""
    from vsfl.game.env import EnvParams

    return lanes * pymunk_levels(sets) * (1 if greedy else episodes) * EnvParams().max_decisions


def write_result(out_dir: str | Path, result: dict[str, Any]) -> list[Path]:
    """Write `result` as out_dir/eval.json and out_dir/eval.csv (set, level, lane, seed,
    success). Returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "eval.json").write_text(json.dumps(result, indent=1) + "\n")
    rows = ["set,level,lane,seed,success"]
    for name, data in result["sets"].items():
        for lane, (label, rates) in enumerate(zip(result["lanes"], data["success"])):
            rows.extend(f"{name},{level},{lane},{label.get('seed', '')},{rate}" for level, rate in
                        zip(data["levels"], rates))
    (out / "eval.csv").write_text("\n".join(rows) + "\n")
    return [out / "eval.json", out / "eval.csv"]


def merge_results(results: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Several `evaluate_checkpoint` results on the same sets (the seeds of one method of a
    sweep, one run folder each) as one: lanes, step counters and per-lane success side by side
    and the summary over every lane; "checkpoint" and "iteration" become lists, one per run."""
    if not results:
        raise UserError("no evaluation results to merge")
    first = results[0]
    names = list(first["sets"])
    for result in results[1:]:
        if list(result["sets"]) != names or any(result["sets"][n]["hash"] != first["sets"][n]["hash"] for n in names):
            raise UserError(f"{result['checkpoint']} was evaluated on other levels than {first['checkpoint']}")

    def joined(key: str):
        values = [r.get(key) for r in results]
        return None if any(v is None for v in values) else [x for v in values for x in v]

    sets = {n: {**first["sets"][n], "success": [row for r in results for row in r["sets"][n]["success"]]}
            for n in names}
    return {**first, "checkpoint": [r["checkpoint"] for r in results], "iteration": [r["iteration"] for r in results],
            "lanes": [lane for r in results for lane in r["lanes"]], "train_steps": joined("train_steps"),
            "score_steps": joined("score_steps"), "notes": list(dict.fromkeys(n for r in results for n in r["notes"])),
            "sets": sets, "summary": summarise({n: np.asarray(d["success"], dtype=float) for n, d in sets.items()})}


def result_table(result: dict[str, Any]):
    """A rich Table: set, levels, success mean +- standard error over lanes, the set's random
    policy and solvable share (headroom; n/a without a matching headroom file), per-lane means;
    under a set with splits, one row per split ("set / split")."""
    from rich.table import Table

    lanes = len(result["lanes"])
    mode = "greedy" if result["greedy"] else f"{result['episodes']} stochastic episodes per level"
    iteration = result["iteration"]
    at = (f"checkpoints {', '.join(map(str, iteration))}" if isinstance(iteration, list) else f"checkpoint {iteration}")
    method = f"{result['method']}: " if isinstance(iteration, list) and result.get("method") else ""
    table = Table(title=f"{method}zero-shot success ({mode}; {lanes} lane(s); {at})",
                  caption="random policy: uniform random actions (the floor); solvable >=: share of levels with a "
                          "known solving plan (the ceiling is at least this); n/a: no headroom file for the set")
    for column in ("set", "levels", "success", "± s.e.", "random policy", "solvable ≥", "per lane"):
        table.add_column(column, justify="left" if column in ("set", "per lane") else "right")
    reference = result.get("headroom") or {}
    splits = result.get("splits") or {}

    def row(label: str, levels: int, summary: dict, h: dict | None) -> None:
        table.add_row(label, str(levels), f"{100 * summary['mean']:.1f}%", f"{100 * summary['se']:.1f}",
                      "n/a" if h is None else f"{100 * h['random_policy']:.1f}%",
                      "n/a" if h is None else f"{100 * h['solvable']:.1f}%",
                      " ".join(f"{100 * v:.0f}%" for v in summary["per_lane"]))

    for name, summary in result["summary"].items():
        row(name, len(result["sets"][name]["levels"]), summary, reference.get(name))
        for split, part in splits.get(name, {}).items():
            row(f"{name} / {split}", part["levels"], part, part.get("headroom"))
    return table
