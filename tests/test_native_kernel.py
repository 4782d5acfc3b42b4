"""The native CPU kernel (vsfl.physics.native) against the pure-JAX kernel it reimplements."""

import platform

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tests.native_required import skip_unless_built

from vsfl import native_build
from vsfl.game import env as E
from vsfl.game.builtin import iphyre_fast_games, template
from vsfl.game.level_arrays import stack
from vsfl.generators.random_offsets import make_random_generator
from vsfl.physics import jax_sim, native

pytestmark = skip_unless_built(native, "the native physics kernel")

CHUNK = 24  # one decision of the env


def scenes(n_random: int, seed: int = 0):
    """Random template variations and the single-ball static I-PHYRE games, with random
    eliminations so balls roll, collide, bounce and fall."""
    generate = jax.jit(jax.vmap(make_random_generator(template())))
    random_levels = generate(jax.random.split(jax.random.PRNGKey(seed), n_random))
    games = stack(list(iphyre_fast_games().values()))
    levels = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), random_levels, games)
    n = levels.ball.shape[0]
    rng = np.random.default_rng(seed)
    remove = np.where(rng.random((n, 2)) < 0.5, rng.integers(0, levels.block_exists.shape[1], (n, 2)), -1)

    def init(level, rm):
        state = jax_sim.initial_state(level.ball[:2], level.block_exists)
        return jax_sim.eliminate(jax_sim.eliminate(state, rm[0]), rm[1])

    return levels, jax.vmap(init)(levels, jnp.asarray(remove))


def trajectories(levels, state, params, chunks: int, floor_y=None):
    run = jax.jit(jax.vmap(lambda s, lv: jax_sim.run_frames(s, E.scene_of(lv), params, CHUNK, floor_y=floor_y)))
    positions, ran = [], []
    for _ in range(chunks):
        state, frames = run(state, levels)
        positions.append(np.asarray(state.position))
        ran.append(np.asarray(frames))
    return np.stack(positions), np.stack(ran), state


