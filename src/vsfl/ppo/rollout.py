"""Playing the current policy in a batch of environments, under jit.

`make_play` builds `play(params, key, levels, resample=None)`: env b starts on `levels[b]` and
runs `num_steps` policy steps; an episode that ends (solved: terminated; 15 s: truncated) is
replaced by a fresh one on the same level, or on `resample(key)` when a level source is given.
The auto-reset is done here (with the env's `step` and `reset_to_level`) rather than by
`auto_reset_step`, because a truncated step must keep its final observation's value for the
bootstrap (`gae.py`).

The env is any object with the functions of `vsfl.game.env`: `reset_to_level(key, level,
params) -> (obs, state)` and `step(key, state, action, params) -> (obs, state, reward,
terminated, truncated, info with "solved")`, observations of `vsfl.constants.OBSERVATION_SIZE`
floats and `NUM_ACTIONS` discrete actions (the sizes the networks are built for); the default
is that module. PPO never reads a level's fields: a batch of levels is any pytree with a
leading env axis (`batch_size`). Two optional declarations of an env make a recorded play cheaper (that
module makes both):

- `RESET_IGNORES_KEY = True`: a reset depends on the level alone; without a level source the
  resets are computed once, before the steps, instead of at every step where an episode ends;
- `max_truncations(env_params, num_steps) -> int`: a bound on the episodes one env can truncate
  in `num_steps` decisions from a reset; the final observations of truncated episodes are then
  kept in that many slots per env and valued in one critic call after the steps, instead of a
  critic call at every step where some env truncates.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from vsfl.ppo.losses import action_log_probs
from vsfl.ppo.networks import Networks

LevelSource = Callable[[jax.Array], Any]
"""A jittable `key -> LevelArrays` (one level)."""


def batch_size(levels) -> int:
    """The number of levels in a batch: the leading axis of its leaves (PPO never reads a
    level's fields; a level is whatever pytree the env's `reset_to_level` takes)."""
    return jax.tree.leaves(levels)[0].shape[0]


def default_env():
    """The functional env of `vsfl.game.env`."""
    from vsfl.game import env

    return env


@struct.dataclass
class Trajectory:
    """A rollout, time-major: every leaf is [T, N] (obs [T, N, 122]).

    values: V(obs_t). truncation_values: V(final observation) where the step was truncated
    (undefined elsewhere). episode_returns / episode_lengths: the undiscounted (scaled) return
    and the length in steps of the episode that ended at this step (0 where none ended).
    """

    obs: jnp.ndarray
    actions: jnp.ndarray
    log_probs: jnp.ndarray
    values: jnp.ndarray
    rewards: jnp.ndarray
    terminated: jnp.ndarray
    truncated: jnp.ndarray
    truncation_values: jnp.ndarray
    solved: jnp.ndarray
    episode_returns: jnp.ndarray
    episode_lengths: jnp.ndarray

    @property
    def done(self) -> jnp.ndarray:
        return jnp.logical_or(self.terminated, self.truncated)


@struct.dataclass
class Outcomes:
    """What a scoring play keeps per step, [T, N]: how the step ended its episode, if it did."""

    terminated: jnp.ndarray
    truncated: jnp.ndarray
    solved: jnp.ndarray

    @property
    def done(self) -> jnp.ndarray:
        return jnp.logical_or(self.terminated, self.truncated)


def _select(mask: jnp.ndarray, new, old):
    """Per-env choice between two batched pytrees (mask [N])."""
    def pick(a, b):
        return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b)

    return jax.tree.map(pick, new, old)


def make_play(env_params, networks: Networks, num_steps: int, *, record: bool = True, greedy: bool = False,
              env=None):
    """Build `play(params, key, levels, resample=None)`.

    levels: a LevelArrays batch [N]; resample: None or a `LevelSource`. Returns
    (Trajectory, last_value f32[N]) when `record`, else (Outcomes, None). Actions are sampled
    from the policy, or its argmax when `greedy`. Pure and jittable (num_steps, record and greedy
    are static).
    """
    env = env or default_env()
    bound = getattr(env, "max_truncations", None)
    final_slots = int(bound(env_params, num_steps)) if record and bound is not None else None
    batched_step = jax.vmap(env.step, in_axes=(0, 0, 0, None))
    batched_reset = jax.vmap(env.reset_to_level, in_axes=(0, 0, None))

    def play(params, key, levels, resample: LevelSource | None = None):
        num_envs = batch_size(levels)
        reset_key, key = jax.random.split(key)
        obs, state = batched_reset(jax.random.split(reset_key, num_envs), levels, env_params)
        zeros = jnp.zeros((num_envs,), jnp.float32)
        # Every env restarts on its own level: with a key-independent reset, the restart is the
        # first reset itself (the level leaves are the same arrays, so selecting them is free).
        fixed_reset = (obs, state) if resample is None and getattr(env, "RESET_IGNORES_KEY", False) else None
        env_ids = jnp.arange(num_envs)
        if final_slots is not None:
            # Final observations of truncated episodes: slot k of env n holds its k-th, taken at
            # step final_step[k, n] (num_steps while unused).
            finals = (jnp.zeros((final_slots, num_envs) + obs.shape[1:], obs.dtype),
                      jnp.full((final_slots, num_envs), num_steps, jnp.int32), jnp.zeros((num_envs,), jnp.int32))
        else:
            finals = ()

        def one_step(carry, step_key_and_index):
            obs, state, episode_return, episode_length, finals = carry
            step_key, step_index = step_key_and_index
            if resample is None and hasattr(state, "level"):
                # Without a level source every env stays on its level: taking the level from
                # `levels` (loop-invariant) instead of the carry lets XLA compute what depends
                # on the level alone (action points, block rows) once, outside the loop.
                state = state.replace(level=levels)
            act_key, env_key, reset_key, level_key = jax.random.split(step_key, 4)
            # ACT
            logits = networks.inference_logits(params, obs)
            if greedy:
                action = jnp.argmax(logits, axis=-1).astype(jnp.int32)
            else:
                action = jax.random.categorical(act_key, logits).astype(jnp.int32)
            # SIMULATE
            next_obs, next_state, reward, terminated, truncated, info = batched_step(
                jax.random.split(env_key, num_envs), state, action, env_params)
            done = jnp.logical_or(terminated, truncated)
            episode_return = episode_return + reward
            episode_length = episode_length + 1.0

            # The value of a truncated episode's last observation, which the reset replaces: with
            # truncation slots, the observation is kept and valued after the scan; otherwise the
            # critic runs on the steps where some env truncated (envs start in step: few steps).
            if record and final_slots is None:
                truncation_value = jax.lax.cond(jnp.any(truncated), lambda: networks.inference_value(params, next_obs),
                                                lambda: jnp.zeros_like(reward))
            elif record:
                truncation_value = None  # valued after the scan
                if final_slots > 0:
                    final_obs, final_step, count = finals
                    slot = jnp.minimum(count, final_slots - 1)
                    keep = truncated & (count < final_slots)
                    final_obs = final_obs.at[slot, env_ids].set(
                        jnp.where(keep[:, None], next_obs, final_obs[slot, env_ids]))
                    final_step = final_step.at[slot, env_ids].set(jnp.where(keep, step_index, final_step[slot, env_ids]))
                    finals = (final_obs, final_step, count + keep.astype(jnp.int32))

            # AUTO-RESET the envs whose episode ended (only computed on steps where one did).
            def reset_done():
                if fixed_reset is not None:
                    return _select(done, fixed_reset, (next_obs, next_state))
                if resample is None:
                    reset_levels = levels
                else:
                    reset_levels = jax.vmap(resample)(jax.random.split(level_key, num_envs))
                fresh_obs, fresh_state = batched_reset(jax.random.split(reset_key, num_envs), reset_levels,
                                                       env_params)
                if resample is None and hasattr(fresh_state, "level"):
                    # Same level as before (an env keeps its level through `step`): reuse the old
                    # leaves, so the per-env select below leaves the level alone (XLA folds
                    # select(p, a, a) to a; measured 1.4-1.6x on the env's auto-reset loop).
                    fresh_state = fresh_state.replace(level=next_state.level)
                return _select(done, (fresh_obs, fresh_state), (next_obs, next_state))

            next_obs, next_state = jax.lax.cond(jnp.any(done), reset_done, lambda: (next_obs, next_state))
            solved = jnp.logical_and(done, info["solved"])
            carry = (next_obs, next_state, jnp.where(done, 0.0, episode_return),
                     jnp.where(done, 0.0, episode_length), finals)
            if not record:
                return carry, Outcomes(terminated=terminated, truncated=truncated, solved=solved)
            # values: filled in after the scan (below).
            step = Trajectory(obs=obs, actions=action, log_probs=action_log_probs(logits, action),
                              values=None, rewards=reward, terminated=terminated,
                              truncated=truncated, truncation_values=truncation_value, solved=solved,
                              episode_returns=jnp.where(done, episode_return, 0.0),
                              episode_lengths=jnp.where(done, episode_length, 0.0))
            return carry, step

        carry = (obs, state, zeros, zeros, finals)
        xs = (jax.random.split(key, num_steps), jnp.arange(num_steps, dtype=jnp.int32))
        (last_obs, _, _, _, finals), steps = jax.lax.scan(one_step, carry, xs)
        if not record:
            return steps, None
        if final_slots is not None:
            truncation_values = jnp.zeros(steps.rewards.shape, jnp.float32)
            if final_slots > 0:
                final_obs, final_step, _ = finals
                final_values = networks.inference_value(params, final_obs.reshape((-1,) + final_obs.shape[2:]))
                truncation_values = truncation_values.at[final_step, env_ids[None, :]].set(
                    final_values.reshape(final_step.shape), mode="drop")
            steps = steps.replace(truncation_values=truncation_values)
        # The critic of every visited observation in one batch of T*N, as with the last one: the
        # same values as evaluating it step by step, with large products instead of T small ones.
        values = networks.inference_value(params, steps.obs.reshape((-1,) + steps.obs.shape[2:]))
        return steps.replace(values=values.reshape(steps.rewards.shape)), networks.inference_value(params, last_obs)

    return play
