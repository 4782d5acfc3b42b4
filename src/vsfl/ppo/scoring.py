"""The callables PPO hands to a curriculum (`vsfl.curriculum.types`), and evaluation.

- `make_rollout_and_score(config, env_params, networks) -> rollout_and_score`: one rollout on
  given levels, GAE, per-level `LevelScores`, and (train=True) the PPO update.
- `make_estimate_success(config, env_params, networks) -> estimate_success`: success rates of
  many levels under the current stochastic policy, no gradients.
- `make_evaluate(env_params, networks, greedy) -> evaluate`: first-episode success of each level
  over a number of independent episodes (zero-shot evaluation).

Scores follow the public implementations (docs/references.md §4): a statistic of an episode is its
mean over the episode's steps; a level's score is the mean over its episodes in the rollout,
the unfinished last one included (its advantages bootstrap from the critic).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vsfl.curriculum.types import LevelScores
from vsfl.ppo.config import PPOConfig
from vsfl.ppo.gae import gae
from vsfl.ppo.networks import Networks
from vsfl.ppo.rollout import Trajectory, make_play
from vsfl.ppo.rollout import batch_size as level_count
from vsfl.ppo.runner import Runner
from vsfl.ppo.update import UPDATE_METRIC_KEYS, Batch, make_update


def episode_index(done: jnp.ndarray) -> jnp.ndarray:
    """i32 [T, N]: which episode of its env (0 = the first) each step belongs to; the step that
    ends an episode belongs to it."""
    ended_before = jnp.cumsum(done.astype(jnp.int32), axis=0) - done.astype(jnp.int32)
    return ended_before


def episode_mean(x: jnp.ndarray, done: jnp.ndarray, include: jnp.ndarray) -> jnp.ndarray:
    """Mean over episodes of the per-episode mean of x, per env.

    x: [T, N, K]; done, include: bool [T, N] (steps left out count for nothing; an episode with
    no included step is not counted). The trailing unfinished episode counts. Returns [N, K],
    0 where an env has no counted episode."""
    weight = include.astype(x.dtype)

    def forward(carry, step):
        seg_sum, seg_count, total, episodes = carry
        value, d, w = step
        seg_sum = seg_sum + value * w[:, None]
        seg_count = seg_count + w
        close = jnp.logical_and(d, seg_count > 0)
        total = total + jnp.where(close[:, None], seg_sum / jnp.maximum(seg_count, 1.0)[:, None], 0.0)
        episodes = episodes + close.astype(x.dtype)
        seg_sum = jnp.where(d[:, None], 0.0, seg_sum)
        seg_count = jnp.where(d, 0.0, seg_count)
        return (seg_sum, seg_count, total, episodes), None

    num_envs, k = x.shape[1], x.shape[2]
    init = (jnp.zeros((num_envs, k)), jnp.zeros((num_envs,)), jnp.zeros((num_envs, k)), jnp.zeros((num_envs,)))
    (seg_sum, seg_count, total, episodes), _ = jax.lax.scan(forward, init, (x, done, weight))
    trailing = seg_count > 0
    total = total + jnp.where(trailing[:, None], seg_sum / jnp.maximum(seg_count, 1.0)[:, None], 0.0)
    episodes = episodes + trailing.astype(x.dtype)
    return jnp.where(episodes[:, None] > 0, total / jnp.maximum(episodes, 1.0)[:, None], 0.0)


def level_scores(traj: Trajectory, advantages: jnp.ndarray, mc_returns: jnp.ndarray,
                 first_episode_only: bool) -> LevelScores:
    """Per-env `LevelScores` [N] of a rollout (see `vsfl.curriculum.types`).

    advantages: GAE advantages [T, N]; mc_returns: discounted returns [T, N] (GAE with lambda 1
    plus the values: Monte-Carlo within an episode, bootstrapped at truncation and at the rollout's
    end). R_max of a level is the best mc_return at the start of one of its episodes in this
    rollout. With `first_episode_only` only each env's first episode counts (the one played on
    the level it started with, when later episodes were resampled).
    """
    done = traj.done
    index = episode_index(done)
    include = index == 0 if first_episode_only else jnp.ones_like(done)
    starts = jnp.concatenate([jnp.ones_like(done[:1]), done[:-1]], axis=0)
    r_max = jnp.max(jnp.where(jnp.logical_and(starts, include), mc_returns, -jnp.inf), axis=0)
    per_step = jnp.stack([jnp.maximum(advantages, 0.0), jnp.abs(advantages), r_max[None, :] - traj.values], axis=-1)
    means = episode_mean(per_step, done, include)
    finished = jnp.logical_and(done, include)
    episodes_finished = jnp.sum(finished.astype(jnp.int32), axis=0)
    solved = jnp.sum(jnp.logical_and(finished, traj.solved).astype(jnp.float32), axis=0)
    returns = jnp.sum(jnp.where(finished, traj.episode_returns, 0.0), axis=0)
    some = episodes_finished > 0
    denominator = jnp.maximum(episodes_finished, 1).astype(jnp.float32)
    return LevelScores(positive_value_loss=means[:, 0], l1_value_loss=means[:, 1], max_mc=means[:, 2],
                       success_rate=jnp.where(some, solved / denominator, 0.0),
                       episodes_finished=episodes_finished,
                       mean_return=jnp.where(some, returns / denominator, 0.0))


def rollout_metrics(traj: Trajectory) -> dict[str, jnp.ndarray]:
    """`charts/...` scalars over all episodes that finished in the rollout (NaN when none did)."""
    done = traj.done
    finished = jnp.sum(done.astype(jnp.float32))
    per_episode = jnp.where(finished > 0, 1.0 / finished, jnp.nan)
    return {
        "charts/episodes_finished": finished,
        "charts/episode_return": jnp.sum(jnp.where(done, traj.episode_returns, 0.0)) * per_episode,
        "charts/episode_length": jnp.sum(jnp.where(done, traj.episode_lengths, 0.0)) * per_episode,
        "charts/success_rate": jnp.sum(jnp.logical_and(done, traj.solved).astype(jnp.float32)) * per_episode,
        "charts/mean_value": jnp.mean(traj.values),
    }


def make_rollout_and_score(config: PPOConfig, env_params, networks: Networks, env=None):
    """Build `rollout_and_score(runner, key, levels, train, resample=None)` (contract in
    `vsfl.curriculum.types`). Metrics: `charts/...` of the rollout, the runner's step counters
    after the call (`charts/train_steps`, `charts/score_steps`) and `losses/...` (NaN when train
    is False, so that both kinds of call return the same keys, as `lax.cond` needs)."""
    play = make_play(env_params, networks, config.num_steps, record=True, env=env)
    update = make_update(config, networks)

    def rollout_and_score(runner: Runner, key: jax.Array, levels, train: bool, resample=None):
        play_key, update_key = jax.random.split(key)
        traj, last_value = play(runner.params, play_key, levels, resample)
        advantages, returns = gae(traj.rewards, traj.values, traj.terminated, traj.truncated, traj.truncation_values,
                                  last_value, config.gamma, config.gae_lambda)
        mc_advantages, _ = gae(traj.rewards, traj.values, traj.terminated, traj.truncated, traj.truncation_values,
                               last_value, config.gamma, 1.0)
        scores = level_scores(traj, advantages, mc_advantages + traj.values, first_episode_only=resample is not None)
        steps = traj.rewards.size
        if train:
            if level_count(levels) != config.num_envs:
                raise ValueError(f"a training rollout needs num_envs = {config.num_envs} levels, "
                                 f"got {level_count(levels)}")
            flat = lambda x: x.reshape((steps,) + x.shape[2:])
            batch = Batch(obs=flat(traj.obs), actions=flat(traj.actions), log_probs=flat(traj.log_probs),
                          advantages=flat(advantages), returns=flat(returns), values=flat(traj.values))
            runner, loss_metrics = update(runner, update_key, batch)
            runner = runner.replace(train_iterations=runner.train_iterations + 1,
                                    train_steps=runner.train_steps + steps)
        else:
            loss_metrics = {name: jnp.asarray(jnp.nan, jnp.float32) for name in UPDATE_METRIC_KEYS}
            runner = runner.replace(score_steps=runner.score_steps + steps)
        metrics = {**rollout_metrics(traj), **loss_metrics,
                   "charts/train_steps": runner.train_steps, "charts/score_steps": runner.score_steps}
        return runner, scores, metrics

    return rollout_and_score


def _chunked(levels, chunk: int):
    """Pad a LevelArrays batch [N] (with copies of its first level) to a multiple of `chunk` and
    reshape it to [N / chunk, chunk]."""
    n = level_count(levels)
    num_chunks = -(-n // chunk)
    pad = num_chunks * chunk - n

    def reshape(x):
        if pad:
            x = jnp.concatenate([x, jnp.repeat(x[:1], pad, axis=0)], axis=0)
        return x.reshape((num_chunks, chunk) + x.shape[1:])

    return jax.tree.map(reshape, levels), num_chunks


def make_estimate_success(config: PPOConfig, env_params, networks: Networks, env=None):
    """Build `estimate_success(runner, key, levels[N]) -> (runner, success_rate f32[N], finished
    i32[N])`: each level played by the current stochastic policy for `config.success_num_steps`
    policy steps with auto-reset to the same level, `config.success_batch_size` levels at a
    time. success_rate = solved / finished episodes (0 when none finished: check `finished`).
    Adds N x success_num_steps to the runner's score_steps (padding levels not counted)."""
    play = make_play(env_params, networks, config.success_num_steps, record=False, env=env)

    def estimate_success(runner: Runner, key: jax.Array, levels):
        n = level_count(levels)
        chunks, num_chunks = _chunked(levels, min(config.success_batch_size, n))

        def one_chunk(args):
            chunk_levels, chunk_key = args
            outcomes, _ = play(runner.params, chunk_key, chunk_levels)
            return (jnp.sum(outcomes.solved.astype(jnp.int32), axis=0),
                    jnp.sum(outcomes.done.astype(jnp.int32), axis=0))

        solved, finished = jax.lax.map(one_chunk, (chunks, jax.random.split(key, num_chunks)))
        solved, finished = solved.reshape(-1)[:n], finished.reshape(-1)[:n]
        success = jnp.where(finished > 0, solved / jnp.maximum(finished, 1), 0.0).astype(jnp.float32)
        runner = runner.replace(score_steps=runner.score_steps + n * config.success_num_steps)
        return runner, success, finished

    return estimate_success


