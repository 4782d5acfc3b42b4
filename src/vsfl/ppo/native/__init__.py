"""The CPU kernel of the policy networks' towers, built on first use from the C++ sources in this
folder (one job each, listed in `calls.h`: SIMD helpers, encoders, distinct rows, the whole-tower
forward, dense-layer gradients, FFI bindings), compiled together into one library.

`vsfl.ppo.networks.Tower` computes its 144 encoder features (the object encoder 9 -> 32 -> 16 over
the 12 object rows, pooled as [sum, max] over the rows that are not all zero, and the action
encoder 2 -> 8 -> 16 over the 7 action rows, in slot order) two ways:

- "xla": jnp operations (any backend, any encoder widths; the reference this kernel is tested
  against);
- "native": XLA FFI custom calls for the CPU, forward and backward (`encode` has a custom VJP),
  that apply the encoders once per distinct object row and once per distinct 7-point action tuple
  of the batch (`distinct_rows`: blocks are static, so a minibatch of 4,096 rollout samples holds
  ~30,000 present object rows but only ~450 distinct ones on the template, ~3,100 under DR), on
  blocks of 16 distinct rows with one row per vector lane, pool each sample's features from the
  rows' encodings, and run on XLA's intra-op thread pool. The same function as encoding every
  row; the update's gradient step is faster with the per-row kernel than with XLA, and faster
  again with the distinct rows (figures: benchmarks/RESULTS.md).

For training, `dense_grads` computes a dense layer's weight gradients (x^T g and the column sums
of g) in one call, faster than XLA:CPU's x^T g over a minibatch of 4,096 samples
(`vsfl.ppo.network_kernel.hidden_affine` uses it for MLP layers without tanh), and
`tanh_dense_bwd` the whole backward of a tanh layer (`network_kernel.tanh_affine`, the default
MLP layers): the pre-activation gradient g (1 - y^2) is formed per block of samples in cache and
feeds the weight gradients and the input gradient (g (1 - y^2)) @ kernel^T, a little faster per
update than XLA's input-gradient product and tanh-derivative pass with `dense_grads`
(benchmarks/RESULTS.md).

For acting, `tower_forward` computes a whole tower (encoders, MLP, head) in one call, forward
only; faster than XLA at the rollout's batch of 64 (benchmarks/RESULTS.md).

The native kernel has the default encoder widths (32, 16, 8, 16) compiled in (`WIDTHS`; the
library reports the widths and observation layout it was compiled for, and loading it fails with
NativeEncoderError when they are not `COMPILED_SHAPE`); other widths use "xla", chosen once when
the networks are made (`vsfl.ppo.network_kernel`); `encode` refuses weights of other widths.

Every function composes with jit and any nesting of vmap (one set of weights per vmapped group:
several seeds run in one call); `encode` also with grad. Its gradient is deterministic (chunks of
samples are summed in a fixed order). The observation gets no gradient.

Building needs a C++17 compiler, as for `vsfl.physics.native` (`vsfl.native_build`); without one,
`available()` is False, a one-line warning says why, and "auto" chooses the XLA kernel.
"""

from __future__ import annotations

import ctypes
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from vsfl import native_build
from vsfl.constants import MAX_OBJECTS, NUM_ACTIONS, OBJECT_FEATURES, OBSERVATION_SIZE
from vsfl.native_build import NativeBuildError

SOURCES = tuple(Path(__file__).with_name(name) for name in ("encoders.cc", "distinct_rows.cc", "tower.cc", "dense.cc",
                                                            "ffi.cc"))
"""The C++ sources of the kernel (their headers, `*.h` in the same folder, are in the cache key too)."""
TARGETS = {"vsfl_distinct_rows": "VsflDistinctRows", "vsfl_encode": "VsflEncode", "vsfl_encode_bwd": "VsflEncodeBwd",
           "vsfl_tower_forward": "VsflTowerForward", "vsfl_dense_grads": "VsflDenseGrads",
           "vsfl_tanh_dense_bwd": "VsflTanhDenseBwd"}
