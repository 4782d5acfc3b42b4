"""The I-PHYRE-style game as a functional environment (gymnax / JaxUED style).

Observation: (122,) float32 -- 12 object rows x 9 features [x1, y1, x2, y2, r, eli, dynamic,
joint, spring] (columns 0-4 / 600, all clipped to [0, 1]; blocks in config order, the ball after
them, removed blocks zero), then the 7 click positions / 600. Identical to I-PHYRE's on-the-fly
wrapper for the same state.

Action: Discrete(7). 0 does nothing; k in 1..6 clicks the centre of the k-th eliminable block
(config order) with I-PHYRE's rule (`rules.clicked_block`); slots past the last eliminable block
click (0, 0), a no-op.

Timing convention (thesis Table C.1): physics runs at `fps` = 60; an *env step* is `frame_skip`
= 6 frames (0.1 s, I-PHYRE's decision rate); one call of `step` is one *policy decision* lasting
`action_repeat` = 4 env steps (0.4 s), the click applied once, before its first frame. The
episode ends on the first frame where the ball centre is below y = 600 (`terminated`), or when
`time_limit_s` = 15 s of frames have run (`truncated`, never both). 15 s is 37.5 decisions: the
38th runs only the frames left.

Reward: I-PHYRE 0.2.3's, per env step started -1 x (frame_skip / fps) (= -0.1), -10 for a click
that removed a block, +1000 on success, all times `reward_scale` = 0.001.

Functions act on one environment; batch them with `jax.vmap` (params unbatched).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from vsfl import constants as C
from vsfl.game import rules
from vsfl.game.level_arrays import LevelArrays
from vsfl.physics import jax_sim


@struct.dataclass
class EnvParams:
    """Environment settings. All but `reward_scale` fix loop counts and are static."""

    frame_skip: int = struct.field(pytree_node=False, default=C.FRAME_SKIP)
    action_repeat: int = struct.field(pytree_node=False, default=C.ACTION_REPEAT)
    fps: int = struct.field(pytree_node=False, default=C.PHYSICS_FPS)
    time_limit_s: float = struct.field(pytree_node=False, default=C.TIME_LIMIT_S)
    reward_scale: float = C.REWARD_SCALE
    solver_iterations: int = struct.field(pytree_node=False, default=C.SOLVER_ITERATIONS)
    substeps: int = struct.field(pytree_node=False, default=1)
    contact_slots: int = struct.field(pytree_node=False, default=2)
    kernel: str = struct.field(pytree_node=False, default="auto")
    """Physics implementation, "auto", "xla" or "native" (`vsfl.physics.jax_sim`)."""

    @property
    def frames_per_decision(self) -> int:
        return self.frame_skip * self.action_repeat

    @property
    def max_frames(self) -> int:
        return int(round(self.time_limit_s * self.fps))

    @property
    def max_decisions(self) -> int:
        return -(-self.max_frames // self.frames_per_decision)

    def physics(self) -> jax_sim.PhysicsParams:
        return jax_sim.PhysicsParams(
            dt=1.0 / self.fps,
            solver_iterations=self.solver_iterations,
            substeps=self.substeps,
            contact_slots=self.contact_slots,
            kernel=self.kernel,
        )


@struct.dataclass
class EnvState:
    """physics: the ball and contact state; level: the episode's level; frame: physics frames
    run so far; eliminations: blocks removed so far; decisions: `step` calls so far."""

    physics: jax_sim.PhysicsState
    level: LevelArrays
    frame: jnp.ndarray
    eliminations: jnp.ndarray
    decisions: jnp.ndarray


def scene_of(level: LevelArrays) -> jax_sim.Scene:
    return jax_sim.Scene(block_a=level.block_a, block_b=level.block_b, ball_radius=level.ball[2])


def observe(state: EnvState) -> jnp.ndarray:
    """The (122,) observation of `state`."""
    return rules.observation(state.level, state.physics.block_active, state.physics.position)


RESET_IGNORES_KEY = True
"""`reset_to_level` is a function of the level alone (the key is unused): callers such as
`vsfl.ppo.rollout.make_play` may compute a level's reset once and reuse it."""


def max_truncations(params: EnvParams, num_steps: int) -> int:
    """The most episodes one env can truncate in `num_steps` decisions from a reset: a truncated
    episode lasts exactly `params.max_decisions` decisions (only success ends one sooner)."""
    return num_steps // params.max_decisions


