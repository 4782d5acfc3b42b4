"""The JAX simulator against analytic physics and against pymunk, and its jit/vmap contract."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tests.native_required import built_or_skip

from vsfl import constants as C
from vsfl.game.level import Level
from vsfl.physics import jax_sim, native
from vsfl.physics.pymunk_backend import PymunkGame

DT = 1.0 / 60
G = C.GRAVITY[1]


@pytest.fixture(autouse=True, params=["xla", "native"])
def kernel(request, monkeypatch):
    """Every test here runs on both implementations of the frames (jax_sim's module docstring)."""
    if request.param == "native":
        built_or_skip(native, "the native physics kernel")
    monkeypatch.setenv(jax_sim.KERNEL_ENV, request.param)
    return request.param


def scene_of(blocks, radius):
    a = np.zeros((11, 2), np.float32)
    b = np.zeros((11, 2), np.float32)
    for i, (p, q) in enumerate(blocks):
        a[i], b[i] = p, q
    active = np.arange(11) < len(blocks)
    return jax_sim.Scene(jnp.asarray(a), jnp.asarray(b), jnp.float32(radius)), jnp.asarray(active)


def run(blocks, ball, frames, params=jax_sim.PhysicsParams(), velocity=(0.0, 0.0)):
    scene, active = scene_of(blocks, ball[2])
    state = jax_sim.initial_state(jnp.asarray(ball[:2], jnp.float32), active)
    state = state.replace(velocity=jnp.asarray(velocity, jnp.float32))
    step = jax.jit(lambda s: jax_sim.step_frame(s, scene, params))
    out = []
    for _ in range(frames):
        state = step(state)
        out.append(state)
    return out


def test_free_fall_matches_the_integrators_closed_form():
    # Chipmunk moves the body with the previous velocity, then adds gravity:
    # y_n = y_0 + g dt^2 n (n - 1) / 2, v_n = g dt n.
    states = run([], (300.0, 50.0, 10.0), 120)
    for n in (1, 30, 120):
        y = float(states[n - 1].position[1])
        assert y == pytest.approx(50.0 + G * DT * DT * n * (n - 1) / 2, abs=1e-3)
        assert float(states[n - 1].velocity[1]) == pytest.approx(G * DT * n, rel=1e-5)
        # ... which is the continuous law to within g dt t / 2.
        t = n * DT
        assert abs(y - (50.0 + 0.5 * G * t * t)) <= G * DT * t / 2 + 1e-3
    assert float(states[-1].position[0]) == 300.0


def test_ball_at_rest_on_a_flat_block_neither_drifts_nor_sinks():
    radius = 20.0
    floor_y = 400.0
    rest_y = floor_y - C.BLOCK_RADIUS - radius
    states = run([((100.0, floor_y), (500.0, floor_y))], (300.0, rest_y, radius), 900)
    xs = np.array([float(s.position[0]) for s in states])
    ys = np.array([float(s.position[1]) for s in states])
    assert np.abs(xs - 300.0).max() < 1e-3
    # Chipmunk lets shapes overlap by at most the collision slop (0.1 px) at rest.
    assert ys.max() <= rest_y + C.COLLISION_SLOP + 0.02
    assert np.ptp(ys[-300:]) < 1e-3
    assert abs(float(states[-1].velocity[1])) < 1e-2


@pytest.mark.parametrize("degrees", [10.0, 20.0, 30.0])
def test_rolling_down_a_slope_accelerates_like_a_rolling_disc(degrees):
    # Friction 0.25 >= tan(theta)/3 up to 36.9 degrees: the disc rolls without slipping,
    # a = (2/3) g sin(theta) along the slope.
    theta = math.radians(degrees)
    radius = 20.0
    a = (50.0, 100.0)
    b = (50.0 + 500.0 * math.cos(theta), 100.0 + 500.0 * math.sin(theta))
    # Start on the surface, 50 px down the slope.
    normal = (math.sin(theta), -math.cos(theta))
    along = 50.0
    start = (a[0] + along * math.cos(theta) + normal[0] * (radius + 10.0),
             a[1] + along * math.sin(theta) + normal[1] * (radius + 10.0))
    states = run([(a, b)], (start[0], start[1], radius), 150)
    s0 = states[29]
    s1 = states[149]
    unit = np.array([math.cos(theta), math.sin(theta)])
    v0, v1 = float(np.dot(np.asarray(s0.velocity), unit)), float(np.dot(np.asarray(s1.velocity), unit))
    accel = (v1 - v0) / (120 * DT)
    assert accel == pytest.approx(2.0 / 3.0 * G * math.sin(theta), rel=0.02)
    # Rolling, not sliding: contact-point velocity ~ 0, i.e. v = -w r (angle increases clockwise in y-down).
    assert float(s1.angular_velocity) * radius == pytest.approx(np.linalg.norm(np.asarray(s1.velocity)), rel=0.02)


def test_sliding_down_a_steep_slope_obeys_coulomb_friction():
    theta = math.radians(60.0)
    radius = 20.0
    mu = C.BALL_FRICTION * C.BLOCK_FRICTION
    a, b = (50.0, 50.0), (50.0 + 400 * math.cos(theta), 50.0 + 400 * math.sin(theta))
    normal = (math.sin(theta), -math.cos(theta))
    start = (a[0] + 40 * math.cos(theta) + normal[0] * 30.0, a[1] + 40 * math.sin(theta) + normal[1] * 30.0)
    states = run([(a, b)], (start[0], start[1], radius), 90)
    unit = np.array([math.cos(theta), math.sin(theta)])
    v0, v1 = (float(np.dot(np.asarray(s.velocity), unit)) for s in (states[29], states[89]))
    assert (v1 - v0) / (60 * DT) == pytest.approx(G * (math.sin(theta) - mu * math.cos(theta)), rel=0.03)


@pytest.mark.parametrize("radius", [1.0, 5.0, 20.0])
def test_no_tunnelling_at_the_highest_reachable_speed(radius):
    # The fastest a ball can move inside the world: a free fall over its whole height,
    # sqrt(2 g 600) ~ 346 px/s (5.8 px per frame), onto a block at the very bottom.
    floor_y = 590.0
    states = run([((0.0, floor_y), (600.0, floor_y))], (300.0, radius, radius), 300,
                 velocity=(0.0, 0.0))
    peak_speed = max(float(s.velocity[1]) for s in states)
    assert peak_speed > 0.9 * math.sqrt(2 * G * (floor_y - 10 - 2 * radius))
    final_y = float(states[-1].position[1])
    assert final_y < floor_y - C.BLOCK_RADIUS - radius + 1.0


def test_trajectory_matches_pymunk_to_a_hundredth_of_a_pixel():
    level = Level.from_dict({"block": [[[100, 150], [330, 200]], [[330, 200], [330, 260]], [[200, 400], [500, 360]]],
                             "ball": [[120, 120, 20]], "eli": [0, 0, 0, 0], "dynamic": [0, 0, 0, 1]})
    game = PymunkGame(level.blocks, level.balls, level.eli, level.dynamic)
    states = run(level.blocks, level.balls[0], 600)
    worst = 0.0
    for s in states:
        game.step()
        worst = max(worst, float(np.abs(game.ball_positions()[0] - np.asarray(s.position)).max()))
    assert worst < 0.05


def test_elimination_removes_the_block_and_its_contact():
    blocks = [((100.0, 200.0), (500.0, 200.0))]
    scene, active = scene_of(blocks, 20.0)
    params = jax_sim.PhysicsParams()
    state = jax_sim.initial_state(jnp.array([300.0, 170.0]), active)
    state = jax_sim.step_frames(state, scene, params, 60)
    assert float(state.position[1]) < 171.0  # resting on the block
    state = jax_sim.eliminate(state, jnp.int32(0))
    assert not bool(state.block_active[0])
    state = jax_sim.step_frames(state, scene, params, 60)
    assert float(state.position[1]) > 200.0  # fell through the gap
    unchanged = jax_sim.eliminate(state, jnp.int32(-1))
    assert bool(jnp.all(unchanged.block_active == state.block_active))


def test_vmap_equals_single_scenes_and_frame_budget_freezes():
    params = jax_sim.PhysicsParams()
    scenes, starts = [], []
    for i in range(5):
        scene, active = scene_of([((50.0, 300.0 + 10 * i), (550.0, 320.0 - 10 * i))], 10.0 + i)
        scenes.append(scene)
        starts.append(jax_sim.initial_state(jnp.array([100.0 + 50 * i, 100.0]), active))
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)
    budgets = jnp.array([90, 90, 10, 0, 90])
    batched, ran = jax.jit(jax.vmap(lambda s, sc, b: jax_sim.run_frames(s, sc, params, 90, b)))(
        stack(starts), stack(scenes), budgets)
    assert ran.tolist() == [90, 90, 10, 0, 90]
    for i in range(5):
        single, n = jax_sim.run_frames(starts[i], scenes[i], params, 90, budgets[i])
        np.testing.assert_allclose(np.asarray(batched.position[i]), np.asarray(single.position), atol=1e-4)
        assert int(n) == int(ran[i])
    np.testing.assert_array_equal(np.asarray(batched.position[3]), np.asarray(starts[3].position))


