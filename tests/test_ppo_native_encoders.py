"""The native encoder kernel (vsfl.ppo.native) against the XLA encoders: forward features,
weight gradients, batching (vmap over seeds, any leading shape, partial chunks), max-pool ties,
determinism, and the kernel choice and its errors."""

import dataclasses
import os
import platform
import re
import subprocess
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tests.native_required import skip_unless_built

from vsfl import native_build
from vsfl.constants import MAX_OBJECTS, OBJECT_FEATURES, OBSERVATION_SIZE
from vsfl.ppo import native
from vsfl.ppo import network_kernel as nk
from vsfl.ppo import networks as nw
from vsfl.ppo.config import PPOConfig
from vsfl.ppo.reference_network import split_observation

pytestmark = skip_unless_built(native, "the native network kernel")

SHAPES = [(9, 32), (32,), (32, 16), (16,), (2, 8), (8,), (8, 16), (16,)]


def random_weights(seed: int, scale: float = 0.5) -> tuple:
    rng = np.random.default_rng(seed)
    return tuple(jnp.asarray(rng.normal(0.0, scale, shape).astype(np.float32)) for shape in SHAPES)


def random_observations(count: int, seed: int, absent: float = 0.4) -> jnp.ndarray:
    """Observations in [-1, 1] with about `absent` of the object rows and of the action rows
    zeroed (padding, eliminated blocks); the first two scenes have no object at all."""
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1.0, 1.0, (count, OBSERVATION_SIZE)).astype(np.float32)
    objects = obs[:, :MAX_OBJECTS * OBJECT_FEATURES].reshape(count, MAX_OBJECTS, OBJECT_FEATURES)
    objects[rng.uniform(size=(count, MAX_OBJECTS)) < absent] = 0.0
    objects[:2] = 0.0
    actions = obs[:, MAX_OBJECTS * OBJECT_FEATURES:].reshape(count, -1, 2)
    actions[rng.uniform(size=actions.shape[:2]) < absent] = 0.0
    return jnp.asarray(obs)


def xla_features(weights, obs, relu=False):
    """The reference: the XLA kernel's encoders, in the single-product form."""
    act = jax.nn.relu if relu else jnp.tanh
    objects, actions = split_observation(obs)
    object_encoder = nk._Encoder(act, nk._affine(weights[0], weights[1]), nk._affine(weights[2], weights[3]))
    action_encoder = nk._Encoder(act, nk._affine(weights[4], weights[5]), nk._affine(weights[6], weights[7]))
    pooled_sum, pooled_max, a = nk._encode_at_once(object_encoder, action_encoder, objects, actions)
    return jnp.concatenate([pooled_sum, pooled_max, a], axis=-1)


GRADIENT_NAMES = ("w1", "b1", "w2", "b2", "a1", "c1", "a2", "c2")


def assert_grads_close(native_grads, xla_grads, tolerance=1e-3):
    """Each gradient within `tolerance` of the XLA one, relative to that gradient's largest entry
    (tanh near saturation amplifies float32 rounding in 1 - tanh^2)."""
    names = GRADIENT_NAMES[:len(xla_grads)]
    for name, a, b in zip(names, native_grads, xla_grads, strict=True):
        scale = float(jnp.max(jnp.abs(b)))
        assert scale > 0.0, name
        error = float(jnp.max(jnp.abs(a - b)))
        assert error <= tolerance * scale, f"{name}: max error {error} vs scale {scale}"


@pytest.mark.parametrize("relu", [False, True])
def test_features_match_the_xla_encoders(relu):
    weights, obs = random_weights(1), random_observations(300, 2)
    features = native.encode(weights, obs, relu=relu)
    assert features.shape == (300, native.FEATURES)
    np.testing.assert_allclose(features, xla_features(weights, obs, relu), rtol=0, atol=2e-5)
    # A scene without objects pools to exactly zero.
    assert float(jnp.max(jnp.abs(features[:2, :32]))) == 0.0


