"""Zero-shot evaluation on the pymunk reference, for the levels the batched simulator refuses
(several balls, dynamic blocks, joints, springs: 28 of I-PHYRE's 40 games).

The protocol is `vsfl.experiments.evaluate`'s: every (lane, level, episode) triple is a fresh
`PymunkEnv` on the level (the same 122-float observation, the same 7 actions, timing and
episode end as the training env), played by the lane's policy to the end of its first episode
(at most `EnvParams.max_decisions` decisions); a level's success rate is the share of its
episodes solved. The envs run on the host, one after another; the policy is applied once per
decision to every env at once (one jitted `inference_logits` over [lanes, envs, 122], one
compiled shape: envs that have finished keep their last observation and their actions are
ignored). Actions are drawn from the logits with `jax.random.categorical` under
``fold_in(key, decision)``, or taken as the argmax (`greedy`: one episode per level).

    evaluator = PymunkEvaluator(networks, env_params, levels, episodes=20)
    rates = evaluator(params, key)                # f32 [lanes, levels]; params with a lane axis
    solved, actions = evaluator.play(params, key)  # per episode, and the actions each env played

Reproducible for the same key and levels (the physics is deterministic). Slow next to the
batched simulator (pymunk steps one env at a time on one core): this is why the suites that
need it are evaluated only when named (docs/experiments.md, "The iphyre suite").
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from vsfl.errors import UserError
from vsfl.game.level import Level
from vsfl.game.pymunk_env import PymunkEnv
from vsfl.ppo.networks import Networks


def make_env(level: Level, env_params) -> PymunkEnv:
    """A `PymunkEnv` on `level` with the training env's timing (`EnvParams`)."""
    return PymunkEnv(level, frame_skip=env_params.frame_skip, action_repeat=env_params.action_repeat,
                     fps=env_params.fps, time_limit_s=env_params.time_limit_s,
                     reward_scale=float(env_params.reward_scale))


class PymunkEvaluator:
    """Success rates of `levels` on the pymunk reference for every lane of a policy (see the
    module docstring). `progress(n)`, when given, is told of n more env decisions done: the
    decisions the envs played, and an episode that ends early counts its unplayed decisions
    as done when it ends, so that one `play` reports `total_steps(lanes)` in all."""

    def __init__(self, networks: Networks, env_params, levels: Sequence[Level], *, episodes: int = 20,
                 greedy: bool = False, progress: Callable[[int], None] | None = None):
        if episodes < 1:
            raise UserError(f"--episodes must be at least 1, got {episodes}")
        if not levels:
            raise UserError("nothing to evaluate on pymunk: no level")
        self.levels = [level.check() for level in levels]
        self.env_params = env_params
        self.greedy = greedy
        self.episodes = 1 if greedy else episodes
        self.decisions = int(env_params.max_decisions)
        self.progress = progress
        self._logits = jax.jit(jax.vmap(networks.inference_logits))

    @property
    def num_pairs(self) -> int:
        """(level, episode) pairs per lane."""
        return len(self.levels) * self.episodes

    def total_steps(self, lanes: int) -> int:
        """Env decisions one `play` of a policy with `lanes` lanes reports to `progress`."""
        return lanes * self.num_pairs * self.decisions

    def play(self, params, key) -> tuple[np.ndarray, np.ndarray]:
        """(solved bool [lanes, levels, episodes], actions int32 [lanes, levels x episodes,
        decisions]: the action each env was given at each decision, -1 after its episode ended)."""
        params = jax.device_get(params)
        lanes = int(jax.tree.leaves(params)[0].shape[0])
        pairs = [level for level in self.levels for _ in range(self.episodes)]
        envs = [[make_env(level, self.env_params) for level in pairs] for _ in range(lanes)]
        obs = np.stack([np.stack([env.reset()[0] for env in row]) for row in envs])  # [lanes, pairs, 122]
        active = np.ones((lanes, len(pairs)), bool)
        solved = np.zeros((lanes, len(pairs)), bool)
        actions = np.full((lanes, len(pairs), self.decisions), -1, np.int32)
        for decision in range(self.decisions):
            if not active.any():
                break
            logits = self._logits(params, jnp.asarray(obs))
            if self.greedy:
                chosen = np.asarray(jnp.argmax(logits, axis=-1))
            else:
                chosen = np.asarray(jax.random.categorical(jax.random.fold_in(key, decision), logits))
            done = 0
            for lane, pair in zip(*np.nonzero(active)):
                action = int(chosen[lane, pair])
                actions[lane, pair, decision] = action
                observation, _, terminated, truncated, _ = envs[lane][pair].step(action)
                obs[lane, pair] = observation
                done += 1
                if terminated or truncated:
                    active[lane, pair] = False
                    solved[lane, pair] = terminated
                    done += self.decisions - decision - 1  # the decisions it will not play
            if self.progress is not None:
                self.progress(done)
        return solved.reshape(lanes, len(self.levels), self.episodes), actions

    def __call__(self, params, key) -> np.ndarray:
        """Success rate per lane and level: f32 [lanes, levels]."""
        solved, _ = self.play(params, key)
        return solved.mean(axis=2).astype(np.float32)


def replay(level: Level, env_params, actions: Sequence[int]) -> bool:
    """Whether `actions` (one per decision, -1 or a missing tail: the episode had ended) solve
    `level` on a fresh `PymunkEnv`: the check that `PymunkEvaluator.play`'s outcomes are its
    actions' outcomes."""
    env = make_env(level, env_params)
    env.reset()
    for action in actions:
        if action < 0:
            break
        _, _, terminated, truncated, _ = env.step(int(action))
        if terminated or truncated:
            return bool(terminated)
    return False