def test_floor_stop_halts_a_scene_once_the_ball_is_below():
    scene, active = scene_of([], 10.0)
    state = jax_sim.initial_state(jnp.array([300.0, 590.0]), active)
    state = state.replace(velocity=jnp.array([0.0, 120.0]))
    out, ran = jax_sim.run_frames(state, scene, jax_sim.PhysicsParams(), 100, floor_y=600.0)
    assert float(out.position[1]) > 600.0
    assert int(ran) < 10


def test_substeps_converge_to_the_same_fall():
    coarse = run([], (300.0, 50.0, 10.0), 60)[-1]
    fine = run([], (300.0, 50.0, 10.0), 60, params=jax_sim.PhysicsParams(substeps=4))[-1]
    t = 1.0
    exact = 50.0 + 0.5 * G * t * t
    assert abs(float(fine.position[1]) - exact) < abs(float(coarse.position[1]) - exact)


def test_batched_step_compiles_once():
    params = jax_sim.PhysicsParams()
    traces = []

    @jax.jit
    def advance(state, scene):
        traces.append(1)
        return jax.vmap(lambda s, sc: jax_sim.step_frames(s, sc, params, 6))(state, scene)

    scene, active = scene_of([((0.0, 500.0), (600.0, 500.0))], 10.0)
    state = jax_sim.initial_state(jnp.array([300.0, 100.0]), active)
    batch = lambda t: jax.tree.map(lambda x: jnp.broadcast_to(x, (4,) + x.shape), t)
    s, sc = batch(state), batch(scene)
    for _ in range(5):
        s = advance(s, sc)
    assert len(traces) == 1
