"""Batched JAX simulator: one dynamic ball against up to N static capsules.

It reproduces one `pymunk.Space.step(dt)` of Chipmunk2D 7 (the engine inside pymunk 6, as
I-PHYRE configures it) for this scene, in float32:

1. integrate the position with the previous velocity plus the bias velocity
   (``p += (v + v_bias) dt``, ``angle += (w + w_bias) dt``, then the bias is zeroed);
2. collide the ball with every active capsule (closest point on the segment, contact when
   the centre distance is below ``r_ball + 10``; contact normal from ball to segment);
3. pre-step each contact: effective normal/tangent masses, Baumgarte bias velocity
   ``-bias_coef * min(0, separation + slop) / dt`` and bounce target ``e * v_n``;
4. integrate the velocity with gravity;
5. warm-start contacts that also touched on the previous step with their cached impulses
   (Chipmunk skips this for a contact that is new or that comes back after a gap, but keeps
   its cached impulses for up to `COLLISION_PERSISTENCE` steps; so do we);
6. run `solver_iterations` of sequential impulses (normal, bias and Coulomb friction with the
   accumulated-impulse clamps) over the contacts, in block order.

Elimination is a mask (`PhysicsState.block_active`). Contacts are solved in at most
`contact_slots` slots per step: the touching blocks of lowest index. Functions here act on
ONE scene (a ball and its blocks); batch them with `jax.vmap`.

Parameters that are traced (dt, gravity, friction...) live in `PhysicsParams`; those that fix
shapes or loop counts (`solver_iterations`, `substeps`, `contact_slots`) are static fields, so
a params object is hashable-by-static-part and safe to pass to jitted functions.

Units: pixels, seconds; y points down.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from vsfl import constants as C

NEVER_TOUCHED = 1 << 20
"""`ContactCache.age` of a block the ball has not touched (or not for long)."""


@struct.dataclass
class PhysicsParams:
    """Physical constants (traced) and solver settings (static).

    Defaults are I-PHYRE's pymunk settings at 60 fps.
    """

    dt: float = 1.0 / C.PHYSICS_FPS
    gravity_x: float = C.GRAVITY[0]
    gravity_y: float = C.GRAVITY[1]
    friction: float = C.BALL_FRICTION * C.BLOCK_FRICTION
    """Ball-block contact friction: pymunk multiplies the two shapes' coefficients."""
    elasticity: float = C.BALL_ELASTICITY * C.BLOCK_ELASTICITY
    ball_mass: float = C.BALL_MASS
    block_radius: float = C.BLOCK_RADIUS
    collision_slop: float = C.COLLISION_SLOP
    collision_bias: float = C.COLLISION_BIAS
    solver_iterations: int = struct.field(pytree_node=False, default=C.SOLVER_ITERATIONS)
    substeps: int = struct.field(pytree_node=False, default=1)
    """Chipmunk steps per frame, each of dt / substeps (1 reproduces pymunk at 1/dt fps)."""
    contact_slots: int = struct.field(pytree_node=False, default=3)
    """Most contacts solved in one step (the ball rarely touches more than two blocks)."""
    persistence: int = struct.field(pytree_node=False, default=C.COLLISION_PERSISTENCE)


@struct.dataclass
class Scene:
    """What does not change during an episode. Shapes for one scene.

    block_a, block_b: (N, 2) end points; ball_radius: (); ball_mass from params.
    """

    block_a: jnp.ndarray
    block_b: jnp.ndarray
    ball_radius: jnp.ndarray


@struct.dataclass
class PhysicsState:
    """The ball, the per-block contact cache and the elimination mask. Shapes for one scene.

    position, velocity, bias_velocity: (2,); angle, angular_velocity, bias_angular_velocity: ();
    normal_impulse, tangent_impulse: (N,) accumulated impulses cached per block;
    age: (N,) int32 steps since the ball last touched each block (`NEVER_TOUCHED` if not);
    block_active: (N,) bool, False for padding and eliminated blocks.
    """

    position: jnp.ndarray
    velocity: jnp.ndarray
    angle: jnp.ndarray
    angular_velocity: jnp.ndarray
    bias_velocity: jnp.ndarray
    bias_angular_velocity: jnp.ndarray
    normal_impulse: jnp.ndarray
    tangent_impulse: jnp.ndarray
    age: jnp.ndarray
    block_active: jnp.ndarray


def initial_state(ball_xy: jnp.ndarray, block_active: jnp.ndarray) -> PhysicsState:
    """A ball at rest at `ball_xy` (2,), with blocks `block_active` (N,) present."""
    n = block_active.shape[-1]
    zero = jnp.zeros((), jnp.float32)
    return PhysicsState(
        position=jnp.asarray(ball_xy, jnp.float32),
        velocity=jnp.zeros(2, jnp.float32),
        angle=zero,
        angular_velocity=zero,
        bias_velocity=jnp.zeros(2, jnp.float32),
        bias_angular_velocity=zero,
        normal_impulse=jnp.zeros(n, jnp.float32),
        tangent_impulse=jnp.zeros(n, jnp.float32),
        age=jnp.full(n, NEVER_TOUCHED, jnp.int32),
        block_active=jnp.asarray(block_active, bool),
    )