@pytest.mark.parametrize("relu", [pytest.param(False, marks=pytest.mark.slow), True])
def test_weight_gradients_match_the_xla_encoders(relu):
    weights, obs = random_weights(3), random_observations(700, 4)  # 700: a partial last chunk
    cotangent = jnp.asarray(np.random.default_rng(5).normal(size=(700, native.FEATURES)).astype(np.float32))
    native_grads = jax.grad(lambda w: jnp.sum(native.encode(w, obs, relu=relu) * cotangent))(weights)
    xla_grads = jax.grad(lambda w: jnp.sum(xla_features(w, obs, relu) * cotangent))(weights)
    assert_grads_close(native_grads, xla_grads)


def test_tied_rows_share_the_max_pool_gradient():
    """Two identical object rows tie in the max pool: the gradient is split between them as
    jnp.max splits it, so it equals the gradient of the single-product XLA form."""
    obs = np.array(random_observations(4, 6, absent=0.0))
    obs[:, OBJECT_FEATURES:2 * OBJECT_FEATURES] = obs[:, :OBJECT_FEATURES]
    obs = jnp.asarray(obs)
    weights = random_weights(7)
    cotangent = jnp.zeros((4, native.FEATURES)).at[:, 16:32].set(1.0)  # the max pool only
    native_grads = jax.grad(lambda w: jnp.sum(native.encode(w, obs) * cotangent))(weights)
    xla_grads = jax.grad(lambda w: jnp.sum(xla_features(w, obs) * cotangent))(weights)
    assert_grads_close(native_grads[:4], xla_grads[:4], tolerance=1e-4)


def repeated_observations(count: int, seed: int, scenes: int = 5) -> np.ndarray:
    """Observations as a rollout gives them: copies of a few scenes whose blocks (rows 1-11) and
    click points repeat bit for bit, with some rows zeroed (eliminated blocks), a ball row (row
    0) at one of a few positions, and -0.0 in a few rows (equal to 0.0, but not the same bits:
    such rows are distinct rows, encoded alike)."""
    rng = np.random.default_rng(seed)
    base = np.asarray(random_observations(scenes, seed + 1, absent=0.2))
    obs = base[rng.integers(0, scenes, count)].copy()
    objects = obs[:, :MAX_OBJECTS * OBJECT_FEATURES].reshape(count, MAX_OBJECTS, OBJECT_FEATURES)
    objects[:, 1:][rng.uniform(size=(count, MAX_OBJECTS - 1)) < 0.2] = 0.0
    balls = rng.uniform(-1.0, 1.0, (7, OBJECT_FEATURES)).astype(np.float32)
    objects[:, 0] = balls[rng.integers(0, len(balls), count)]
    objects[:3, 5] = 0.0
    objects[:3, 5, 2] = -0.0  # an absent row, as in the XLA form (-0.0 != 0 is false)
    objects[3:6, 1, 4] = -0.0  # present rows that differ from rows 6-9 by the sign of a zero only
    objects[6:9, 1, 4] = 0.0
    return obs


def test_repeated_rows_are_encoded_once_with_the_features_and_gradients_of_every_row():
    obs = repeated_observations(900, 40)
    weights = random_weights(41)
    object_id, object_src, action_id, action_src, counts = (np.asarray(a) for a in native.distinct_rows(jnp.asarray(obs)))
    # The distinct rows are the distinct present rows, bit for bit, numbered in order of first occurrence.
    rows = obs[:, :MAX_OBJECTS * OBJECT_FEATURES].reshape(-1, OBJECT_FEATURES)
    present = np.any(rows != 0.0, axis=1)
    bits = rows.view(np.uint32)
    _, first = np.unique(bits[present], axis=0, return_index=True)
    assert counts[0] == len(first) < 60  # ~900 x 10 present rows
    assert np.all(object_id.reshape(-1)[~present] == -1)
    source_rows = obs.reshape(-1)[object_src[:counts[0], None] + np.arange(OBJECT_FEATURES)]
    np.testing.assert_array_equal(source_rows.view(np.uint32)[object_id.reshape(-1)[present]], bits[present])
    assert np.all(np.diff(object_src[:counts[0]]) > 0)  # first occurrences, in order
    points = obs[:, MAX_OBJECTS * OBJECT_FEATURES:]
    assert counts[1] == len(np.unique(points.view(np.uint32), axis=0)) <= 5
    np.testing.assert_array_equal(points[action_src[action_id]].view(np.uint32), points.view(np.uint32))

    obs = jnp.asarray(obs)
    np.testing.assert_allclose(native.encode(weights, obs), xla_features(weights, obs), rtol=0, atol=2e-5)
    cotangent = jnp.asarray(np.random.default_rng(42).normal(size=(900, native.FEATURES)).astype(np.float32))
    native_grads = jax.grad(lambda w: jnp.sum(native.encode(w, obs) * cotangent))(weights)
    xla_grads = jax.grad(lambda w: jnp.sum(xla_features(w, obs) * cotangent))(weights)
    assert_grads_close(native_grads, xla_grads)


