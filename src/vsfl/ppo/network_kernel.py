"""How the towers' layers are computed: a kernel object, chosen once when the networks are made.

`vsfl.ppo.networks.Tower` owns the parameters (those of `vsfl.ppo.reference_network`) and the
composition; its kernel (a static field) computes the layers:

- `kernel.encode(layers, obs, activation)`: the shared encoders and the pool, features [..., 144];
- `kernel.hidden(index, x, kernel, bias, activation)`: MLP layer `index`, act(x @ kernel + bias);
- `kernel.infer(tower, params, obs)`: the whole tower without gradients (acting, rollout values).

Two kernels, the same function (to float32 rounding) from the same parameters:

- `XlaKernel` (any backend, any widths): jnp operations. On batches of `ROW_BY_ROW_MIN_SAMPLES`
  samples or more (the update's minibatches) the encoders are applied row by row (12 products
  [B, 9] @ [9, 32], 7 of [B, 2] @ [2, 8]) instead of as one product over [B x 12, 9]: XLA:CPU runs
  that form of the PPO gradient step faster; on the rollout's small batches it gains nothing and
  compiles slower, so there the single product is kept.
- `NativeKernel` (`vsfl.ppo.native`, CPU, the compiled encoder widths): C++ custom calls for the
  encoders forward and backward over the distinct rows of a minibatch, the MLP layers' backward,
  and a whole-tower forward for acting (benchmarks/RESULTS.md, `vsfl bench train`). Which MLP
  layers and whether the acting forward run natively is planned from the architecture when the
  kernel is made (`NativeKernel.plan`); what the plan leaves to XLA is said in a warning then.

`choose_kernel(requested, config)` makes the choice, once: "xla", "native", "auto" (replaced by
`$VSFL_NETWORK_KERNEL` when that is set, read there and never while tracing; then "native" on the
CPU when the kernel builds and has the config's encoder widths, else "xla"), or a kernel object.
Nothing falls back silently: "auto" with widths the native kernel was not compiled for warns
(once per widths), a native kernel that cannot be built warns (once), "native" with such widths
raises `UnknownNetworkKernel`, and a native kernel that does not build raises NativeEncoderError.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from vsfl import native_build
from vsfl.constants import NUM_ACTIONS
from vsfl.errors import UserError
from vsfl.ppo import native
from vsfl.ppo.reference_network import ACTIVATIONS, pool_present_rows, split_observation

ROW_BY_ROW_MIN_SAMPLES = 1024
"""Batches of at least this many samples encode the object and action rows one at a time (see
the module docstring); smaller ones in one product. Both forms compute the same function."""

ENCODER_LAYERS = ("object_1", "object_2", "action_1", "action_2")
"""Parameter names of a tower's encoder layers, in the order `encode` takes them."""

KERNELS = ("auto", "xla", "native")
"""Names of the network kernels (see the module docstring)."""
KERNEL_ENV = "VSFL_NETWORK_KERNEL"
"""Environment variable that chooses the kernel when "auto" is asked for (read by `choose_kernel`)."""


class UnknownNetworkKernel(UserError, ValueError):
    """A network kernel name that is not one of `KERNELS`, or "native" where it cannot run."""


# --- XLA ------------------------------------------------------------------------------------------

def _affine(kernel: jnp.ndarray, bias: jnp.ndarray) -> Callable[[jnp.ndarray], jnp.ndarray]:
    """x -> x @ kernel + bias, as flax's Dense computes it."""
    return lambda x: jnp.dot(x, kernel) + bias


@dataclasses.dataclass(frozen=True)
class _Encoder:
    """Two dense layers, each followed by the activation: [..., in] -> [..., embed]."""

    act: Callable
    first: Callable[[jnp.ndarray], jnp.ndarray]
    second: Callable[[jnp.ndarray], jnp.ndarray]

    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        return self.act(self.second(self.act(self.first(x))))


def _encode_at_once(objects_encoder: _Encoder, action_encoder: _Encoder, objects, actions):
    """(sum-pooled [..., E], max-pooled [..., E], action encodings in slot order [..., 7 E]), each
    encoder applied to all rows in one product. Rows that are all zero are left out of the
    pools; a scene with none pools to zeros."""
    present = jnp.any(objects != 0.0, axis=-1, keepdims=True)  # [..., 12, 1]
    pooled_sum, pooled_max = pool_present_rows(objects_encoder(objects), present)
    a = action_encoder(actions)
    return pooled_sum, pooled_max, a.reshape(a.shape[:-2] + (a.shape[-2] * a.shape[-1],))


