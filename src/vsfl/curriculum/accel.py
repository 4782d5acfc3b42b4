"""ACCEL (Parker-Holder et al.), and V-ACCEL over a pool: PLR⊥ whose replayed levels evolve.

After each replay branch, with probability `edit_prob`, every replayed level (the parents are
exactly the levels that were just trained on, one child per env) gets `num_edits` edits from the
mutator; the children are rolled out with `train=False` and offered to the buffer through the
normal score test (`buffer.insert`). The new branch is PLR⊥'s: fresh levels from the source,
scored without gradients.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vsfl.curriculum import buffer as level_buffer
from vsfl.curriculum.common import cond_with_metrics
from vsfl.curriculum.config import ACCELConfig
from vsfl.curriculum.plr import make_plr
from vsfl.curriculum.scores import select_score
from vsfl.curriculum.types import Callbacks, Curriculum, LevelSource, Mutator


def make_accel(config: ACCELConfig, level_source: LevelSource, mutator: Mutator, name: str = "accel") -> Curriculum:
    """ACCEL over `level_source` with `mutator` (`(key, level, n_edits) -> level`)."""

    def edit_replayed(buffer, runner, key, parents, callbacks: Callbacks):
        decide_key, mutate_key, rollout_key = jax.random.split(key, 3)

        def edit(buffer, runner):
            keys = jax.random.split(mutate_key, callbacks.num_envs)
            children = jax.vmap(lambda k, level: mutator(k, level, config.num_edits))(keys, parents)
            runner, scores, _ = callbacks.rollout_and_score(runner, rollout_key, children, False)
            child_scores = select_score(scores, config.score_function)
            buffer, accepted = level_buffer.insert_batch(buffer, children, child_scores, config.temperature,
                                                         config.staleness_coef, config.duplicate_check)
            return buffer, runner, {"curriculum/edited": jnp.asarray(1.0, jnp.float32),
                                    "curriculum/children_mean_score": child_scores.mean(),
                                    "curriculum/children_inserted": accepted.sum().astype(jnp.int32)}

        def keep(buffer, runner):
            return buffer, runner, {"curriculum/edited": jnp.asarray(0.0, jnp.float32),
                                    "curriculum/children_inserted": jnp.asarray(0, jnp.int32)}

        return cond_with_metrics(jax.random.uniform(decide_key) < config.edit_prob, edit, keep, buffer, runner)

    return make_plr(config, level_source, name=name, after_replay=edit_replayed)
