"""The actor and the critic of the thesis (Appendix C): two towers of the same shape, no shared
parameters.

A tower reads the 122-float observation as 12 object rows of 9 features and 7 action rows of
2 click coordinates (`vsfl.constants`):

    objects [12, 9] -> per-object encoder 9 -> 32 -> 16 (one set of weights for every row)
                    -> pooled over the rows: [sum, max] of the encodings of the rows that are
                       not all zero (padding and eliminated objects are zero rows), 2 x 16;
                       an empty scene pools to zeros
    actions [7, 2]  -> per-action encoder 2 -> 8 -> 16 (one set of weights for every action),
                       the 7 encodings concatenated in action order, 7 x 16
    [pooled, actions] (144) -> MLP 256 -> 256 -> head (actor: 7 logits; critic: 1 value)

Sum and max pooling make the tower invariant to the order of the object rows (the thesis asks
that block order not matter); sum keeps how many objects there are and how much of each feature,
max keeps the extreme ones. Action encodings are concatenated, not pooled, because action k
clicks the k-th eliminable block: the logits must know which slot is which.

The two shared encoders are computed by one of two kernels (`Tower.kernel`, or the environment
variable `VSFL_NETWORK_KERNEL` when that is "auto"):

- "native" (`vsfl.ppo.native`): C++ custom calls for the CPU, forward and backward, that skip the
  absent object rows and, in training, encode each distinct row of a minibatch once (blocks are
  static, so rows repeat). "auto" picks it on the CPU when it builds and the encoder widths are
  the default (32, 16, 8, 16). It makes the update's gradient step faster
  (benchmarks/RESULTS.md, `vsfl bench train`).
- "xla": jnp operations. On batches of `ROW_BY_ROW_MIN_SAMPLES` samples or more (the update's
  minibatches) the encoders are applied row by row (12 products [B, 9] @ [9, 32], 7 of
  [B, 2] @ [2, 8]) instead of as one product over [B x 12, 9]: XLA:CPU runs that form of the PPO
  gradient step faster; on the rollout's small batches it gains nothing and compiles slower,
  so there the single product is kept.

Every form computes the same function (to float32 rounding) from the same parameters, which keep
flax `Dense`'s names, shapes and initialisation, so checkpoints do not depend on the kernel.

Initialisation follows CleanRL: orthogonal weights, gain sqrt(2) in hidden layers, 0.01 on the
actor's head, 1 on the critic's head, zero biases.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from vsfl import native_build
from vsfl.constants import MAX_OBJECTS, NUM_ACTIONS, OBJECT_FEATURES, OBSERVATION_SIZE
from vsfl.errors import UserError
from vsfl.ppo import native

OBJECT_PART = MAX_OBJECTS * OBJECT_FEATURES
"""Observation floats that describe objects (12 x 9 = 108); the rest are action positions."""

ROW_BY_ROW_MIN_SAMPLES = 1024
"""Batches of at least this many samples encode the object and action rows one at a time (see
the module docstring); smaller ones in one product. Both forms compute the same function."""

_ACTIVATIONS = {"tanh": jnp.tanh, "relu": nn.relu}

ENCODER_LAYERS = ("object_1", "object_2", "action_1", "action_2")
"""Parameter names of a tower's encoder layers, in the order `vsfl.ppo.native` takes them."""

KERNELS = ("auto", "xla", "native")
"""Names of the encoder kernels (see the module docstring)."""
KERNEL_ENV = "VSFL_NETWORK_KERNEL"
"""Environment variable that chooses the kernel of towers whose `kernel` is "auto"."""


class UnknownNetworkKernel(UserError, ValueError):
    """A network kernel name that is not one of `KERNELS`, or "native" where it cannot run."""


_WARNED_WIDTHS: set[tuple[int, ...]] = set()