COMPILE_FLAGS = ("-O3", "-march=native", "-std=c++17", "-shared", "-fPIC", "-fno-math-errno")
WIDTHS = (32, 16, 8, 16)
"""(object_hidden, object_embed, action_hidden, action_embed) compiled into the kernel (encoders.h)."""
FEATURES = 2 * WIDTHS[1] + NUM_ACTIONS * WIDTHS[3]
COMPILED_SHAPE = (MAX_OBJECTS, OBJECT_FEATURES, NUM_ACTIONS, *WIDTHS)
"""What the library must report it was compiled for (`VsflCompiledShape`): object rows, floats per
object row, action rows, then `WIDTHS`."""


class NativeEncoderError(NativeBuildError):
    """The native encoder kernel cannot be built or loaded (the message says why, in one line)."""


def _compiled_shape_problem(library: ctypes.CDLL) -> str | None:
    """None when the library was compiled for `COMPILED_SHAPE`, else what differs (one line)."""
    shape = (ctypes.c_int32 * len(COMPILED_SHAPE))()
    library.VsflCompiledShape(shape)
    if tuple(shape) == COMPILED_SHAPE:
        return None
    return (f"it was compiled for (object rows, features, action rows, encoder widths) {tuple(shape)}, but "
            f"vsfl.ppo.native expects {COMPILED_SHAPE}: change encoders.h and native.WIDTHS together")


_LIBRARY = native_build.NativeLibrary(SOURCES, COMPILE_FLAGS, TARGETS, NativeEncoderError,
                                      "the native CPU network kernel", "using the XLA encoders", name="towers",
                                      check=_compiled_shape_problem)
build = _LIBRARY.build
"""Compile the kernel unless the cached library exists; return its path (NativeEncoderError
names the problem otherwise)."""
available = _LIBRARY.available
"""True when the kernel is built (or builds now) and registered with XLA; else one warning."""
require = _LIBRARY.require
"""Build and register the kernel, raising NativeEncoderError if that is impossible."""
instruction_set = _LIBRARY.instruction_set
"""The vector instruction set the kernel was compiled for here ("AVX-512", "AVX2", ...)."""


def supports(widths: tuple[int, int, int, int]) -> bool:
    """Whether the kernel computes encoders of these (object_hidden, object_embed, action_hidden,
    action_embed) widths."""
    return tuple(widths) == WIDTHS


def _weight_shapes() -> tuple:
    """Shapes of the 8 encoder parameters, in `encode`'s order."""
    object_hidden, object_embed, action_hidden, action_embed = WIDTHS
    shapes = ((OBJECT_FEATURES, object_hidden), (object_hidden,), (object_hidden, object_embed), (object_embed,),
              (2, action_hidden), (action_hidden,), (action_hidden, action_embed), (action_embed,))
    return tuple(jax.ShapeDtypeStruct(shape, jnp.float32) for shape in shapes)


def distinct_rows(obs: jnp.ndarray) -> tuple:
    """The distinct-row residuals of observations [..., B, 122] (distinct_rows.h):
    (object_id [..., B, 12], object_src [..., B * 12], action_id [..., B], action_src [..., B],
    counts [..., 2]), int32. A pure function of obs: the actor's and the critic's encoders call it
    on the same minibatch, and XLA computes it once."""
    require()
    samples = obs.shape[-2]
    lead = obs.shape[:-2]
    ids = lambda *shape: jax.ShapeDtypeStruct(lead + shape, jnp.int32)
    call = jax.ffi.ffi_call("vsfl_distinct_rows", (ids(samples, MAX_OBJECTS), ids(samples * MAX_OBJECTS),
                                                   ids(samples), ids(samples), ids(2)),
                            vmap_method="broadcast_all")
    return tuple(call(jax.lax.stop_gradient(obs)))


