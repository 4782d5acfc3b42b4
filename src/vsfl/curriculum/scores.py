"""Level scores: PLR regret proxies from a rollout, learnability, the V-SFL weight, SFL top-K.

Rollout arrays are time-major, shape [T, B] (T policy steps of B envs). ``dones[t, b]`` is True
when step t ended env b's episode (solved or timed out); the next step starts a new episode.

Episode averaging (docs/references.md §4, as JaxUED does it): a per-step quantity is averaged over the
steps of each finished episode, then over the finished episodes of the env. An env with no
finished episode in the rollout (its one episode still running at the end) falls back to the
mean over all its T steps, so its score stays finite; `episodes_finished` says which case it is.
The steps of an unfinished trailing episode are left out when at least one episode finished.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vsfl.curriculum.types import LevelScores

SCORE_FUNCTIONS = ("positive_value_loss", "l1_value_loss", "max_mc")
"""The `LevelScores` fields a PLR buffer can rank by."""


def episode_stats(step_values: jnp.ndarray, dones: jnp.ndarray, time_average: bool = True):
    """Per-env mean over finished episodes of each episode's mean (time_average) or sum of
    `step_values` [T, B].

    Returns (mean f32[B], episodes_finished i32[B]); see the module docstring for envs with no
    finished episode (mean over all T steps, or the sum over them when not time-averaging)."""
    step_values = jnp.asarray(step_values, jnp.float32)
    dones = jnp.asarray(dones, bool)

    def scan_step(carry, inputs):
        episode_total, episode_steps, finished_total, finished_count = carry
        value, done = inputs
        episode_total = episode_total + value
        episode_steps = episode_steps + 1
        per_episode = episode_total / episode_steps if time_average else episode_total
        finished_total = finished_total + jnp.where(done, per_episode, 0.0)
        finished_count = finished_count + done.astype(jnp.int32)
        episode_total = jnp.where(done, 0.0, episode_total)
        episode_steps = jnp.where(done, 0, episode_steps)
        return (episode_total, episode_steps, finished_total, finished_count), None

    batch = step_values.shape[1:]
    init = (jnp.zeros(batch, jnp.float32), jnp.zeros(batch, jnp.int32), jnp.zeros(batch, jnp.float32),
            jnp.zeros(batch, jnp.int32))
    (_, _, finished_total, finished_count), _ = jax.lax.scan(scan_step, init, (step_values, dones))
    whole = step_values.mean(0) if time_average else step_values.sum(0)
    mean = jnp.where(finished_count > 0, finished_total / jnp.maximum(finished_count, 1), whole)
    return mean, finished_count


def positive_value_loss(advantages: jnp.ndarray, dones: jnp.ndarray) -> jnp.ndarray:
    """f32[B] PLR's positive value loss: episode-averaged mean_t max(A_t, 0) (A = GAE advantage)."""
    return episode_stats(jnp.maximum(advantages, 0.0), dones)[0]


def l1_value_loss(advantages: jnp.ndarray, dones: jnp.ndarray) -> jnp.ndarray:
    """f32[B] episode-averaged mean_t |A_t|."""
    return episode_stats(jnp.abs(advantages), dones)[0]


def max_mc(values: jnp.ndarray, dones: jnp.ndarray, max_return: jnp.ndarray) -> jnp.ndarray:
    """f32[B] MaxMC: episode-averaged mean_t (R_max - V_t), R_max f32[B] the best discounted
    return seen on the level."""
    return episode_stats(max_return[None] - values, dones)[0]


def best_discounted_return(rewards: jnp.ndarray, dones: jnp.ndarray, gamma: float) -> jnp.ndarray:
    """f32[B] the highest discounted return (from the episode's first step) over the finished
    episodes of the rollout; -inf for an env with no finished episode."""

    def scan_step(carry, inputs):
        running, discount, best = carry
        reward, done = inputs
        running = running + discount * reward
        best = jnp.where(done, jnp.maximum(best, running), best)
        running = jnp.where(done, 0.0, running)
        discount = jnp.where(done, 1.0, discount * gamma)
        return (running, discount, best), None

    batch = rewards.shape[1:]
    init = (jnp.zeros(batch, jnp.float32), jnp.ones(batch, jnp.float32), jnp.full(batch, -jnp.inf, jnp.float32))
    (_, _, best), _ = jax.lax.scan(scan_step, init, (jnp.asarray(rewards, jnp.float32), jnp.asarray(dones, bool)))
    return best