def test_the_encoder_refuses_distinct_rows_out_of_range():
    """Residuals that did not come from `distinct_rows` for these observations are an error, not
    an out-of-bounds read."""
    obs = jnp.asarray(repeated_observations(40, 43))
    weights = random_weights(44)
    rows = list(native.distinct_rows(obs))
    bad_id = rows[0].at[3, 2].set(rows[4][0])  # one past the last distinct row
    with pytest.raises(Exception, match="distinct-row id out of range"):
        jax.block_until_ready(native._call_encode(False, obs, weights, (bad_id, *rows[1:])))
    bad_counts = rows[4].at[1].set(41)
    with pytest.raises(Exception, match="distinct-row counts out of range"):
        jax.block_until_ready(native._call_encode_bwd(False, obs, weights, (*rows[:4], bad_counts),
                                                      jnp.zeros((40, native.FEATURES))))


def test_vmap_over_seeds_equals_separate_calls():
    stacked = jax.tree.map(lambda *w: jnp.stack(w), random_weights(8), random_weights(9), random_weights(10))
    obs = jnp.stack([random_observations(200, s) for s in (11, 12, 13)])
    cotangent = jnp.asarray(np.random.default_rng(14).normal(size=(3, 200, native.FEATURES)).astype(np.float32))

    def loss(w, o, c):
        return jnp.sum(native.encode(w, o) * c)

    batched_features = jax.jit(jax.vmap(native.encode))(stacked, obs)
    batched_grads = jax.jit(jax.vmap(jax.grad(loss)))(stacked, obs, cotangent)
    for seed in range(3):
        weights = jax.tree.map(lambda w, seed=seed: w[seed], stacked)
        np.testing.assert_array_equal(batched_features[seed], native.encode(weights, obs[seed]))
        for a, b in zip(batched_grads, jax.grad(loss)(weights, obs[seed], cotangent[seed]), strict=True):
            np.testing.assert_array_equal(a[seed], b)


def test_any_leading_shape_and_a_single_sample():
    weights, obs = random_weights(15), random_observations(60, 16)
    flat = native.encode(weights, obs)
    np.testing.assert_array_equal(native.encode(weights, obs.reshape(3, 4, 5, OBSERVATION_SIZE)),
                                  flat.reshape(3, 4, 5, native.FEATURES))
    np.testing.assert_array_equal(native.encode(weights, obs[7]), flat[7])


def test_gradients_are_deterministic():
    weights, obs = random_weights(17), random_observations(5000, 18)  # many chunks on the thread pool
    grad = jax.jit(jax.grad(lambda w: jnp.sum(jnp.tanh(native.encode(w, obs)))))
    first, second = grad(weights), grad(weights)
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.slow
def test_towers_on_both_kernels_agree_in_value_and_gradient():
    config = PPOConfig()
    towers = {k: nw.make_networks(config, kernel=k).actor for k in ("xla", "native")}
    params = towers["xla"].init(jax.random.PRNGKey(0), jnp.zeros((1, OBSERVATION_SIZE)))
    obs = random_observations(2000, 19)  # >= ROW_BY_ROW_MIN_SAMPLES: the XLA row-by-row form
    outs = {k: t.apply(params, obs) for k, t in towers.items()}
    np.testing.assert_allclose(outs["native"], outs["xla"], rtol=0, atol=1e-5)
    grads = {k: jax.grad(lambda p, t=t: jnp.sum(t.apply(p, obs) ** 2))(params) for k, t in towers.items()}
    for a, b in zip(jax.tree.leaves(grads["native"]), jax.tree.leaves(grads["xla"]), strict=True):
        assert float(jnp.max(jnp.abs(a - b))) <= 1e-3 * float(jnp.max(jnp.abs(b))) + 1e-7