def _warn_unsupported_widths(widths: tuple[int, ...]) -> None:
    if widths in _WARNED_WIDTHS or not native.available():
        return
    _WARNED_WIDTHS.add(widths)
    warnings.warn(f"encoder widths {widths} differ from the native network kernel's compiled {native.WIDTHS}: "
                  "these towers run on the slower XLA encoders (change native.WIDTHS and towers.cc to keep "
                  "the native kernel)", RuntimeWarning, stacklevel=3)


def resolve_kernel(requested: str, widths: tuple[int, int, int, int]) -> str:
    """The kernel ("xla" or "native") that computes encoders of these widths (object_hidden,
    object_embed, action_hidden, action_embed) on the default backend.

    "auto" is replaced by `$VSFL_NETWORK_KERNEL` when set, then means "native" on the CPU when the
    native kernel builds and supports the widths, else "xla"; on a CPU whose native kernel builds,
    widths other than the compiled ones fall back with a warning (once per widths), never
    silently. "native" where it cannot run raises UnknownNetworkKernel (or NativeEncoderError
    when it does not build)."""
    requested = native_build.requested_kernel(requested, KERNEL_ENV, KERNELS, UnknownNetworkKernel, "network",
                                              "Tower.kernel")
    if requested == "auto":
        if jax.default_backend() != "cpu":
            return "xla"
        if not native.supports(widths):
            _warn_unsupported_widths(tuple(widths))
            return "xla"
        return "native" if native.available() else "xla"
    if requested == "native":
        if not native.supports(widths):
            raise UnknownNetworkKernel(f"the native network kernel computes encoder widths {native.WIDTHS} only, "
                                       f"not {tuple(widths)}; use the xla kernel")
        native.require()
    return requested


def _dense(features: int, gain: float, name: str) -> nn.Dense:
    return nn.Dense(features, kernel_init=nn.initializers.orthogonal(gain), bias_init=nn.initializers.zeros,
                    name=name)


class _DenseParameters(nn.Module):
    """The parameters of `_dense(features, gain)` on `in_features` inputs (same names, shapes,
    initialisers and random keys as flax's Dense), returned instead of applied:
    () -> (kernel [in_features, features], bias [features])."""

    in_features: int
    features: int
    gain: float

    @nn.compact
    def __call__(self) -> tuple[jnp.ndarray, jnp.ndarray]:
        kernel = self.param("kernel", nn.initializers.orthogonal(self.gain), (self.in_features, self.features),
                            jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32)
        return kernel, bias


def _affine(kernel: jnp.ndarray, bias: jnp.ndarray) -> Callable[[jnp.ndarray], jnp.ndarray]:
    """x -> x @ kernel + bias, as flax's Dense computes it."""
    return lambda x: jnp.dot(x, kernel) + bias


@jax.custom_vjp
def narrow_affine(x: jnp.ndarray, kernel: jnp.ndarray, bias: jnp.ndarray) -> jnp.ndarray:
    """x [..., in] @ kernel [in, out] + bias [out], for a layer with few outputs (the heads).

    The same function and gradients as flax's Dense; only the kernel's gradient is computed as
    (g^T x)^T with the transpose kept out of the product (an optimisation barrier): XLA:CPU runs
    x^T g with 7 or 1 output columns ~6x slower than g^T x (benchmarks/RESULTS.md)."""
    return jnp.dot(x, kernel) + bias


def _narrow_affine_fwd(x, kernel, bias):
    return narrow_affine(x, kernel, bias), (x, kernel)


def _narrow_affine_bwd(residuals, g):
    x, kernel = residuals
    rows_x, rows_g = x.reshape(-1, x.shape[-1]), g.reshape(-1, g.shape[-1])
    d_kernel = jax.lax.optimization_barrier(rows_g.T @ rows_x).T
    return jnp.dot(g, kernel.T), d_kernel, jnp.sum(rows_g, axis=0)


narrow_affine.defvjp(_narrow_affine_fwd, _narrow_affine_bwd)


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


