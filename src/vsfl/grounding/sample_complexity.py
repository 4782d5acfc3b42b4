"""Sample-complexity groundedness (thesis §4.1, §5.1): the uniform random policy's success rate
on each level of a pool, `rollouts` episodes per level (500 in the thesis).

The policy draws one of the 7 actions uniformly at every decision of the training env
(`vsfl.game.env`, default `EnvParams`: one decision = 24 frames = 0.4 s; 15 s episodes). A
level is less grounded the nearer its rate is to 0% (too hard for the reference policy) or to
100% (solved by chance). Levels run on the batched JAX simulator (`random_policy`); a level it
refuses (`UnsupportedLevel`: several balls, dynamic blocks, joints, springs) is skipped with
the reason, or played on the pymunk backend (`PymunkEnv`, slow) when `pymunk_fallback` is set,
with the same action sequences.

Long runs are cut into blocks of whole levels; after each block the outcomes are saved to
`checkpoint` (an .npz), and a run given the same checkpoint, levels, rollouts and seed goes on
from the last saved block.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import numpy as np

from vsfl.errors import UserError
from vsfl.game.level import Level, fast_backend_refusal
from vsfl.game.level_arrays import MAX_BLOCKS, LevelArrays
from vsfl.grounding.random_policy import (
    OUTCOMES,
    PENDING,
    SUCCESS_CODES,
    QueueSettings,
    job_key,
    play_random_policy,
    random_action,
)

DEFAULT_ROLLOUTS = 500
BLOCK_EPISODES = 1_000_000
"""Episodes per checkpointed block (about two minutes on two cores)."""

HISTOGRAM_EDGES = np.linspace(0.0, 1.0, 11)
"""Figure 5.1 (left): bars for exactly 0%, ten 10% bins of (0, 100%), and exactly 100%."""


@dataclasses.dataclass
class SampleComplexity:
    """The random policy on one pool.

    successes: (n_levels,) int successes out of `rollouts` (-1 for a skipped level);
    backend: per level "jax", "pymunk" or None (skipped); skipped: level index -> reason;
    outcomes: totals per `OUTCOMES` name over the JAX levels; mean_decisions: decisions played
    per JAX episode before it was decided (early stopping included); seconds: wall time;
    first_success: (n_levels,) the first rollout index that succeeded on the level's backend (-1:
    none, or a skipped level), so that its actions can be replayed (`random_action`).
    """

    rollouts: int
    seed: int
    successes: np.ndarray
    backend: list[str | None]
    skipped: dict[int, str]
    outcomes: dict[str, int]
    mean_decisions: float
    seconds: float
    compile_seconds: float = 0.0
    first_success: np.ndarray | None = None

    @property
    def grounded(self) -> np.ndarray:
        """(n,) bool: levels that were played."""
        return self.successes >= 0

    @property
    def success_rates(self) -> np.ndarray:
        """(n,) float success rate per level, NaN for skipped levels."""
        return np.where(self.grounded, self.successes / self.rollouts, np.nan)

    def histogram(self) -> dict[str, list]:
        """Figure 5.1 (left): counts of levels at exactly 0%, then in each bin [a, b) of 10%
        (the first excludes 0 itself, the last 100%), then at exactly 100%. Labels "0%",
        "0-10%", ..., "90-100%", "100%"."""
        rates = self.success_rates[self.grounded]
        inner = rates[(rates > 0) & (rates < 1)]
        counts, _ = np.histogram(inner, bins=HISTOGRAM_EDGES)
        labels = ["0%"] + [f"{int(a * 100)}-{int(b * 100)}%" for a, b in itertools.pairwise(HISTOGRAM_EDGES)] + ["100%"]
        return {
            "labels": labels,
            "counts": [int(np.sum(rates == 0))] + [int(c) for c in counts] + [int(np.sum(rates == 1))],
        }

    def summary(self) -> dict:
        """JSON-ready figures: counts, the shares of levels at 0% and at 100% (of the levels
        played), mean/median success rate, the histogram, the outcome mix and the skips."""
        rates = self.success_rates[self.grounded]
        n = int(rates.size)
        return {
            "policy": "uniform random over the 7 actions at every 0.4 s decision (env defaults)",
            "rollouts_per_level": self.rollouts,
            "seed": self.seed,
            "levels": int(self.successes.size),
            "levels_played": n,
            "levels_skipped": len(self.skipped),
            "levels_on_pymunk": sum(b == "pymunk" for b in self.backend),
            "share_zero": float(np.mean(rates == 0)) if n else None,
            "share_full": float(np.mean(rates == 1)) if n else None,
            "mean_success": float(np.mean(rates)) if n else None,
            "median_success": float(np.median(rates)) if n else None,
            "histogram": self.histogram(),
            "outcomes_jax": self.outcomes,
            "mean_decisions_jax": self.mean_decisions,
            "seconds": self.seconds,
            "compile_seconds": self.compile_seconds,
            "skipped": {str(i): reason for i, reason in sorted(self.skipped.items())},
        }


def stack_levels(levels: Sequence[Level]) -> LevelArrays:
    """A batch of padded levels (host numpy), as `vsfl.game.level_arrays.stack` of `from_level`
    gives, built in one pass; every level must be valid and one the fast backend runs."""
    n = len(levels)
    block_a = np.zeros((n, MAX_BLOCKS, 2), np.float32)
    block_b = np.zeros((n, MAX_BLOCKS, 2), np.float32)
    eliminable = np.zeros((n, MAX_BLOCKS), bool)
    ball = np.zeros((n, 3), np.float32)
    num_blocks = np.zeros(n, np.int32)
    for i, level in enumerate(levels):
        k = level.num_blocks
        if k:
            ends = np.asarray(level.blocks, np.float32)
            block_a[i, :k], block_b[i, :k] = ends[:, 0], ends[:, 1]
        eliminable[i, :k] = np.asarray(level.eli[:k], bool)
        ball[i] = level.balls[0]
        num_blocks[i] = k
    exists = np.arange(MAX_BLOCKS)[None, :] < num_blocks[:, None]
    return LevelArrays(
        block_a=block_a, block_b=block_b, block_exists=exists, eliminable=eliminable, ball=ball, num_blocks=num_blocks
    )


def _run_digest(levels: Sequence[Level], rollouts: int, seed: int) -> str:
    text = f"{rollouts}|{seed}|" + ",".join(level.stable_hash() for level in levels)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _load_checkpoint(path: Path | None, digest: str, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, int]:
    """(outcome, decisions, levels done) from `path`, or fresh arrays."""
    fresh = (np.zeros(shape, np.int8), np.zeros(shape, np.int8), 0)
    if path is None or not path.is_file():
        return fresh
    try:
        with np.load(path) as data:
            if str(data["digest"]) != digest or data["outcome"].shape != shape:
                raise UserError(
                    f"{path}: checkpoint of another run (levels, rollouts or seed differ); "
                    "delete it or choose another output folder"
                )
            return data["outcome"].copy(), data["decisions"].copy(), int(data["levels_done"])
    except (OSError, KeyError, ValueError) as exc:
        raise UserError(f"{path}: unreadable checkpoint ({exc}); delete it to start over") from None


def _save_checkpoint(path: Path, digest: str, outcome: np.ndarray, decisions: np.ndarray, levels_done: int) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, digest=np.asarray(digest), outcome=outcome, decisions=decisions, levels_done=np.asarray(levels_done))
    tmp.replace(path)


def pymunk_outcomes(
    level: Level, level_index: int, rollouts: int, seed: int, progress: Callable[[int], None] | None = None
) -> np.ndarray:
    """Whether each rollout of the random policy solves `level` on the pymunk backend (any valid
    level): bool [rollouts], with the action sequences of `random_policy` for (seed,
    level_index, rollout). Full episodes, no early stop."""
    from vsfl.game.pymunk_env import PymunkEnv

    env = PymunkEnv(level)
    max_decisions = -(-env.max_frames // (env.frame_skip * env.action_repeat))
    actions = np.asarray(
        jax.jit(
            jax.vmap(
                lambda r: jax.vmap(lambda d: random_action(job_key(seed, level_index, r), d))(np.arange(max_decisions))
            )
        )(np.arange(rollouts))
    )
    solved = np.zeros(rollouts, bool)
    for r in range(rollouts):
        env.reset()
        for d in range(max_decisions):
            _, terminated, truncated, _ = env.decide(int(actions[r, d]))
            if terminated or truncated:
                break
        solved[r] = terminated
        if progress is not None:
            progress(1)
    return solved


def pymunk_successes(
    level: Level, level_index: int, rollouts: int, seed: int, progress: Callable[[int], None] | None = None
) -> int:
    """How many of `pymunk_outcomes`' rollouts solve the level."""
    return int(pymunk_outcomes(level, level_index, rollouts, seed, progress).sum())