def _encode_row_by_row(objects_encoder: _Encoder, action_encoder: _Encoder, objects, actions):
    """The same as `_encode_at_once`, with the encoders applied to one row (slot) at a time."""
    pooled_sum, pooled_max, any_present = 0.0, -jnp.inf, False
    for row in range(objects.shape[-2]):
        features = objects[..., row, :]
        present = jnp.any(features != 0.0, axis=-1, keepdims=True)  # [..., 1]
        h = objects_encoder(features)
        pooled_sum = pooled_sum + jnp.where(present, h, 0.0)
        pooled_max = jnp.maximum(pooled_max, jnp.where(present, h, -jnp.inf))
        any_present = jnp.logical_or(any_present, present)
    pooled_max = jnp.where(any_present, pooled_max, 0.0)
    a = jnp.concatenate([action_encoder(actions[..., slot, :]) for slot in range(actions.shape[-2])], axis=-1)
    return pooled_sum, pooled_max, a


@dataclasses.dataclass(frozen=True)
class XlaKernel:
    """The towers' layers as jnp operations (any backend, any widths)."""

    name: ClassVar[str] = "xla"

    def encode(self, layers: tuple, obs: jnp.ndarray, activation: str) -> jnp.ndarray:
        """Encoder features [..., 2 E + 7 EA] of obs [..., 122]; layers: the (kernel, bias) pairs
        of `ENCODER_LAYERS`. Batches of `ROW_BY_ROW_MIN_SAMPLES` or more row by row."""
        act = ACTIVATIONS[activation]
        (object_1, object_2, action_1, action_2) = layers
        objects, actions = split_observation(obs)
        object_encoder = _Encoder(act, _affine(*object_1), _affine(*object_2))
        action_encoder = _Encoder(act, _affine(*action_1), _affine(*action_2))
        row_by_row = int(np.prod(obs.shape[:-1])) >= ROW_BY_ROW_MIN_SAMPLES
        encode = _encode_row_by_row if row_by_row else _encode_at_once
        return jnp.concatenate(encode(object_encoder, action_encoder, objects, actions), axis=-1)

    def hidden(self, index: int, x: jnp.ndarray, kernel: jnp.ndarray, bias: jnp.ndarray,
               activation: str) -> jnp.ndarray:
        """MLP layer `index`: act(x @ kernel + bias)."""
        return ACTIVATIONS[activation](_affine(kernel, bias)(x))

    def infer(self, tower, params: dict, obs: jnp.ndarray) -> jnp.ndarray:
        """tower(obs) with its gradients stopped."""
        return jax.lax.stop_gradient(tower.apply({"params": params}, obs))


XLA = XlaKernel()


# --- Native ---------------------------------------------------------------------------------------

@jax.custom_vjp
def hidden_affine(x: jnp.ndarray, kernel: jnp.ndarray, bias: jnp.ndarray) -> jnp.ndarray:
    """x [..., in] @ kernel [in, out] + bias [out] with its weight gradients from the native kernel
    (`native.dense_grads`, out a multiple of 16): the same function and gradients as flax's Dense,
    faster to differentiate over a minibatch on the CPU (benchmarks/RESULTS.md)."""
    return jnp.dot(x, kernel) + bias


def _hidden_affine_fwd(x, kernel, bias):
    return hidden_affine(x, kernel, bias), (x, kernel)


def _hidden_affine_bwd(residuals, g):
    x, kernel = residuals
    d_kernel, d_bias = native.dense_grads(x, g)
    return jnp.dot(g, kernel.T), d_kernel, d_bias


hidden_affine.defvjp(_hidden_affine_fwd, _hidden_affine_bwd)


@jax.custom_vjp
def tanh_affine(x: jnp.ndarray, kernel: jnp.ndarray, bias: jnp.ndarray) -> jnp.ndarray:
    """tanh(x @ kernel + bias) whose backward is one native call (`native.tanh_dense_bwd`: the
    pre-activation gradient formed in cache, then the weight and input gradients from it). The
    same function and gradients as tanh after flax's Dense; widths multiples of 16."""
    return jnp.tanh(jnp.dot(x, kernel) + bias)


def _tanh_affine_fwd(x, kernel, bias):
    y = tanh_affine(x, kernel, bias)
    return y, (x, y, kernel)


def _tanh_affine_bwd(residuals, g):
    x, y, kernel = residuals
    return native.tanh_dense_bwd(x, y, g, kernel)


tanh_affine.defvjp(_tanh_affine_fwd, _tanh_affine_bwd)

TANH_DENSE_BWD, DENSE_GRADS, XLA_LAYER = "tanh_dense_bwd", "dense_grads", "xla"
"""How `NativeKernel` computes an MLP layer: `tanh_affine`, act after `hidden_affine`, or XLA."""