def test_kernel_choice(monkeypatch):
    wide = PPOConfig(object_hidden=64)
    monkeypatch.delenv(nk.KERNEL_ENV, raising=False)
    assert nk.choose_kernel("auto", PPOConfig()).name == "native"
    assert nk.choose_kernel("xla", PPOConfig()) is nk.XLA
    nk._WARNED.discard(("widths", (64, 16, 8, 16)))
    with pytest.warns(RuntimeWarning, match=r"encoder widths \(64, 16, 8, 16\) differ .* compiled \(32, 16, 8, 16\)"):
        assert nk.choose_kernel("auto", wide) is nk.XLA  # widths the kernel does not have: loudly
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert nk.choose_kernel("auto", wide) is nk.XLA  # once per widths
    monkeypatch.setenv(nk.KERNEL_ENV, "xla")
    assert nk.choose_kernel("auto", PPOConfig()) is nk.XLA
    assert nk.choose_kernel("native", PPOConfig()).name == "native"  # an explicit choice beats the variable
    monkeypatch.setenv(nk.KERNEL_ENV, "fast")
    with pytest.raises(nk.UnknownNetworkKernel, match="unknown network kernel 'fast'.*auto, xla, native"):
        nk.choose_kernel("auto", PPOConfig())
    with pytest.raises(nk.UnknownNetworkKernel, match=r"widths \(32, 16, 8, 16\) only, not \(64, 16, 8, 16\)"):
        nw.make_networks(wide, kernel="native")
    kernel = nk.choose_kernel("native", PPOConfig())
    assert nk.choose_kernel(kernel, wide) is kernel  # a kernel object is taken as it is


def test_the_kernel_is_chosen_once_when_the_networks_are_made(monkeypatch):
    """The environment variable is read by make_networks, never while tracing: networks made
    before it changes keep their kernel (and trace without reading it)."""
    monkeypatch.setenv(nk.KERNEL_ENV, "xla")
    on_xla = nw.make_networks(PPOConfig())
    monkeypatch.delenv(nk.KERNEL_ENV)
    on_native = nw.make_networks(PPOConfig())
    assert on_xla.kernel is nk.XLA and on_xla.actor.kernel is on_xla.critic.kernel
    assert on_native.kernel == nk.NativeKernel((nk.TANH_DENSE_BWD, nk.TANH_DENSE_BWD), whole_tower=True)
    monkeypatch.setenv(nk.KERNEL_ENV, "bogus")  # would raise if it were read now
    params = on_xla.init(jax.random.PRNGKey(0))
    obs = random_observations(8, 45)
    hlo = {name: jax.jit(n.logits).lower(params, obs).as_text() for name, n in (("xla", on_xla), ("native", on_native))}
    assert "vsfl_encode" not in hlo["xla"] and "vsfl_encode" in hlo["native"]
    assert "vsfl_tower_forward" in jax.jit(on_native.inference_logits).lower(params, obs).as_text()


