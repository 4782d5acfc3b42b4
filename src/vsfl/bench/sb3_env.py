"""vsfl's own batched env as a stable-baselines3 `VecEnv`: the reference for `vsfl bench run`
runs SB3's PPO on exactly the environment vsfl trains on, so the comparison is of the training
stacks, not of two simulators.

Every env starts each episode on a fresh level of the DR generator (§5.1's random offsets of the
template), as vsfl's DR does; the physics, observation, reward, 15 s limit and auto-reset are
`vsfl.game.env`'s, stepped for all envs in one jitted call. SB3's conventions: `dones` is
terminated or truncated, a truncated step's info has `TimeLimit.truncated` and every finished
step's info its `terminal_observation` (SB3 bootstraps truncated episodes from it).

Needs the `baseline` extra (stable-baselines3, torch): pip install 'vsfl[baseline]'.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vsfl import constants as C
from vsfl.game import env as E
from vsfl.generators.random_offsets import make_random_generator


def make_batched_dr(num_envs: int, params: E.EnvParams | None = None):
    """(reset_all, step_all), both jitted: `reset_all(key) -> (obs [N, 122], state)` starts every
    env on a fresh DR level; `step_all(key, state, actions [N]) -> (obs, final_obs, state,
    reward, terminated, truncated)` steps every env and restarts those whose episode ended on a
    fresh DR level: `obs` is the next episode's first observation there, `final_obs` always the
    observation the step ended on."""
    params = params or E.EnvParams()
    generate = make_random_generator()
    reset = jax.vmap(E.reset_to_level, in_axes=(0, 0, None))

    @jax.jit
    def reset_all(key):
        levels = jax.vmap(generate)(jax.random.split(key, num_envs))
        return reset(jax.random.split(key, num_envs), levels, params)

    @jax.jit
    def step_all(key, state, actions):
        step_key, level_key = jax.random.split(key)
        obs, state, reward, terminated, truncated, _ = jax.vmap(E.step, in_axes=(0, 0, 0, None))(
            jax.random.split(step_key, num_envs), state, actions, params)
        done = terminated | truncated
        fresh_obs, fresh_state = reset(jax.random.split(level_key, num_envs),
                                       jax.vmap(generate)(jax.random.split(level_key, num_envs)), params)
        pick = lambda new, old: jnp.where(done.reshape(done.shape + (1,) * (new.ndim - 1)), new, old)
        return pick(fresh_obs, obs), obs, jax.tree.map(pick, fresh_state, state), reward, terminated, truncated

    return reset_all, step_all


def make_vec_env(num_envs: int, params: E.EnvParams | None = None, seed: int = 0):
    """An SB3 VecEnv of `num_envs` vsfl envs on fresh DR levels (the class is built here so that
    stable-baselines3 is imported only when a reference is measured)."""
    from gymnasium import spaces
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv

    reset_all, step_all = make_batched_dr(num_envs, params)

    class VsflDRVecEnv(VecEnv):
        """`num_envs` envs of `vsfl.game.env` on fresh DR levels (module docstring)."""

        render_mode = None

        def __init__(self):
            super().__init__(num_envs, spaces.Box(0.0, 1.0, (C.OBSERVATION_SIZE,), np.float32),
                             spaces.Discrete(C.NUM_ACTIONS))
            self._key = jax.random.PRNGKey(seed)
            self._state = None
            self._actions = None

        def _next_key(self):
            self._key, key = jax.random.split(self._key)
            return key

        def reset(self):
            obs, self._state = reset_all(self._next_key())
            return np.array(obs)

        def step_async(self, actions):
            self._actions = jnp.asarray(np.asarray(actions).reshape(num_envs), jnp.int32)

        def step_wait(self):
            obs, final_obs, self._state, reward, terminated, truncated = step_all(self._next_key(), self._state,
                                                                                 self._actions)
            # np.array: SB3 writes into the arrays it is given (jax's host views are read-only)
            obs, final_obs = np.array(obs), np.asarray(final_obs)
            terminated, truncated = np.asarray(terminated), np.asarray(truncated)
            dones = terminated | truncated
            infos = [{} for _ in range(num_envs)]
            for i in np.flatnonzero(dones):
                infos[i]["terminal_observation"] = final_obs[i]
                infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
            return obs, np.array(reward, np.float32), dones, infos

        def close(self):
            pass

        def get_attr(self, attr_name, indices=None):
            return [getattr(self, attr_name)] * len(self._get_indices(indices))

        def set_attr(self, attr_name, value, indices=None):
            setattr(self, attr_name, value)

        def env_method(self, method_name, *args, indices=None, **kwargs):
            raise NotImplementedError(f"{type(self).__name__} has no per-env {method_name!r}")

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False] * len(self._get_indices(indices))

    return VsflDRVecEnv()


__all__ = ["make_batched_dr", "make_vec_env"]
