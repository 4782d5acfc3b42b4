"""When a random-policy episode is decided before its time limit.

The scene is one ball against static blocks; the policy's clicks can only remove blocks. An
episode is *decided* once its outcome can no longer change:

* **solved** -- the ball centre is below y = 600 (the env terminates); or **falling out**: the
  ball is *clear of all blocks* (`clear_of_blocks`: below every present block while moving
  down, or beyond every block to the left or right while moving away, so no block can touch it
  again) and the free-flight formula puts its centre below y = 600 (+ 1 px) at least
  `FALL_MARGIN_FRAMES` frames before the time limit (`falls_out_in_time`).
* **falling too late** -- clear of all blocks, but still above y = 600 (- 1 px)
  `FALL_MARGIN_FRAMES` frames after the limit (`falls_out_too_late`): a failure.
* **settled** -- the ball is *at rest* and *no eliminable block is in reach* (`settled`):
  every remaining frame repeats the same state, and the episode will fail.
* **coasting** -- the ball rolls without slipping on the flat top of one fixed horizontal
  block and cannot reach anything else, nor the block's ends, before the time limit
  (`coasts_to_the_limit`): a failure.
* **time limit** -- 15 s of frames have run (the env truncates): a failure.

*At rest* (`RestProbe`, checked at decision ends, 24 frames apart): the ball's position,
velocity, angular velocity and bias velocity, and the set of present blocks, are bit-for-bit
equal at the ends of `REST_DECISIONS` + 1 consecutive decisions (0.8 s). Bit equality rather
than a tolerance: a ball slowly leaving an unstable balance changes its velocity bits every
frame, so it is not at rest however slowly it moves. The one thing that drifts in a resting
contact is the friction impulse cached for warm starting, at the 1e-12 level, below what moves
a float32 velocity; it is left out of the comparison.

*In reach* (`blocks_in_reach`): a present, eliminable block within contact distance (ball
radius + block radius) plus `CONTACT_MARGIN_PX` of the ball centre. A block out of reach of a
resting ball takes no part in any solver step, so removing it leaves the ball resting; a block
in reach could be clicked away and release the ball.

These rules are checked, not proved: `tests/test_grounding_rollouts.py` compares the outcomes
of early-stopped episodes with full 15 s rollouts of the same action sequences (and
docs/grounding.md reports a larger check).

All functions act on one lane (no batch axis).
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from vsfl import constants as C
from vsfl.game.level_arrays import LevelArrays
from vsfl.physics import jax_sim

REST_DECISIONS = 2
"""Consecutive decision intervals (24 frames, 0.4 s each) over which a resting ball must not change."""

CONTACT_MARGIN_PX = 1.0
"""Distance (pixels) beyond contact at which a block still counts as in reach."""

FALL_MARGIN_FRAMES = 2
"""A clear fall counts as solved only if it crosses y = 600 this many frames before the limit."""


@struct.dataclass
class RestProbe:
    """What `update` compares between decision ends.

    position, velocity, bias_velocity: (2,); angular_velocity: (); block_active: (N,) bool;
    still: () int32, consecutive decision intervals over which they did not change.
    """

    position: jnp.ndarray
    velocity: jnp.ndarray
    angular_velocity: jnp.ndarray
    bias_velocity: jnp.ndarray
    block_active: jnp.ndarray
    still: jnp.ndarray

    @property
    def at_rest(self) -> jnp.ndarray:
        return self.still >= REST_DECISIONS


def probe_of(physics: jax_sim.PhysicsState) -> RestProbe:
    """A fresh probe of `physics` (still = 0)."""
    return RestProbe(
        position=physics.position,
        velocity=physics.velocity,
        angular_velocity=physics.angular_velocity,
        bias_velocity=physics.bias_velocity,
        block_active=physics.block_active,
        still=jnp.zeros((), jnp.int32),
    )


def update(probe: RestProbe, physics: jax_sim.PhysicsState) -> RestProbe:
    """The probe after one more decision that ended in `physics`."""
    same = (
        jnp.all(physics.position == probe.position)
        & jnp.all(physics.velocity == probe.velocity)
        & (physics.angular_velocity == probe.angular_velocity)
        & jnp.all(physics.bias_velocity == probe.bias_velocity)
        & jnp.all(physics.block_active == probe.block_active)
    )
    return probe_of(physics).replace(still=jnp.where(same, probe.still + 1, 0))


def blocks_in_reach(level: LevelArrays, physics: jax_sim.PhysicsState) -> jnp.ndarray:
    """(N,) bool: present, eliminable blocks within contact distance + `CONTACT_MARGIN_PX` of the ball."""
    a, b = level.block_a, level.block_b
    d = b - a
    length_sq = jnp.sum(d * d, axis=-1)
    rel = physics.position[None, :] - a
    t = jnp.clip(jnp.sum(rel * d, axis=-1) / jnp.where(length_sq > 0, length_sq, 1.0), 0.0, 1.0)
    gap = a + d * t[:, None] - physics.position[None, :]
    dist = jnp.sqrt(jnp.sum(gap * gap, axis=-1))
    reach = level.ball[2] + C.BLOCK_RADIUS + CONTACT_MARGIN_PX
    return physics.block_active & level.eliminable & (dist < reach)


def settled(probe: RestProbe, level: LevelArrays, physics: jax_sim.PhysicsState) -> jnp.ndarray:
    """() bool: at rest with no eliminable block in reach: the episode can no longer succeed."""
    return probe.at_rest & ~jnp.any(blocks_in_reach(level, physics))


def clear_of_blocks(level: LevelArrays, physics: jax_sim.PhysicsState, params: jax_sim.PhysicsParams) -> jnp.ndarray:
    """() bool: the ball can never touch a block again, whatever is clicked.

    True when the ball is in free flight (zero bias velocity) and below every present block
    (its top farther down than each block's lowest point + block radius + `CONTACT_MARGIN_PX`)
    while moving down or not at all, or likewise beyond every block to the left or right while
    moving away (with no horizontal gravity). Then y only grows (gravity points down), x moves
    monotonically, and the distance to every block only grows.
    """
    present = physics.block_active
    pad = C.BLOCK_RADIUS + CONTACT_MARGIN_PX + level.ball[2]
    x, y = physics.position[0], physics.position[1]
    vx, vy = physics.velocity[0], physics.velocity[1]
    lowest = jnp.max(jnp.where(present, jnp.maximum(level.block_a[:, 1], level.block_b[:, 1]), -jnp.inf))
    rightmost = jnp.max(jnp.where(present, jnp.maximum(level.block_a[:, 0], level.block_b[:, 0]), -jnp.inf))
    leftmost = jnp.min(jnp.where(present, jnp.minimum(level.block_a[:, 0], level.block_b[:, 0]), jnp.inf))
    below = (y - pad > lowest) & (vy >= 0)
    right = (x - pad > rightmost) & (vx >= 0)
    left = (x + pad < leftmost) & (vx <= 0)
    sideways = (right | left) & (jnp.asarray(params.gravity_x) == 0)
    free = jnp.all(physics.bias_velocity == 0) & (jnp.asarray(params.gravity_y) >= 0)
    return free & (below | sideways)


def _free_flight_y(physics: jax_sim.PhysicsState, frames: jnp.ndarray, params: jax_sim.PhysicsParams) -> jnp.ndarray:
    """The ball centre's y after `frames` frames of free flight. The simulator moves the ball by
    the previous frame's velocity, then adds gravity: ``y_n = y_0 + dt (n v_0 + g dt n (n-1)/2)``."""
    n = jnp.maximum(frames, 0).astype(jnp.float32)
    dt = jnp.float32(params.dt)
    return physics.position[1] + dt * (n * physics.velocity[1] + params.gravity_y * dt * n * (n - 1.0) / 2.0)


def falls_out_in_time(
    physics: jax_sim.PhysicsState, frames_left: jnp.ndarray, params: jax_sim.PhysicsParams
) -> jnp.ndarray:
    """() bool: in free flight, the ball centre is below y = 600 + 1 px after
    ``frames_left - FALL_MARGIN_FRAMES`` more frames (float32 rounding of the simulator is far
    inside these margins)."""
    frames = frames_left - FALL_MARGIN_FRAMES
    return (frames > 0) & (_free_flight_y(physics, frames, params) > C.WORLD_SIZE + 1.0)


def falls_out_too_late(
    physics: jax_sim.PhysicsState, frames_left: jnp.ndarray, params: jax_sim.PhysicsParams
) -> jnp.ndarray:
    """() bool: in free flight, the ball centre is still above y = 600 - 1 px
    `FALL_MARGIN_FRAMES` frames after the time limit (y only grows, so it never gets below
    y = 600 in time)."""
    return _free_flight_y(physics, frames_left + FALL_MARGIN_FRAMES, params) < C.WORLD_SIZE - 1.0


def _point_segment_distance(px, py, ax, ay, bx, by):
    """Distance from point(s) p to segment(s) ab (broadcasting)."""
    dx, dy = bx - ax, by - ay
    length_sq = dx * dx + dy * dy
    t = jnp.clip(((px - ax) * dx + (py - ay) * dy) / jnp.where(length_sq > 0, length_sq, 1.0), 0.0, 1.0)
    gx, gy = ax + dx * t - px, ay + dy * t - py
    return jnp.sqrt(gx * gx + gy * gy)


COAST_SPEED_SLACK = 0.01
"""Relative slack on a coasting ball's speed (it can only slow down; this covers rounding)."""
COAST_TRAVEL_MARGIN_PX = 2.0


def coasts_to_the_limit(
    probe_before: RestProbe,
    level: LevelArrays,
    physics: jax_sim.PhysicsState,
    frames_left: jnp.ndarray,
    params: jax_sim.PhysicsParams,
) -> jnp.ndarray:
    """() bool: the ball rolls on the flat top of one fixed (not eliminable) horizontal block
    and cannot reach anything else before the time limit, so the episode fails.

    Conditions: the support is the only block within reach; the ball rolls without slipping
    (``|v_x - R w|`` and ``|v_y|`` below 1e-3 px/s, so friction does no work) at the speed it
    had at the previous decision end (``probe_before``, within 1e-3 px/s: no collision or slip
    in between); and the segment it can sweep in the time left -- its centre moving up to
    ``(1 + COAST_SPEED_SLACK) |v_x| t + COAST_TRAVEL_MARGIN_PX`` either way -- stays above the
    support's flat part and out of reach of every other present block. On a flat fixed support
    nothing can then change its motion, and no click can (no eliminable block in reach)."""
    a, b = level.block_a, level.block_b
    x, y = physics.position[0], physics.position[1]
    vx, vy = physics.velocity[0], physics.velocity[1]
    radius = level.ball[2]
    reach = radius + C.BLOCK_RADIUS + CONTACT_MARGIN_PX
    present = physics.block_active
    dist = _point_segment_distance(x, y, a[:, 0], a[:, 1], b[:, 0], b[:, 1])
    near = present & (dist < reach)
    flat_top = (a[:, 1] == b[:, 1]) & (y < a[:, 1]) & ~level.eliminable
    support_mask = near & flat_top
    has_support = (jnp.sum(near.astype(jnp.int32)) == 1) & jnp.any(support_mask)
    support = jnp.argmax(support_mask)

    rolling = (jnp.abs(vx - radius * physics.angular_velocity) < 1e-3) & (jnp.abs(vy) < 1e-3)
    steady = (jnp.abs(vx - probe_before.velocity[0]) < 1e-3) & (physics.position[1] == probe_before.position[1])
    seconds_left = frames_left.astype(jnp.float32) * jnp.float32(params.dt)
    travel = (1.0 + COAST_SPEED_SLACK) * jnp.abs(vx) * seconds_left + COAST_TRAVEL_MARGIN_PX
    x0, x1 = x - travel, x + travel
    low_x = jnp.minimum(a[support, 0], b[support, 0])
    high_x = jnp.maximum(a[support, 0], b[support, 0])
    stays_on_top = (x0 > low_x) & (x1 < high_x)

    # Distance from the swept centre segment (x0..x1 at height y) to every other block: zero if
    # the block crosses that height inside the span, else the least endpoint distance.
    crosses = ((a[:, 1] - y) * (b[:, 1] - y) <= 0) & (a[:, 1] != b[:, 1])
    t_cross = (y - a[:, 1]) / jnp.where(a[:, 1] != b[:, 1], b[:, 1] - a[:, 1], 1.0)
    x_cross = a[:, 0] + (b[:, 0] - a[:, 0]) * t_cross
    hits_line = crosses & (x_cross >= x0) & (x_cross <= x1)
    gaps = jnp.minimum(
        jnp.minimum(
            _point_segment_distance(a[:, 0], a[:, 1], x0, y, x1, y),
            _point_segment_distance(b[:, 0], b[:, 1], x0, y, x1, y),
        ),
        jnp.minimum(
            _point_segment_distance(x0, y, a[:, 0], a[:, 1], b[:, 0], b[:, 1]),
            _point_segment_distance(x1, y, a[:, 0], a[:, 1], b[:, 0], b[:, 1]),
        ),
    )
    others = present & (jnp.arange(present.shape[0]) != support)
    clear = ~jnp.any(others & (hits_line | (gaps < reach)))
    return has_support & rolling & steady & stays_on_top & clear