def test_a_native_plan_names_what_it_leaves_to_xla():
    """MLP widths that are not multiples of 16 run on XLA: said in a warning when the kernel is
    chosen (once per MLP), never silently."""
    config = PPOConfig(mlp_hidden=(100, 64))
    nk._WARNED.discard(("plan", (100, 64), "tanh"))
    with pytest.warns(RuntimeWarning, match=r"runs MLP layer 0, the acting forward of MLP \(100, 64\) on XLA"):
        networks = nw.make_networks(config, kernel="native")
    assert networks.kernel == nk.NativeKernel((nk.XLA_LAYER, nk.DENSE_GRADS), whole_tower=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert nw.make_networks(config).kernel == networks.kernel
        assert nw.make_networks(PPOConfig(activation="relu")).kernel == nk.NativeKernel(
            (nk.DENSE_GRADS, nk.DENSE_GRADS), whole_tower=True)
    params = networks.init(jax.random.PRNGKey(1))
    obs = random_observations(50, 46)
    reference = nw.make_networks(config, kernel="xla")
    np.testing.assert_allclose(networks.logits(params, obs), reference.logits(params, obs), rtol=0, atol=1e-5)
    np.testing.assert_allclose(networks.inference_value(params, obs), reference.value(params, obs), rtol=0, atol=1e-5)


def test_native_encoders_refuse_other_widths():
    weights = list(random_weights(47))
    weights[0] = jnp.zeros((9, 64))
    with pytest.raises(ValueError, match=r"compiled widths \(32, 16, 8, 16\)"):
        native.encode(tuple(weights), random_observations(4, 48))


def test_a_library_compiled_for_other_widths_is_refused(monkeypatch):
    """The library reports the shape it was compiled for; loading one that is not
    `native.COMPILED_SHAPE` (encoders.h changed without native.WIDTHS) is a NativeEncoderError."""
    library = __import__("ctypes").cdll.LoadLibrary(str(native.build()))
    assert native._compiled_shape_problem(library) is None
    monkeypatch.setattr(native, "COMPILED_SHAPE", (12, 9, 7, 64, 16, 8, 16))
    fresh = native_build.NativeLibrary(native.SOURCES, native.COMPILE_FLAGS, {}, native.NativeEncoderError,
                                       "the native CPU network kernel", "using the XLA encoders", name="towers",
                                       check=native._compiled_shape_problem)
    with pytest.raises(native.NativeEncoderError, match=r"compiled for .* \(12, 9, 7, 32, 16, 8, 16\), but "
                                                        r"vsfl.ppo.native expects \(12, 9, 7, 64, 16, 8, 16\)"):
        fresh.require()


def test_a_missing_compiler_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setenv("VSFL_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    with pytest.raises(native.NativeEncoderError, match="cannot run the C\\+\\+ compiler .*no-such-compiler"):
        native.build()
    assert not list(tmp_path.rglob("*.so"))  # nothing half-written


# The tests that exercise every register tile of the kernel against XLA (forward, weight
# gradients, inference, dense gradients, tanh-layer backward).
TILE_TESTS = ("features_match or weight_gradients_match or tower_forward_matches or dense_grads_equal "
              "or tanh_affine_has_the_gradients or repeated_rows_are_encoded_once")


@pytest.mark.skipif(platform.machine() != "x86_64", reason="x86-64 builds")
@pytest.mark.parametrize("march,instruction_set,needs", [
    ("x86-64", "SSE/NEON (128-bit)", set()),
    ("haswell", "AVX2", {"avx2", "fma"}),
    ("skylake-avx512", "AVX-512", {"avx512f", "avx512bw", "avx512dq", "avx512vl"}),
])
@pytest.mark.slow
def test_builds_for_every_vector_width_compute_the_same_functions(march, instruction_set, needs, tmp_path):
    """The register tiles take their shapes from the target's registers (simd.h): the kernel
    built for SSE2, AVX2 and AVX-512 (where this CPU runs it) passes the XLA comparisons, and
    reports the instruction set it was built for."""
    if not needs <= native_build.cpu_flags():
        pytest.skip(f"this CPU cannot run a {instruction_set} build")
    env = {**os.environ, native_build.MARCH_ENV: march, "VSFL_CACHE_DIR": str(tmp_path)}
    report = subprocess.run([sys.executable, "-c", "from vsfl.ppo import native; print(native.instruction_set())"],
                            env=env, capture_output=True, text=True, timeout=600, check=False)
    assert report.stdout.strip() == instruction_set, report.stderr[-2000:]
    tests = subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", __file__, "-k", TILE_TESTS],
                           env=env, capture_output=True, text=True, timeout=900, check=False)
    assert tests.returncode == 0, tests.stdout[-3000:]
    summary = tests.stdout.strip().splitlines()[-1]
    assert re.fullmatch(r"\d+ passed, \d+ deselected in .*", summary), summary  # none skipped or failed
    assert int(summary.split()[0]) >= 15, summary


def test_a_bad_target_cpu_is_a_clear_error(monkeypatch):
    monkeypatch.setenv(native_build.MARCH_ENV, "haswell; rm -rf /")
    with pytest.raises(native.NativeEncoderError, match="VSFL_NATIVE_MARCH=.* is not a -march name"):
        native.build()


# --- The whole-tower forward (inference) -------------------------------------------------------

def tower_parameters(outputs: int, seed: int, activation: str = "tanh"):
    tower = dataclasses.replace(nw.make_networks(PPOConfig(activation=activation), kernel="xla").actor, outputs=outputs)
    return tower, tower.init(jax.random.PRNGKey(seed), jnp.zeros((1, OBSERVATION_SIZE)))["params"]


@pytest.mark.parametrize("outputs,activation", [(7, "tanh"), (1, "tanh"), (7, "relu")])
def test_tower_forward_matches_the_flax_tower(outputs, activation):
    tower, params = tower_parameters(outputs, 20, activation)
    # Larger weights than at initialisation, so that every layer matters to the outputs.
    params = jax.tree.map(lambda p: p * 3.0, params)
    obs = random_observations(77, 21)  # a partial tile and a partial chunk
    encoder = tuple(params[layer][name] for layer in nk.ENCODER_LAYERS for name in ("kernel", "bias"))
    mlp = tuple(params[layer][name] for layer in ("mlp_0", "mlp_1", "head") for name in ("kernel", "bias"))
    outs = native.tower_forward(encoder, mlp, obs, relu=activation == "relu")
    expected = tower.apply({"params": params}, obs)
    assert outs.shape == (77, outputs)
    np.testing.assert_allclose(outs, expected, rtol=0, atol=2e-4 * float(jnp.max(jnp.abs(expected))))


def test_inference_outputs_equal_the_trained_functions():
    networks = nw.make_networks(PPOConfig())
    params = networks.init(jax.random.PRNGKey(22))
    obs = random_observations(64, 23).reshape(8, 8, OBSERVATION_SIZE)
    np.testing.assert_allclose(networks.inference_logits(params, obs), networks.logits(params, obs), atol=1e-5)
    np.testing.assert_allclose(networks.inference_value(params, obs), networks.value(params, obs), atol=1e-5)
    # vmapped over seeds (one parameter set per seed), as the training chunk runs it.
    stacked = jax.tree.map(lambda *p: jnp.stack(p), params, networks.init(jax.random.PRNGKey(24)))
    batched = jax.vmap(networks.inference_logits, in_axes=(0, None))(stacked, obs)
    for seed in range(2):
        one = jax.tree.map(lambda p, seed=seed: p[seed], stacked)
        np.testing.assert_array_equal(batched[seed], networks.inference_logits(one, obs))


# --- Through the command line ------------------------------------------------------------------

def _python(code: str, **env):
    import os
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=300,
                          env={**os.environ, **env})