@pytest.mark.parametrize(
    "settings",
    [pytest.param({}, id="defaults"),
     *(pytest.param(settings, id=name, marks=pytest.mark.slow)
       for name, settings in [("substeps2", {"substeps": 2}), ("slots1", {"contact_slots": 1}),
                              ("slots3-iter5", {"contact_slots": 3, "solver_iterations": 5})])],
)
def test_native_follows_the_xla_kernel_over_whole_episodes(settings):
    levels, state = scenes(120)
    out = {}
    for kernel in ("xla", "native"):
        params = jax_sim.PhysicsParams(kernel=kernel, **settings)
        out[kernel] = trajectories(levels, state, params, chunks=900 // CHUNK + 1, floor_y=600.0)
    (pos_x, ran_x, end_x), (pos_n, ran_n, end_n) = out["xla"], out["native"]
    moved = np.abs(pos_x[-1] - pos_x[0]).max()
    assert moved > 100.0  # the scenes are not trivially at rest
    # The two compute the same float32 operations, but XLA may round a few differently (it
    # fuses and vectorises on its own). Differences stay at rounding level, except in the rare
    # scene where a grazing contact starts one step apart and the paths drift a little.
    lane_dev = np.abs(pos_x - pos_n).max(axis=(0, 2))
    assert np.quantile(lane_dev, 0.95) < 0.01
    assert lane_dev.max() < 1.0
    np.testing.assert_array_equal(ran_x, ran_n)  # same frames run: same outcome, same stop
    age_x, age_n = np.asarray(end_x.age), np.asarray(end_n.age)
    assert np.mean(age_x != age_n) < 0.01
    velocity_dev = np.abs(np.asarray(end_x.velocity) - np.asarray(end_n.velocity)).max(axis=1)
    assert np.mean(velocity_dev < 1e-2) > 0.95


def test_native_handles_any_batch_shape_and_a_partial_vector():
    levels, state = scenes(19)  # 19 + 12 games = 31 scenes: one full group of 16 and a partial one
    params = jax_sim.PhysicsParams(kernel="native")
    flat, flat_ran = jax.jit(jax.vmap(lambda s, lv: jax_sim.run_frames(s, E.scene_of(lv), params, 60)))(state, levels)
    one = jax.tree.map(lambda x: x[7], (state, levels))
    single, single_ran = jax_sim.run_frames(one[0], E.scene_of(one[1]), params, 60)
    np.testing.assert_array_equal(np.asarray(single.position), np.asarray(flat.position[7]))
    assert int(single_ran) == int(flat_ran[7]) == 60
    # Nested vmap (seeds x envs) folds both axes into the lanes and gives the same numbers.
    cut = jax.tree.map(lambda x: x[:30].reshape((5, 6) + x.shape[1:]), (state, levels))
    nested = jax.jit(jax.vmap(jax.vmap(lambda s, lv: jax_sim.run_frames(s, E.scene_of(lv), params, 60)[0])))(*cut)
    np.testing.assert_array_equal(np.asarray(nested.position).reshape(30, 2), np.asarray(flat.position[:30]))
    np.testing.assert_array_equal(np.asarray(nested.normal_impulse).reshape(30, -1), np.asarray(flat.normal_impulse[:30]))


def test_native_frame_budget_matches_the_xla_kernel():
    levels, state = scenes(20)
    budget = jnp.asarray(np.random.default_rng(1).integers(0, 40, levels.ball.shape[0]), jnp.int32)
    results = {}
    for kernel in ("xla", "native"):
        params = jax_sim.PhysicsParams(kernel=kernel)
        fn = jax.jit(jax.vmap(lambda s, lv, b, p=params: jax_sim.run_frames(s, E.scene_of(lv), p, 40, b)))
        results[kernel] = fn(state, levels, budget)
    np.testing.assert_array_equal(np.asarray(results["native"][1]), np.asarray(budget))
    np.testing.assert_array_equal(np.asarray(results["xla"][1]), np.asarray(results["native"][1]))
    assert np.abs(np.asarray(results["xla"][0].position) - np.asarray(results["native"][0].position)).max() < 1e-3


def _same_bits(a, b) -> bool:
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def _at_rest(before, after) -> np.ndarray:
    """Per scene: one frame changed none of the floats (bit for bit) nor which blocks touch."""
    n = before.position.shape[0]
    rest = np.asarray(before.age == 0) == np.asarray(after.age == 0)
    rest = rest.all(axis=1)
    for x, y in zip(jax.tree.leaves(before), jax.tree.leaves(after)):
        x, y = np.asarray(x).reshape(n, -1), np.asarray(y).reshape(n, -1)
        if x.dtype == np.float32:
            rest &= (x.view(np.int32) == y.view(np.int32)).all(axis=1)
    return rest


@pytest.mark.parametrize("slots", [1, 2, pytest.param(3, marks=pytest.mark.slow)])
def test_balls_at_rest_are_finished_in_closed_form_with_the_same_bits(slots):
    """A call of many frames finishes the scenes whose ball is at rest after one frame, and
    regroups the others; one-frame calls step every scene. Both must give the same bits."""
    levels, state = scenes(60, seed=slots)
    n = levels.ball.shape[0]
    params = jax_sim.PhysicsParams(kernel="native", contact_slots=slots)

    def runner(frames):
        return jax.jit(jax.vmap(lambda s, lv, b: jax_sim.run_frames(s, E.scene_of(lv), params, frames, b, 600.0)))

    run_chunk, run_frame = runner(CHUNK), runner(1)
    remove = jax.jit(jax.vmap(jax_sim.eliminate))
    rng = np.random.default_rng(slots)
    chunked = stepped = state
    rest_at_start = 0
    for call in range(40):  # 960 frames: most balls settle, some fall out
        if call == 15:  # a click between calls wakes the scenes whose block goes
            block = jnp.asarray(rng.integers(0, levels.block_exists.shape[1], n), jnp.int32)
            chunked, stepped = remove(chunked, block), remove(stepped, block)
        budget = np.where(rng.random(n) < 0.8, CHUNK, rng.integers(0, CHUNK, n)).astype(np.int32)
        one_frame, _ = run_frame(chunked, levels, jnp.ones(n, jnp.int32))
        rest_at_start += int(_at_rest(chunked, one_frame).sum())
        chunked, ran = run_chunk(chunked, levels, jnp.asarray(budget))
        ran_frames = np.zeros(n, np.int32)
        for frame in range(CHUNK):
            stepped, ran_one = run_frame(stepped, levels, jnp.asarray((frame < budget).astype(np.int32)))
            ran_frames += np.asarray(ran_one)
        assert _same_bits(chunked, stepped), f"call {call}: the states differ"
        np.testing.assert_array_equal(np.asarray(ran), ran_frames)
    assert rest_at_start > 0.2 * 40 * n  # the closed form was exercised, many times


@pytest.mark.slow
@pytest.mark.skipif(platform.machine() != "x86_64", reason="x86-64 builds")
@pytest.mark.parametrize("march", ["x86-64", "haswell"])
def test_builds_for_narrower_vectors_give_the_same_bits(march, monkeypatch, tmp_path):
    """The kernel built for SSE2 (4-float vectors) or AVX2 (8) runs its portable code paths
    (no AVX-512 gathers or mask tests) and must give the bits of the build for this CPU."""
    if march == "haswell" and not {"avx2", "fma", "bmi2"} <= native_build.cpu_flags():
        pytest.skip("this CPU cannot run an AVX2 build")
    monkeypatch.setenv("VSFL_CACHE_DIR", str(tmp_path))
    flags = tuple(f"-march={march}" if flag == "-march=native" else flag for flag in native.COMPILE_FLAGS)
    name = f"vsfl_run_frames_{march.replace('-', '_')}"
    native_build.build_and_register(native.SOURCE, flags, {name: native.HANDLER_SYMBOL}, native.NativeKernelError)
    levels, state = scenes(30, seed=5)
    params = jax_sim.PhysicsParams(kernel="native", contact_slots=3)
    default, results = native.TARGET_NAME, {}
    for target in (default, name):
        monkeypatch.setattr(native, "TARGET_NAME", target)  # read when the call is traced

        def frames(s, lv):
            return jax_sim.run_frames(s, E.scene_of(lv), params, CHUNK, floor_y=600.0)

        run = jax.jit(jax.vmap(frames))
        assert (name in run.lower(state, levels).as_text()) == (target == name)  # the build meant
        current, trajectory = state, []
        for _ in range(20):
            current, ran = run(current, levels)
            trajectory.append((current, ran))
        results[target] = trajectory
    assert _same_bits(results[default], results[name])


def test_unknown_kernel_names_are_refused(monkeypatch):
    with pytest.raises(ValueError, match="unknown physics kernel 'gpu'.*auto, xla, native"):
        jax_sim.resolve_kernel("gpu")
    monkeypatch.setenv(jax_sim.KERNEL_ENV, "fast")
    with pytest.raises(ValueError, match="unknown physics kernel 'fast'"):
        jax_sim.resolve_kernel("auto")
    monkeypatch.setenv(jax_sim.KERNEL_ENV, "xla")
    assert jax_sim.resolve_kernel("auto") == "xla"
    assert jax_sim.resolve_kernel("native") == "native"


def test_a_missing_compiler_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setenv("VSFL_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    with pytest.raises(native.NativeKernelError, match="cannot run the C\\+\\+ compiler .*no-such-compiler"):
        native.build()
    assert list((tmp_path / "kernels").iterdir()) == []  # no half-written library left behind


@pytest.mark.slow
def test_the_library_is_built_once_and_cached(monkeypatch, tmp_path):
    monkeypatch.setenv("VSFL_CACHE_DIR", str(tmp_path))
    path = native.build()
    assert path.parent == tmp_path / "kernels" and path.exists()
    stamp = path.stat().st_mtime_ns
    assert native.build() == path and path.stat().st_mtime_ns == stamp


def _simulate(tmp_path, **env):
    import os
    import subprocess
    import sys

    level = tmp_path / "hole_hard.json"
    template().save(level)
    return subprocess.run([sys.executable, "-m", "vsfl.cli", "simulate", str(level), "--plan", "[[0.5, 1], [3.3, 0]]"],
                          check=False, capture_output=True, text=True, timeout=300, env={**os.environ, **env})


@pytest.mark.slow
def test_without_a_compiler_the_cli_falls_back_to_xla_with_one_warning(tmp_path):
    out = _simulate(tmp_path, CXX=str(tmp_path / "no-cxx"), VSFL_CACHE_DIR=str(tmp_path / "cache"))
    assert out.returncode == 0, out.stderr
    assert '"solved": true' in out.stdout
    warning = [line for line in out.stderr.splitlines() if "native CPU physics kernel is unavailable" in line]
    assert len(warning) == 1 and "using the XLA kernel" in warning[0]


@pytest.mark.parametrize(("env", "message"), [
    ({"VSFL_PHYSICS_KERNEL": "bogus"}, "unknown physics kernel 'bogus'"),
    ({"VSFL_PHYSICS_KERNEL": "native", "CXX": "/no/such/cxx"}, "cannot run the C++ compiler /no/such/cxx"),
])
def test_a_bad_kernel_choice_is_a_one_line_cli_error(tmp_path, env, message):
    out = _simulate(tmp_path, VSFL_CACHE_DIR=str(tmp_path / "cache"), **env)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vsfl: error: ") and message in lines[0]