def initial_state(level: LevelArrays) -> EnvState:
    """The state an episode on `level` starts in (no observation: `reset_to_level` adds it)."""
    physics = jax_sim.initial_state(level.ball[:2], level.block_exists)
    zero = jnp.zeros((), jnp.int32)
    return EnvState(physics=physics, level=level, frame=zero, eliminations=zero, decisions=zero)


def reset_to_level(key: jax.Array, level: LevelArrays, params: EnvParams) -> tuple[jnp.ndarray, EnvState]:
    """Start an episode on `level`. The key is unused (the game is deterministic) but kept for
    the gymnax signature."""
    del key, params
    state = initial_state(level)
    return observe(state), state


def decide(state: EnvState, action: jnp.ndarray, params: EnvParams):
    """The state transition of one policy decision, without observation or reward: apply the
    click of `action`, then run up to `frame_skip * action_repeat` frames, stopping at success
    or at the time limit. Returns (new state, terminated, truncated, frames_run, eliminated
    int32 0/1). `step` is this plus the reward and the observation; the random policy of the
    grounding metric calls it directly (`vsfl.grounding.random_policy`)."""
    physics_params = params.physics()
    scene = scene_of(state.level)
    was_running = ~rules.solved(state.physics.position) & (state.frame < params.max_frames)
    point = rules.action_points(state.level)[action]
    removed = rules.clicked_block(state.level, state.physics.block_active, point)
    removed = jnp.where(was_running, removed, -1)
    physics = jax_sim.eliminate(state.physics, removed)
    budget = jnp.where(was_running, jnp.minimum(params.frames_per_decision, params.max_frames - state.frame), 0)
    physics, frames_run = jax_sim.run_frames(
        physics, scene, physics_params, params.frames_per_decision, frame_budget=budget, floor_y=C.WORLD_SIZE
    )
    frame_count = state.frame + frames_run
    is_solved = rules.solved(physics.position)
    terminated = was_running & is_solved
    truncated = was_running & ~is_solved & (frame_count >= params.max_frames)
    eliminated = (removed >= 0).astype(jnp.int32)
    new_state = EnvState(
        physics=physics,
        level=state.level,
        frame=frame_count,
        eliminations=state.eliminations + eliminated,
        decisions=state.decisions + was_running.astype(jnp.int32),
    )
    return new_state, terminated, truncated, frames_run, eliminated


def step(
    key: jax.Array, state: EnvState, action: jnp.ndarray, params: EnvParams
) -> tuple[jnp.ndarray, EnvState, jnp.ndarray, jnp.ndarray, jnp.ndarray, dict[str, Any]]:
    """One policy decision: apply the click of `action`, then run up to
    `frame_skip * action_repeat` frames, stopping at success or at the time limit.

    Returns (obs, state, reward, terminated, truncated, info) with info
    {"solved": bool, "time_s": float32 simulated time at the end, "eliminations": int32 blocks
    removed by this step's click (0 or 1)}. Stepping a finished episode changes nothing and
    gives reward 0.
    """
    del key
    new_state, terminated, truncated, frames_run, eliminated = decide(state, action, params)
    env_steps = -(-frames_run // params.frame_skip)  # env steps started
    raw_reward = (
        C.STEP_PENALTY_PER_SECOND * (params.frame_skip / params.fps) * env_steps
        + C.ELIMINATION_REWARD * eliminated
        + C.SUCCESS_REWARD * terminated
    )
    reward = (raw_reward * params.reward_scale).astype(jnp.float32)
    info = {
        "solved": rules.solved(new_state.physics.position),
        "time_s": new_state.frame.astype(jnp.float32) / params.fps,
        "eliminations": eliminated,
    }
    return observe(new_state), new_state, reward, terminated, truncated, info


def auto_reset_step(
    key: jax.Array, state: EnvState, action: jnp.ndarray, params: EnvParams, reset_level: LevelArrays
) -> tuple[jnp.ndarray, EnvState, jnp.ndarray, jnp.ndarray, jnp.ndarray, dict[str, Any]]:
    """`step`, then, if the episode ended, start a fresh one on `reset_level`: the returned
    obs and state are the new episode's, reward/terminated/truncated/info the finished step's."""
    key_step, key_reset = jax.random.split(key)
    obs, new_state, reward, terminated, truncated, info = step(key_step, state, action, params)
    reset_obs, reset_state = reset_to_level(key_reset, reset_level, params)
    done = terminated | truncated
    new_state = jax.tree.map(lambda r, s: jnp.where(done, r, s), reset_state, new_state)
    obs = jnp.where(done, reset_obs, obs)
    return obs, new_state, reward, terminated, truncated, info