@pytest.mark.slow
def test_without_a_compiler_the_networks_fall_back_to_xla_with_one_warning(tmp_path):
    code = ("import jax.numpy as jnp; from vsfl.ppo.config import PPOConfig; from vsfl.ppo import networks; "
            "n = networks.make_networks(PPOConfig()); print(n.kernel.name); "
            "import jax; p = n.init(jax.random.PRNGKey(0)); print(n.logits(p, jnp.ones((2, 122))).shape)")
    out = _python(code, CXX=str(tmp_path / "no-cxx"), VSFL_CACHE_DIR=str(tmp_path / "cache"))
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["xla", "(2,", "7)"]
    warning = [line for line in out.stderr.splitlines() if "native CPU network kernel is unavailable" in line]
    assert len(warning) == 1 and "using the XLA encoders" in warning[0]


def test_a_bad_network_kernel_is_a_one_line_cli_error(tmp_path):
    import os
    import subprocess
    import sys

    from vsfl.generators.template import template

    (tmp_path / "levels").mkdir()
    template().save(tmp_path / "levels" / "hole_hard.json")
    out = subprocess.run([sys.executable, "-m", "vsfl.cli", "train", "--method", "dr", "--preset", "tiny",
                          "--seeds", "1", "--out", str(tmp_path / "run"), "--eval-suites", "none",
                          "--eval-levels", str(tmp_path / "levels"), "--quiet"],
                         check=False, capture_output=True, text=True, timeout=600,
                         env={**os.environ, "VSFL_NETWORK_KERNEL": "bogus"})
    assert out.returncode == 2
    errors = [line for line in out.stderr.strip().splitlines() if "error" in line or "Traceback" in line]
    assert len(errors) == 1 and errors[0].startswith("vsfl: error: ") and "unknown network kernel 'bogus'" in errors[0]
    assert out.stderr.strip().splitlines()[-1] == errors[0]  # the last line, no traceback after it