def make_evaluate(env_params, networks: Networks, *, greedy: bool = False, batch_size: int = 1024, env=None):
    """Build `evaluate(params, key, levels[N], num_episodes) -> success f32[N]`: the fraction of
    `num_episodes` independent episodes per level (a fresh env each, played to its end) that were
    solved. `num_episodes` is static. The game is deterministic, so with `greedy` every episode of
    a level is the same; stochastic play samples actions."""
    play = make_play(env_params, networks, env_params.max_decisions, record=False, greedy=greedy, env=env)

    def evaluate(params, key, levels, num_episodes: int):
        n = level_count(levels)
        tiled = jax.tree.map(lambda x: jnp.repeat(x, num_episodes, axis=0), levels)
        chunks, num_chunks = _chunked(tiled, min(batch_size, n * num_episodes))

        def one_chunk(args):
            chunk_levels, chunk_key = args
            outcomes, _ = play(params, chunk_key, chunk_levels)
            first = episode_index(outcomes.done) == 0
            return jnp.any(jnp.logical_and(outcomes.solved, first), axis=0)

        solved = jax.lax.map(one_chunk, (chunks, jax.random.split(key, num_chunks)))
        solved = solved.reshape(-1)[: n * num_episodes].reshape(n, num_episodes)
        return jnp.mean(solved.astype(jnp.float32), axis=1)

    return evaluate