def random_policy_success(
    levels: Sequence[Level],
    rollouts: int = DEFAULT_ROLLOUTS,
    seed: int = 0,
    lanes_per_device: int = 2048,
    pymunk_fallback: bool = False,
    checkpoint: str | Path | None = None,
    progress: Callable[[int], None] | None = None,
) -> SampleComplexity:
    """The random policy's successes on every level of `levels` (see the module docstring).

    progress(n) receives the number of episodes finished (skipped levels count as finished).
    Raises `UserError` for rollouts < 1 or a checkpoint of another run, `InvalidLevel` for an
    invalid level.
    """
    if rollouts < 1:
        raise UserError(f"rollouts must be >= 1, got {rollouts}")
    start = time.perf_counter()
    levels = list(levels)
    jax_index, skipped = [], {}
    for i, level in enumerate(levels):
        level.check()
        reason = fast_backend_refusal(level)
        if reason is None:
            jax_index.append(i)
        else:
            skipped[i] = reason
    successes = np.full(len(levels), -1, np.int64)
    first_success = np.full(len(levels), -1, np.int64)
    backend: list[str | None] = [None] * len(levels)
    outcomes = {name: 0 for code, name in OUTCOMES.items() if code != PENDING}
    mean_decisions = float("nan")
    compile_seconds = 0.0

    if jax_index:
        path = Path(checkpoint) if checkpoint is not None else None
        jax_levels = [levels[i] for i in jax_index]
        digest = _run_digest(jax_levels, rollouts, seed)
        shape = (len(jax_index), rollouts)
        outcome, decisions, done = _load_checkpoint(path, digest, shape)
        if progress is not None and done:
            progress(done * rollouts)
        settings = QueueSettings(rollouts=rollouts, seed=seed, lanes_per_device=lanes_per_device)
        per_block = max(1, BLOCK_EPISODES // rollouts)
        table = stack_levels([levels[i] for i in jax_index])
        while done < len(jax_index):
            stop = min(done + per_block, len(jax_index))
            # Job ids run over the JAX levels; actions are keyed by the level's place in the pool.
            jobs = np.arange(done * rollouts, stop * rollouts)
            result = play_random_policy(table, settings, jobs=jobs, level_ids=np.asarray(jax_index), progress=progress)
            compile_seconds += result.compile_seconds
            outcome[done:stop], decisions[done:stop] = result.outcome[done:stop], result.decisions[done:stop]
            done = stop
            if path is not None:
                _save_checkpoint(path, digest, outcome, decisions, done)
        for k, i in enumerate(jax_index):
            solved = np.isin(outcome[k], SUCCESS_CODES)
            successes[i] = int(np.sum(solved))
            first_success[i] = int(np.argmax(solved)) if solved.any() else -1
            backend[i] = "jax"
        outcomes = {name: int(np.sum(outcome == code)) for code, name in OUTCOMES.items() if code != PENDING}
        mean_decisions = float(decisions.mean())

    for i in sorted(skipped):
        if pymunk_fallback:
            solved = pymunk_outcomes(levels[i], i, rollouts, seed, progress)
            successes[i] = int(solved.sum())
            first_success[i] = int(np.argmax(solved)) if solved.any() else -1
            backend[i] = "pymunk"
        elif progress is not None:
            progress(rollouts)
    if pymunk_fallback:
        skipped = {}
    return SampleComplexity(
        rollouts=rollouts,
        seed=seed,
        successes=successes,
        backend=backend,
        skipped=skipped,
        outcomes=outcomes,
        mean_decisions=mean_decisions,
        seconds=time.perf_counter() - start,
        compile_seconds=compile_seconds,
        first_success=first_success,
    )