# ---- dense-layer weight gradients (vsfl_dense_grads) ----

@pytest.mark.parametrize("samples,fan_in,fan_out", [(5000, 256, 256), (4096, 144, 256), (300, 13, 80), (1, 3, 16)])
def test_dense_grads_equal_x_transpose_g_and_the_column_sums(samples, fan_in, fan_out):
    """Tiles of 6 rows x 64 columns with row and column tails, several sample chunks (5000 is two
    chunks of unequal length), one sample: against float64 products."""
    rng = np.random.default_rng(samples + fan_in)
    x = rng.normal(size=(samples, fan_in)).astype(np.float32)
    g = rng.normal(size=(samples, fan_out)).astype(np.float32)
    d_kernel, d_bias = jax.jit(native.dense_grads)(jnp.asarray(x), jnp.asarray(g))
    assert d_kernel.shape == (fan_in, fan_out) and d_bias.shape == (fan_out,)
    scale = np.sqrt(samples)  # the sums' size; float32 rounding is ~1e-7 of it per term
    np.testing.assert_allclose(d_kernel, x.astype(np.float64).T @ g.astype(np.float64), rtol=0, atol=2e-5 * scale)
    np.testing.assert_allclose(d_bias, g.astype(np.float64).sum(0), rtol=0, atol=2e-5 * scale)


def test_dense_grads_under_vmap_and_leading_dims_equal_separate_calls():
    rng = np.random.default_rng(21)
    x = jnp.asarray(rng.normal(size=(3, 2, 2100, 20)).astype(np.float32))
    g = jnp.asarray(rng.normal(size=(3, 2, 2100, 32)).astype(np.float32))
    batched = jax.jit(jax.vmap(native.dense_grads))(x, g)
    for seed in range(3):
        separate = native.dense_grads(x[seed], g[seed])
        flat = native.dense_grads(x[seed].reshape(-1, 20), g[seed].reshape(-1, 32))
        for a, b, c in zip(batched, separate, flat, strict=True):
            np.testing.assert_array_equal(a[seed], b)
            np.testing.assert_array_equal(b, c)


def test_dense_grads_are_deterministic():
    rng = np.random.default_rng(22)
    x = jnp.asarray(rng.normal(size=(9000, 64)).astype(np.float32))
    g = jnp.asarray(rng.normal(size=(9000, 48)).astype(np.float32))
    fn = jax.jit(native.dense_grads)
    for a, b in zip(fn(x, g), fn(x, g), strict=True):
        np.testing.assert_array_equal(a, b)


def test_dense_grads_refuse_shapes_they_cannot_compute():
    x, g = jnp.zeros((10, 4)), jnp.zeros((10, 24))
    with pytest.raises(ValueError, match="multiple of 16"):
        native.dense_grads(x, g)
    with pytest.raises(ValueError, match="same leading dims"):
        native.dense_grads(x, jnp.zeros((9, 32)))
    assert native.supports_dense_grads(256) and not native.supports_dense_grads(7)


def test_hidden_affine_has_the_gradients_of_a_dense_layer():
    """Value and all three gradients equal those of x @ kernel + bias differentiated by JAX, with
    leading batch dims and under vmap."""
    rng = np.random.default_rng(23)
    x = jnp.asarray(rng.normal(size=(2, 5, 600, 24)).astype(np.float32))
    kernel = jnp.asarray(rng.normal(size=(2, 24, 32)).astype(np.float32))
    bias = jnp.asarray(rng.normal(size=(2, 32)).astype(np.float32))
    weights = jnp.asarray(rng.normal(size=(5, 600, 32)).astype(np.float32))

    def loss(affine, x, kernel, bias):
        return jnp.sum(jnp.tanh(affine(x, kernel, bias)) * weights)

    plain = lambda x, k, b: jnp.dot(x, k) + b
    want = jax.vmap(jax.value_and_grad(lambda *a: loss(plain, *a), argnums=(0, 1, 2)))(x, kernel, bias)
    got = jax.vmap(jax.value_and_grad(lambda *a: loss(nk.hidden_affine, *a), argnums=(0, 1, 2)))(x, kernel, bias)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-3)