def _call_encode(relu: bool, obs, weights, rows):
    samples = obs.shape[0]
    call = jax.ffi.ffi_call("vsfl_encode", jax.ShapeDtypeStruct((samples, FEATURES), jnp.float32),
                            vmap_method="broadcast_all")
    return call(obs, *weights, *rows, relu=np.int64(relu))


def _call_encode_bwd(relu: bool, obs, weights, rows, d_features):
    call = jax.ffi.ffi_call("vsfl_encode_bwd", _weight_shapes(), vmap_method="broadcast_all")
    return call(obs, *weights, *rows, d_features, relu=np.int64(relu))


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _encode_samples(relu: bool, obs, *weights):
    return _call_encode(relu, obs, weights, distinct_rows(obs))


def _encode_samples_fwd(relu: bool, obs, *weights):
    rows = distinct_rows(obs)
    return _call_encode(relu, obs, weights, rows), (obs, weights, rows)


def _encode_samples_bwd(relu: bool, residuals, d_features):
    obs, weights, rows = residuals
    grads = _call_encode_bwd(relu, obs, weights, rows, d_features)
    return (jnp.zeros_like(obs), *grads)


_encode_samples.defvjp(_encode_samples_fwd, _encode_samples_bwd)


def encode(weights: tuple, obs: jnp.ndarray, relu: bool = False) -> jnp.ndarray:
    """The tower's encoder features [..., 144] of observations [..., 122].

    weights: (object_1 kernel [9, 32], object_1 bias [32], object_2 kernel [32, 16], object_2 bias
    [16], action_1 kernel [2, 8], action_1 bias [8], action_2 kernel [8, 16], action_2 bias [16]),
    the flax `Dense` parameters of the tower. relu: the activation is relu (else tanh).
    Features: [sum pool 16, max pool 16, 7 action encodings x 16], as `network_kernel.XlaKernel.encode`.
    """
    if obs.shape[-1] != OBSERVATION_SIZE:
        raise ValueError(f"observation must have {OBSERVATION_SIZE} floats on its last axis, got {obs.shape}")
    shapes = tuple(tuple(np.shape(w)) for w in weights)
    if shapes != tuple(s.shape for s in _weight_shapes()):
        raise ValueError(f"the native encoders have the compiled widths {WIDTHS}: weights of shapes "
                         f"{tuple(s.shape for s in _weight_shapes())}, got {shapes}")
    require()
    lead = obs.shape[:-1]
    flat = obs.reshape((-1, OBSERVATION_SIZE)).astype(jnp.float32)
    weights = tuple(jnp.asarray(w, jnp.float32) for w in weights)
    features = _encode_samples(bool(relu), flat, *weights)
    return features.reshape(lead + (FEATURES,))


def supports_tower(widths: tuple[int, int, int, int], mlp_hidden: tuple[int, ...], outputs: int) -> bool:
    """Whether `tower_forward` computes a tower of these encoder widths, MLP widths and outputs:
    the default encoders, two hidden layers of multiples of 16, at most 16 outputs."""
    return (supports(widths) and len(mlp_hidden) == 2 and all(h % 16 == 0 and h > 0 for h in mlp_hidden)
            and 1 <= outputs <= 16)


def tower_forward(encoder_weights: tuple, mlp_weights: tuple, obs: jnp.ndarray, relu: bool = False) -> jnp.ndarray:
    """A whole tower's outputs [..., outputs] of observations [..., 122], forward only (no
    gradient: for acting and for values that are not trained through).

    encoder_weights: as for `encode`; mlp_weights: (mlp_0 kernel [144, h0], mlp_0 bias, mlp_1
    kernel [h0, h1], mlp_1 bias, head kernel [h1, outputs], head bias), flax `Dense` parameters.
    Hidden layers apply the activation; the head is linear. Composes with jit and vmap.
    """
    if obs.shape[-1] != OBSERVATION_SIZE:
        raise ValueError(f"observation must have {OBSERVATION_SIZE} floats on its last axis, got {obs.shape}")
    require()
    lead = obs.shape[:-1]
    outputs = mlp_weights[4].shape[-1]
    flat = jax.lax.stop_gradient(obs.reshape((-1, OBSERVATION_SIZE)).astype(jnp.float32))
    weights = tuple(jax.lax.stop_gradient(jnp.asarray(w, jnp.float32)) for w in (*encoder_weights, *mlp_weights))
    call = jax.ffi.ffi_call("vsfl_tower_forward", jax.ShapeDtypeStruct((flat.shape[0], outputs), jnp.float32),
                            vmap_method="broadcast_all")
    return call(flat, *weights, relu=np.int64(relu)).reshape(lead + (outputs,))