@dataclasses.dataclass(frozen=True)
class NativeKernel:
    """The towers' layers on the native CPU kernel (`vsfl.ppo.native`), as planned for one
    architecture by `plan`: `layers[i]` says how MLP layer i runs (`TANH_DENSE_BWD`,
    `DENSE_GRADS` or `XLA_LAYER`), `whole_tower` whether `infer` is one native call."""

    layers: tuple[str, ...]
    whole_tower: bool
    name: ClassVar[str] = "native"

    @classmethod
    def plan(cls, mlp_hidden: tuple[int, ...], activation: str, outputs: tuple[int, ...]) -> NativeKernel:
        """The native kernel of towers with the compiled encoder widths, these MLP widths and
        activation and heads of these widths: each MLP layer native where its widths are
        multiples of 16, the acting forward native for two such layers and heads of at most 16."""
        layers, fan_in = [], native.FEATURES
        for width in mlp_hidden:
            if activation == "tanh" and native.supports_tanh_dense_bwd(fan_in, width):
                layers.append(TANH_DENSE_BWD)
            else:
                layers.append(DENSE_GRADS if native.supports_dense_grads(width) else XLA_LAYER)
            fan_in = width
        whole_tower = all(native.supports_tower(native.WIDTHS, tuple(mlp_hidden), n) for n in outputs)
        return cls(layers=tuple(layers), whole_tower=whole_tower)

    def on_xla(self) -> list[str]:
        """The parts of the towers this plan leaves to XLA (empty: all native)."""
        parts = [f"MLP layer {i}" for i, how in enumerate(self.layers) if how == XLA_LAYER]
        return parts + ([] if self.whole_tower else ["the acting forward"])

    def encode(self, layers: tuple, obs: jnp.ndarray, activation: str) -> jnp.ndarray:
        """As `XlaKernel.encode`, by `native.encode` (the compiled widths only: other weights raise)."""
        return native.encode(tuple(p for layer in layers for p in layer), obs, relu=activation == "relu")

    def hidden(self, index: int, x: jnp.ndarray, kernel: jnp.ndarray, bias: jnp.ndarray,
               activation: str) -> jnp.ndarray:
        """As `XlaKernel.hidden`, the way `layers[index]` says."""
        how = self.layers[index]
        if how == TANH_DENSE_BWD:
            if activation != "tanh":
                raise ValueError(f"this native kernel was planned for tanh MLP layers, not {activation}")
            return tanh_affine(x, kernel, bias)
        if how == DENSE_GRADS:
            return ACTIVATIONS[activation](hidden_affine(x, kernel, bias))
        return XLA.hidden(index, x, kernel, bias, activation)

    def infer(self, tower, params: dict, obs: jnp.ndarray) -> jnp.ndarray:
        """As `XlaKernel.infer`; one `native.tower_forward` call when `whole_tower`."""
        if not self.whole_tower:
            return XLA.infer(tower, params, obs)
        encoder = tuple(params[layer][name] for layer in ENCODER_LAYERS for name in ("kernel", "bias"))
        mlp = tuple(params[layer][name] for layer in ("mlp_0", "mlp_1", "head") for name in ("kernel", "bias"))
        return native.tower_forward(encoder, mlp, obs, relu=tower.activation == "relu")


NetworkKernel = XlaKernel | NativeKernel
"""A kernel object (what `choose_kernel` returns and `Tower.kernel` holds)."""


# --- The choice -------------------------------------------------------------------------------------

_WARNED: set[tuple] = set()


def _warn_once(key: tuple, message: str) -> None:
    if key not in _WARNED:
        _WARNED.add(key)
        warnings.warn(message, RuntimeWarning, stacklevel=3)


def encoder_widths(config) -> tuple[int, int, int, int]:
    """(object_hidden, object_embed, action_hidden, action_embed) of a `PPOConfig`."""
    return (config.object_hidden, config.object_embed, config.action_hidden, config.action_embed)


def choose_kernel(requested, config, outputs: tuple[int, ...] = (NUM_ACTIONS, 1)) -> NetworkKernel:
    """The kernel of towers with `config`'s network fields (and heads of `outputs` widths) on the
    default backend, chosen once (see the module docstring): `requested` is "auto", "xla",
    "native" or a kernel object (returned as it is)."""
    if isinstance(requested, XlaKernel | NativeKernel):
        return requested
    requested = native_build.requested_kernel(requested, KERNEL_ENV, KERNELS, UnknownNetworkKernel, "network",
                                              "make_networks(kernel=...)")
    if requested == "xla":
        return XLA
    widths = encoder_widths(config)
    if requested == "auto":
        if jax.default_backend() != "cpu":
            return XLA
        if not native.supports(widths):
            if native.available():
                _warn_once(("widths", widths),
                           f"encoder widths {widths} differ from the native network kernel's compiled {native.WIDTHS}: "
                           "these towers run on the slower XLA kernel (change native.WIDTHS and encoders.h to keep "
                           "the native kernel)")
            return XLA
        if not native.available():  # it warned, once, why
            return XLA
    else:
        if not native.supports(widths):
            raise UnknownNetworkKernel(f"the native network kernel computes encoder widths {native.WIDTHS} only, "
                                       f"not {widths}; use the xla kernel")
        native.require()
    kernel = NativeKernel.plan(tuple(config.mlp_hidden), config.activation, tuple(outputs))
    if kernel.on_xla():
        _warn_once(("plan", tuple(config.mlp_hidden), config.activation),
                   f"the native network kernel runs {', '.join(kernel.on_xla())} of MLP {tuple(config.mlp_hidden)} "
                   "on XLA (it computes MLP layers whose widths are multiples of 16, and the acting forward of "
                   "two such layers)")
    return kernel