def test_native_towers_initialise_the_same_parameters_as_xla_towers():
    """The MLP layers of a native tower (parameters without flax's Dense) keep Dense's names,
    shapes, initialisers and keys."""
    dummy = jnp.zeros((1, OBSERVATION_SIZE))
    trees = [nw.make_networks(PPOConfig(), kernel=k).critic.init(jax.random.PRNGKey(4), dummy) for k in ("xla", "native")]
    assert jax.tree.structure(trees[0]) == jax.tree.structure(trees[1])
    for a, b in zip(jax.tree.leaves(trees[0]), jax.tree.leaves(trees[1]), strict=True):
        np.testing.assert_array_equal(a, b)


# ---- the fused backward of tanh(x @ kernel + bias) (vsfl_tanh_dense_bwd) ----

@pytest.mark.parametrize("samples,fan_in,fan_out", [(5000, 256, 256), (4096, 144, 256), (7, 16, 32)])
def test_tanh_affine_has_the_gradients_of_tanh_after_a_dense_layer(samples, fan_in, fan_out):
    """Row tails (7 samples, blocks of 128), column tails (144 = 2 x 64 + 16) and two sample
    chunks of unequal length (5000): all three gradients equal JAX's of jnp.tanh(x @ k + b)."""
    rng = np.random.default_rng(samples + fan_in)
    x = jnp.asarray(rng.normal(size=(samples, fan_in)).astype(np.float32))
    kernel = jnp.asarray(rng.normal(size=(fan_in, fan_out)).astype(np.float32) * 0.1)
    bias = jnp.asarray(rng.normal(size=(fan_out,)).astype(np.float32) * 0.1)
    weights = jnp.asarray(rng.normal(size=(samples, fan_out)).astype(np.float32))
    plain = jax.jit(jax.value_and_grad(lambda *a: jnp.sum(jnp.tanh(a[0] @ a[1] + a[2]) * weights), argnums=(0, 1, 2)))
    fused = jax.jit(jax.value_and_grad(lambda *a: jnp.sum(nk.tanh_affine(*a) * weights), argnums=(0, 1, 2)))
    for got, want in zip(jax.tree.leaves(fused(x, kernel, bias)), jax.tree.leaves(plain(x, kernel, bias)), strict=True):
        assert float(jnp.max(jnp.abs(got - want))) <= 1e-5 * float(jnp.max(jnp.abs(want))) + 1e-6


def test_tanh_dense_bwd_under_vmap_with_leading_dims_is_deterministic():
    rng = np.random.default_rng(31)
    x = jnp.asarray(rng.normal(size=(2, 3, 900, 32)).astype(np.float32))
    kernel = jnp.asarray(rng.normal(size=(2, 32, 48)).astype(np.float32) * 0.2)
    y = jnp.tanh(jnp.einsum("sabk,skn->sabn", x, kernel))
    g = jnp.asarray(rng.normal(size=(2, 3, 900, 48)).astype(np.float32))
    batched = jax.jit(jax.vmap(native.tanh_dense_bwd))(x, y, g, kernel)
    again = jax.jit(jax.vmap(native.tanh_dense_bwd))(x, y, g, kernel)
    for seed in range(2):
        separate = native.tanh_dense_bwd(x[seed], y[seed], g[seed], kernel[seed])
        assert separate[0].shape == (3, 900, 32)
        for a, b, c in zip(batched, separate, again, strict=True):
            np.testing.assert_array_equal(a[seed], b)
            np.testing.assert_array_equal(a, c)


def test_tanh_dense_bwd_refuses_shapes_it_cannot_compute():
    with pytest.raises(ValueError, match="multiples of 16"):
        native.tanh_dense_bwd(jnp.zeros((4, 9)), jnp.zeros((4, 16)), jnp.zeros((4, 16)), jnp.zeros((9, 16)))
    with pytest.raises(ValueError, match="same samples"):
        native.tanh_dense_bwd(jnp.zeros((4, 16)), jnp.zeros((5, 16)), jnp.zeros((5, 16)), jnp.zeros((16, 16)))
    assert native.supports_tanh_dense_bwd(144, 256) and not native.supports_tanh_dense_bwd(9, 32)