def supports_dense_grads(fan_out: int) -> bool:
    """Whether `dense_grads` computes the gradients of a layer with this many outputs (a positive
    multiple of 16)."""
    return fan_out > 0 and fan_out % 16 == 0


def dense_grads(x: jnp.ndarray, g: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The weight gradients of a dense layer y = x @ kernel + bias: (x^T g [in, out], the sum of g
    over samples [out]) for inputs x [..., in] and output gradients g [..., out] (the same leading
    dims; out a multiple of 16). Deterministic; composes with jit and vmap (one pair per group)."""
    if x.shape[:-1] != g.shape[:-1]:
        raise ValueError(f"x and g must have the same leading dims, got {x.shape} and {g.shape}")
    if not supports_dense_grads(g.shape[-1]):
        raise ValueError(f"dense_grads needs a multiple of 16 outputs, got {g.shape[-1]}")
    require()
    rows_x = x.reshape((-1, x.shape[-1])).astype(jnp.float32)
    rows_g = g.reshape((-1, g.shape[-1])).astype(jnp.float32)
    fan_in, fan_out = x.shape[-1], g.shape[-1]
    call = jax.ffi.ffi_call("vsfl_dense_grads", (jax.ShapeDtypeStruct((fan_in, fan_out), jnp.float32),
                                                 jax.ShapeDtypeStruct((fan_out,), jnp.float32)),
                            vmap_method="broadcast_all")
    return call(rows_x, rows_g)


def supports_tanh_dense_bwd(fan_in: int, fan_out: int) -> bool:
    """Whether `tanh_dense_bwd` handles a layer of these widths (positive multiples of 16)."""
    return fan_in > 0 and fan_out > 0 and fan_in % 16 == 0 and fan_out % 16 == 0


def tanh_dense_bwd(x: jnp.ndarray, y: jnp.ndarray, g: jnp.ndarray, kernel: jnp.ndarray):
    """The backward of y = tanh(x @ kernel + bias): (dx [..., in], d kernel [in, out], d bias [out])
    for inputs x [..., in], outputs y [..., out] and their gradients g [..., out], in one call that
    forms g (1 - y^2) in cache. Deterministic; composes with jit and vmap."""
    if x.shape[:-1] != y.shape[:-1] or y.shape != g.shape:
        raise ValueError(f"x, y and g must hold the same samples, got {x.shape}, {y.shape}, {g.shape}")
    if not supports_tanh_dense_bwd(x.shape[-1], y.shape[-1]):
        raise ValueError(f"tanh_dense_bwd needs widths that are multiples of 16, got {x.shape[-1]} -> {y.shape[-1]}")
    require()
    lead = x.shape[:-1]
    fan_in, fan_out = x.shape[-1], y.shape[-1]
    rows = lambda a: a.reshape((-1, a.shape[-1])).astype(jnp.float32)
    call = jax.ffi.ffi_call("vsfl_tanh_dense_bwd", (jax.ShapeDtypeStruct((int(np.prod(lead, dtype=np.int64)), fan_in), jnp.float32),
                                                    jax.ShapeDtypeStruct((fan_in, fan_out), jnp.float32),
                                                    jax.ShapeDtypeStruct((fan_out,), jnp.float32)),
                            vmap_method="broadcast_all")
    dx, d_kernel, d_bias = call(rows(x), rows(y), rows(g), jnp.asarray(kernel, jnp.float32).T)
    return dx.reshape(x.shape), d_kernel, d_bias