def success_from_outcomes(solved: jnp.ndarray, dones: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(success_rate f32[B], episodes_finished i32[B]) from per-step `solved` and `dones` [T, B]:
    solved episodes / finished episodes, 0 where none finished. `solved[t]` counts only where
    `dones[t]` (a solved step ends its episode)."""
    dones = jnp.asarray(dones, bool)
    finished = dones.sum(0).astype(jnp.int32)
    successes = (jnp.asarray(solved, bool) & dones).sum(0)
    return successes / jnp.maximum(finished, 1), finished


def level_scores(advantages: jnp.ndarray, values: jnp.ndarray, rewards: jnp.ndarray, dones: jnp.ndarray,
                 solved: jnp.ndarray, gamma: float, max_return: jnp.ndarray | None = None) -> LevelScores:
    """All `LevelScores` of a rollout on B levels from time-major [T, B] arrays.

    `max_return` (f32[B]) is R_max for MaxMC; by default the best discounted return of this
    rollout's finished episodes, or the highest value prediction on the level when none finished."""
    if max_return is None:
        best = best_discounted_return(rewards, dones, gamma)
        max_return = jnp.where(jnp.isfinite(best), best, jnp.max(values, 0))
    success_rate, finished = success_from_outcomes(solved, dones)
    episode_return, _ = episode_stats(rewards, dones, time_average=False)
    return LevelScores(
        positive_value_loss=positive_value_loss(advantages, dones),
        l1_value_loss=l1_value_loss(advantages, dones),
        max_mc=max_mc(values, dones, max_return),
        success_rate=success_rate.astype(jnp.float32),
        episodes_finished=finished,
        mean_return=jnp.where(finished > 0, episode_return, 0.0),
    )


def select_score(scores: LevelScores, score_function: str) -> jnp.ndarray:
    """f32[B] the named field of `scores` (one of `SCORE_FUNCTIONS`)."""
    if score_function not in SCORE_FUNCTIONS:
        raise ValueError(f"unknown score function {score_function!r}; known: {', '.join(SCORE_FUNCTIONS)}")
    return getattr(scores, score_function)


def learnability(success_rate: jnp.ndarray) -> jnp.ndarray:
    """p (1 - p): SFL's regret proxy, highest (0.25) at p = 0.5."""
    return success_rate * (1.0 - success_rate)


def vsfl_weight(success_rate: jnp.ndarray, alpha: float) -> jnp.ndarray:
    """p^alpha (1 - p)^(1 - alpha) (thesis §4.3), 0 < alpha < 1: highest at p = alpha, 0 at
    p = 0 and p = 1; alpha = 0.5 gives sqrt(p (1 - p)), ranking levels as SFL does."""
    p = jnp.clip(success_rate, 0.0, 1.0)
    return jnp.power(p, alpha) * jnp.power(1.0 - p, 1.0 - alpha)


def sfl_top_k(success_rate: jnp.ndarray, episodes_finished: jnp.ndarray,
              k: int) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """The K levels of highest learnability p(1-p) among N candidates.

    A level with no finished episode has no success estimate: it is excluded (ranked below
    every finished level, whatever its `success_rate` holds, NaN included).
    Returns (indices i32[K], learnability f32[K], valid bool[K]); `valid` is False for picks
    that are excluded levels (when fewer than K levels finished). Ties: lower index first."""
    finished = jnp.asarray(episodes_finished) > 0
    ranked = jnp.where(finished, learnability(jnp.where(finished, success_rate, 0.0)), -jnp.inf)
    values, indices = jax.lax.top_k(ranked, k)
    valid = finished[indices]
    return indices.astype(jnp.int32), jnp.where(valid, values, 0.0), valid