def split_observation(obs: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """obs [..., 122] -> (objects [..., 12, 9], action positions [..., 7, 2])."""
    if obs.shape[-1] != OBSERVATION_SIZE:
        raise ValueError(f"observation must have {OBSERVATION_SIZE} floats on its last axis, got {obs.shape}")
    lead = obs.shape[:-1]
    objects = obs[..., :OBJECT_PART].reshape(lead + (MAX_OBJECTS, OBJECT_FEATURES))
    actions = obs[..., OBJECT_PART:].reshape(lead + (NUM_ACTIONS, 2))
    return objects, actions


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
    h = objects_encoder(objects)
    pooled_sum = jnp.sum(jnp.where(present, h, 0.0), axis=-2)
    pooled_max = jnp.max(jnp.where(present, h, -jnp.inf), axis=-2)
    pooled_max = jnp.where(jnp.any(present, axis=-2), pooled_max, 0.0)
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


class Tower(nn.Module):
    """One network of Appendix C: obs [..., 122] -> [..., outputs]."""

    outputs: int
    head_gain: float
    object_hidden: int = 32
    object_embed: int = 16
    action_hidden: int = 8
    action_embed: int = 16
    mlp_hidden: Sequence[int] = (256, 256)
    activation: str = "tanh"
    kernel: str = "auto"
    """Encoder kernel: "auto", "xla" or "native" (see the module docstring)."""

    @nn.compact
    def __call__(self, obs: jnp.ndarray) -> jnp.ndarray:
        act = _ACTIVATIONS[self.activation]
        hidden_gain = float(np.sqrt(2.0))

        # One object encoder shared by the 12 rows, one action encoder shared by the 7 slots.
        object_1 = _DenseParameters(OBJECT_FEATURES, self.object_hidden, hidden_gain, name="object_1")()
        object_2 = _DenseParameters(self.object_hidden, self.object_embed, hidden_gain, name="object_2")()
        action_1 = _DenseParameters(2, self.action_hidden, hidden_gain, name="action_1")()
        action_2 = _DenseParameters(self.action_hidden, self.action_embed, hidden_gain, name="action_2")()
        widths = (self.object_hidden, self.object_embed, self.action_hidden, self.action_embed)
        kernel = resolve_kernel(self.kernel, widths)
        if kernel == "native":
            x = native.encode((*object_1, *object_2, *action_1, *action_2), obs, relu=self.activation == "relu")
        else:
            objects, actions = split_observation(obs)
            object_encoder = _Encoder(act, _affine(*object_1), _affine(*object_2))
            action_encoder = _Encoder(act, _affine(*action_1), _affine(*action_2))
            row_by_row = int(np.prod(obs.shape[:-1])) >= ROW_BY_ROW_MIN_SAMPLES
            encode = _encode_row_by_row if row_by_row else _encode_at_once
            pooled_sum, pooled_max, a = encode(object_encoder, action_encoder, objects, actions)
            x = jnp.concatenate([pooled_sum, pooled_max, a], axis=-1)

        for i, width in enumerate(self.mlp_hidden):
            if kernel == "native" and native.supports_dense_grads(width):
                layer = _DenseParameters(x.shape[-1], width, hidden_gain, name=f"mlp_{i}")()
                fused = self.activation == "tanh" and native.supports_tanh_dense_bwd(x.shape[-1], width)
                x = tanh_affine(x, *layer) if fused else act(hidden_affine(x, *layer))
            else:
                x = act(_dense(width, hidden_gain, f"mlp_{i}")(x))
        head = _DenseParameters(x.shape[-1], self.outputs, self.head_gain, name="head")()
        return narrow_affine(x, *head)


@dataclasses.dataclass(frozen=True)
class Networks:
    """The actor and the critic. Parameters are a dict {"actor": ..., "critic": ...}; the two
    never share a leaf, so one can be swapped for another run's (the critic-swap experiment)."""

    actor: Tower
    critic: Tower

    def init(self, key: jax.Array) -> dict:
        """Fresh parameters {"actor", "critic"}."""
        actor_key, critic_key = jax.random.split(key)
        dummy = jnp.zeros((1, OBSERVATION_SIZE), jnp.float32)
        return {"actor": self.actor.init(actor_key, dummy)["params"],
                "critic": self.critic.init(critic_key, dummy)["params"]}

    def logits(self, params: dict, obs: jnp.ndarray) -> jnp.ndarray:
        """obs [..., 122] -> action logits [..., 7]."""
        return self.actor.apply({"params": params["actor"]}, obs)

    def value(self, params: dict, obs: jnp.ndarray) -> jnp.ndarray:
        """obs [..., 122] -> state value [...] (in scaled reward units)."""
        return self.critic.apply({"params": params["critic"]}, obs)[..., 0]

    def inference_logits(self, params: dict, obs: jnp.ndarray) -> jnp.ndarray:
        """`logits` for acting: the same function, not differentiable (no gradient flows to
        params or obs). With the native kernel the whole tower is one custom call."""
        return _infer(self.actor, params["actor"], obs)

    def inference_value(self, params: dict, obs: jnp.ndarray) -> jnp.ndarray:
        """`value` for rollouts and scores (values that are data, not trained through): the same
        function, not differentiable."""
        return _infer(self.critic, params["critic"], obs)[..., 0]


def _infer(tower: Tower, params: dict, obs: jnp.ndarray) -> jnp.ndarray:
    """tower(obs) without gradients: the native whole-tower forward when the tower's kernel
    resolves to native and its shape is one `native.tower_forward` computes, else the tower."""
    widths = (tower.object_hidden, tower.object_embed, tower.action_hidden, tower.action_embed)
    if (resolve_kernel(tower.kernel, widths) == "native"
            and native.supports_tower(widths, tuple(tower.mlp_hidden), tower.outputs)):
        encoder = tuple(params[layer][name] for layer in ENCODER_LAYERS for name in ("kernel", "bias"))
        mlp = tuple(params[layer][name] for layer in ("mlp_0", "mlp_1", "head") for name in ("kernel", "bias"))
        return native.tower_forward(encoder, mlp, obs, relu=tower.activation == "relu")
    return jax.lax.stop_gradient(tower.apply({"params": params}, obs))


def make_networks(config) -> Networks:
    """The actor and critic of a `PPOConfig` (only its network fields are read)."""
    shape = dict(object_hidden=config.object_hidden, object_embed=config.object_embed,
                 action_hidden=config.action_hidden, action_embed=config.action_embed,
                 mlp_hidden=tuple(config.mlp_hidden), activation=config.activation)
    return Networks(actor=Tower(outputs=NUM_ACTIONS, head_gain=0.01, **shape),
                    critic=Tower(outputs=1, head_gain=1.0, **shape))


def dense_layer_shapes(config) -> list[tuple[int, int, int]]:
    """(rows per sample, fan_in, fan_out) of every dense layer of ONE tower, in order; the FLOP
    count of the benchmark is built from it (a layer costs 2 x rows x fan_in x fan_out FLOPs
    forward per sample). The head is listed with the actor's 7 outputs."""
    widths = [config.object_embed * 2 + NUM_ACTIONS * config.action_embed, *config.mlp_hidden]
    shapes = [(MAX_OBJECTS, OBJECT_FEATURES, config.object_hidden),
              (MAX_OBJECTS, config.object_hidden, config.object_embed),
              (NUM_ACTIONS, 2, config.action_hidden),
              (NUM_ACTIONS, config.action_hidden, config.action_embed)]
    shapes += [(1, widths[i], widths[i + 1]) for i in range(len(widths) - 1)]
    shapes.append((1, widths[-1], NUM_ACTIONS))
    return shapes