def _cross(ax, ay, bx, by):
    return ax * by - ay * bx


def _solve_step(state: PhysicsState, scene: Scene, params: PhysicsParams, dt) -> PhysicsState:
    """One Chipmunk space step of length `dt` (see the module docstring for the order)."""
    radius = scene.ball_radius
    mass = jnp.float32(params.ball_mass)
    inv_mass = 1.0 / mass
    inv_moment = 1.0 / (mass * radius * radius * 0.5)  # moment_for_circle(m, 0, r) = m r^2 / 2

    # 1. Positions, with last step's velocity and bias velocity.
    px = state.position[0] + (state.velocity[0] + state.bias_velocity[0]) * dt
    py = state.position[1] + (state.velocity[1] + state.bias_velocity[1]) * dt
    angle = state.angle + (state.angular_velocity + state.bias_angular_velocity) * dt
    vx, vy, w = state.velocity[0], state.velocity[1], state.angular_velocity

    # 2. Narrow phase against every block: closest point on the segment (Chipmunk CircleToSegment).
    ax, ay = scene.block_a[:, 0], scene.block_a[:, 1]
    dx, dy = scene.block_b[:, 0] - ax, scene.block_b[:, 1] - ay
    length_sq = dx * dx + dy * dy
    t = jnp.clip((dx * (px - ax) + dy * (py - ay)) / length_sq, 0.0, 1.0)
    delta_x, delta_y = ax + dx * t - px, ay + dy * t - py
    dist_sq = delta_x * delta_x + delta_y * delta_y
    min_dist = radius + params.block_radius
    touching = state.block_active & (dist_sq < min_dist * min_dist)
    dist = jnp.sqrt(dist_sq)
    safe = dist > 0.0
    inv_dist = jnp.where(safe, 1.0 / jnp.where(safe, dist, 1.0), 0.0)
    # Coincident centre and segment: Chipmunk uses the segment's normal rperp(unit(b - a)).
    inv_len = jax.lax.rsqrt(length_sq)
    nx = jnp.where(safe, delta_x * inv_dist, dy * inv_len)
    ny = jnp.where(safe, delta_y * inv_dist, -dx * inv_len)
    separation = dist - min_dist  # (p2 - p1) . n, negative when overlapping

    # Contact persistence: warm start only a contact that also touched last step; a contact
    # coming back within `persistence` steps keeps its cached impulses but is not warm-started.
    age = state.age + 1
    keep_cache = age <= params.persistence
    warm = touching & (age == 1)
    jn_cached = jnp.where(touching & keep_cache, state.normal_impulse, 0.0)
    jt_cached = jnp.where(touching & keep_cache, state.tangent_impulse, 0.0)

    # Gather the touching blocks of lowest index into `contact_slots` slots.
    slots = params.contact_slots
    rank = jnp.cumsum(touching.astype(jnp.int32)) - 1
    onehot = touching[None, :] & (rank[None, :] == jnp.arange(slots)[:, None])  # (K, N)
    used = onehot.any(axis=1)  # (K,)

    def gather(values):
        return jnp.sum(jnp.where(onehot, values[None, :], 0.0), axis=1)

    snx, sny, ssep = gather(nx), gather(ny), gather(separation)
    jn, jt = gather(jn_cached), gather(jt_cached)
    swarm = jnp.sum(onehot & warm[None, :], axis=1) > 0

    # 3. Pre-step. r1 = n * radius: the contact point on the ball relative to its centre.
    r1x, r1y = snx * radius, sny * radius
    cross_n = _cross(r1x, r1y, snx, sny)
    cross_t = _cross(r1x, r1y, -sny, snx)
    normal_mass = 1.0 / (inv_mass + inv_moment * cross_n * cross_n)
    tangent_mass = 1.0 / (inv_mass + inv_moment * cross_t * cross_t)
    bias_coef = 1.0 - jnp.power(jnp.float32(params.collision_bias), dt)
    bias = -bias_coef * jnp.minimum(0.0, ssep + params.collision_slop) / dt
    # Relative velocity of the (static) block w.r.t. the ball at the contact: -(v + perp(r1) w).
    bounce = -((vx - r1y * w) * snx + (vy + r1x * w) * sny) * params.elasticity

    # 4. Velocities.
    vx = vx + params.gravity_x * dt
    vy = vy + params.gravity_y * dt

    # 5. Warm start (dt_coef = 1 at a constant step).
    def apply(vx, vy, w, jx, jy, r1x, r1y):
        # The block gets +j, the ball -j.
        return vx - jx * inv_mass, vy - jy * inv_mass, w - inv_moment * _cross(r1x, r1y, jx, jy)

    for k in range(slots):
        on = used[k] & swarm[k]
        jx = jnp.where(on, snx[k] * jn[k] - sny[k] * jt[k], 0.0)
        jy = jnp.where(on, sny[k] * jn[k] + snx[k] * jt[k], 0.0)
        vx, vy, w = apply(vx, vy, w, jx, jy, r1x[k], r1y[k])

    # 6. Sequential impulses.
    def iteration(_, carry):
        vx, vy, w, bvx, bvy, bw, jn, jt, jb = carry
        jn_list, jt_list, jb_list = [], [], []
        for k in range(slots):
            n_x, n_y, rx, ry = snx[k], sny[k], r1x[k], r1y[k]
            # Bias (position correction) impulse.
            vbn = -((bvx - ry * bw) * n_x + (bvy + rx * bw) * n_y)
            jb_new = jnp.maximum(jb[k] + (bias[k] - vbn) * normal_mass[k], 0.0)
            # Normal and friction impulses.
            vrx, vry = -(vx - ry * w), -(vy + rx * w)
            vrn = vrx * n_x + vry * n_y
            vrt = -vrx * n_y + vry * n_x
            jn_new = jnp.maximum(jn[k] - (bounce[k] + vrn) * normal_mass[k], 0.0)
            jt_max = params.friction * jn_new
            jt_new = jnp.clip(jt[k] - vrt * tangent_mass[k], -jt_max, jt_max)
            jn_new = jnp.where(used[k], jn_new, jn[k])
            jt_new = jnp.where(used[k], jt_new, jt[k])
            jb_new = jnp.where(used[k], jb_new, jb[k])
            dbn = jb_new - jb[k]
            bvx, bvy, bw = apply(bvx, bvy, bw, n_x * dbn, n_y * dbn, rx, ry)
            djn, djt = jn_new - jn[k], jt_new - jt[k]
            vx, vy, w = apply(vx, vy, w, n_x * djn - n_y * djt, n_y * djn + n_x * djt, rx, ry)
            jn_list.append(jn_new)
            jt_list.append(jt_new)
            jb_list.append(jb_new)
        return vx, vy, w, bvx, bvy, bw, jnp.stack(jn_list), jnp.stack(jt_list), jnp.stack(jb_list)

    zero = jnp.zeros((), jnp.float32)
    carry = (vx, vy, w, zero, zero, zero, jn, jt, jnp.zeros(slots, jnp.float32))
    vx, vy, w, bvx, bvy, bw, jn, jt, _ = jax.lax.fori_loop(0, params.solver_iterations, iteration, carry)

    # Scatter the slots' accumulated impulses back to their blocks.
    in_slot = onehot.any(axis=0)
    normal_impulse = jnp.where(in_slot, jnp.sum(jnp.where(onehot, jn[:, None], 0.0), axis=0), state.normal_impulse)
    tangent_impulse = jnp.where(in_slot, jnp.sum(jnp.where(onehot, jt[:, None], 0.0), axis=0), state.tangent_impulse)
    new_age = jnp.where(touching, 0, jnp.minimum(age, NEVER_TOUCHED))
    return PhysicsState(
        position=jnp.stack([px, py]),
        velocity=jnp.stack([vx, vy]),
        angle=angle,
        angular_velocity=w,
        bias_velocity=jnp.stack([bvx, bvy]),
        bias_angular_velocity=bw,
        normal_impulse=normal_impulse,
        tangent_impulse=tangent_impulse,
        age=new_age,
        block_active=state.block_active,
    )


def step_frame(state: PhysicsState, scene: Scene, params: PhysicsParams) -> PhysicsState:
    """Advance one frame of `params.dt` seconds (`params.substeps` Chipmunk steps)."""
    dt = jnp.float32(params.dt) / params.substeps
    for _ in range(params.substeps):
        state = _solve_step(state, scene, params, dt)
    return state


def step_frames(state: PhysicsState, scene: Scene, params: PhysicsParams, num_frames: int) -> PhysicsState:
    """Advance `num_frames` (static) frames."""
    return jax.lax.fori_loop(0, num_frames, lambda _, s: step_frame(s, scene, params), state)


def eliminate(state: PhysicsState, block: jnp.ndarray) -> PhysicsState:
    """Remove block `block` (int; -1 removes nothing). Its contact cache goes with it."""
    n = state.block_active.shape[-1]
    hit = jnp.arange(n) == block
    return state.replace(
        block_active=state.block_active & ~hit,
        age=jnp.where(hit, NEVER_TOUCHED, state.age),
    )
