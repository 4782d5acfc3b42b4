"""One episode of a checkpoint's policy on one level, played the way the zero-shot evaluation
plays it (`evaluate.make_first_episode_solved`: the training env, `vsfl.ppo.rollout.make_play`,
actions sampled from the policy or its argmax), keeping the action chosen at every decision.

    player = PolicyPlayer("runs/v-sfl")          # a run folder (latest checkpoint) or one checkpoint
    episode = player.play(level, lane=0, greedy=False, seed=3)
    episode.actions, episode.solved                # the first episode's actions, one per 0.4 s decision

`vsfl.game.replay.action_replay` turns the actions into frames on the pymunk reference. The
jitted play is compiled once per player and mode (greedy or not). A level outside the JAX
backend (several balls, dynamic blocks, joints, springs: 28 of the iphyre games) is played on
the pymunk reference instead, as the zero-shot evaluation plays it there
(`vsfl.experiments.pymunk_eval.PymunkEvaluator`, one episode; `Episode.backend` says which).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import numpy as np

from vsfl.errors import UserError
from vsfl.experiments.evaluate import lane_labels, lane_params
from vsfl.game.level import Level
from vsfl.game.level_arrays import UnsupportedLevel, stack


@dataclasses.dataclass(frozen=True)
class Episode:
    """actions: the Discrete(7) action of each decision of the first episode, up to the one
    that ended it; solved: whether the episode was solved (on `backend`); greedy, seed, lane:
    how it was played."""

    actions: list[int]
    solved: bool
    greedy: bool
    seed: int
    lane: int
    backend: str = "jax"
    """"jax" (the training env) or "pymunk" (a level the batched simulator cannot run)."""


class PolicyPlayer:
    """The policy of one checkpoint (`vsfl.ppo.checkpoint.locate`: a run folder, its checkpoints
    folder or one checkpoint); `lanes`: the label of each lane (seed) it holds; `iteration`."""

    def __init__(self, path: str | Path):
        from vsfl.ppo import checkpoint

        root, self.iteration = checkpoint.locate(path)
        self.folder = root / str(self.iteration)
        config, self.networks, params, run_info = checkpoint.load_policy(self.folder)
        self.params = lane_params(params, run_info)
        self.lanes = lane_labels(run_info, int(jax.tree.leaves(self.params)[0].shape[0]))
        self.env_params = config.env_params()
        self._plays: dict[bool, object] = {}

    def _play(self, greedy: bool):
        if greedy not in self._plays:
            from vsfl.ppo.rollout import make_play

            play = make_play(self.env_params, self.networks, self.env_params.max_decisions, record=True, greedy=greedy)
            self._plays[greedy] = jax.jit(play)
        return self._plays[greedy]

    def play(self, level: Level, lane: int = 0, greedy: bool = False, seed: int = 0) -> Episode:
        """The first episode of lane `lane`'s policy on `level` (PRNG key `seed`)."""
        if not 0 <= lane < len(self.lanes):
            raise UserError(f"lane {lane} does not exist: the checkpoint holds lanes 0..{len(self.lanes) - 1}")
        try:
            levels = stack([level])
        except UnsupportedLevel:
            return self._play_pymunk(level, lane, greedy, seed)
        params = jax.tree.map(lambda x: x[lane], self.params)
        trajectory, _ = self._play(greedy)(params, jax.random.PRNGKey(seed), levels)
        done = np.asarray(trajectory.done)[:, 0]
        end = int(np.argmax(done)) if done.any() else len(done) - 1
        actions = [int(a) for a in np.asarray(trajectory.actions)[: end + 1, 0]]
        solved = bool(np.asarray(trajectory.solved)[end, 0])
        return Episode(actions=actions, solved=solved, greedy=greedy, seed=seed, lane=lane)

    def _play_pymunk(self, level: Level, lane: int, greedy: bool, seed: int) -> Episode:
        """The first episode on the pymunk reference (`PymunkEvaluator.play`, one lane, one
        episode, key `seed`)."""
        from vsfl.experiments.pymunk_eval import PymunkEvaluator

        params = jax.tree.map(lambda x: x[lane:lane + 1], self.params)
        evaluator = PymunkEvaluator(self.networks, self.env_params, [level], episodes=1, greedy=greedy)
        solved, actions = evaluator.play(params, jax.random.PRNGKey(seed))
        played = [int(a) for a in actions[0, 0] if a >= 0]
        return Episode(actions=played, solved=bool(solved[0, 0, 0]), greedy=greedy, seed=seed, lane=lane,
                       backend="pymunk")
