"""The actor and the critic of the thesis (Appendix C) as they train: two towers of the same shape,
no shared parameters.

Read `vsfl.ppo.reference_network` first: `ReferenceTower` is the whole function in plain flax.
`Tower` (a subclass: the same fields, parameters and initialisation, so one params dict fits
both) computes the same function faster, its layers run by the kernel object in its `kernel`
field (`vsfl.ppo.network_kernel`: XLA, or the native CPU kernel), chosen once by
`make_networks(config, kernel=...)`; `Tower.__call__` only composes: parameters, encoders and
pool, MLP, head. The head is `narrow_affine` on either kernel.

Initialisation follows CleanRL: orthogonal weights, gain sqrt(2) in hidden layers, 0.01 on the
actor's head, 1 on the critic's head, zero biases.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from vsfl.constants import MAX_OBJECTS, NUM_ACTIONS, OBJECT_FEATURES, OBSERVATION_SIZE
from vsfl.ppo.network_kernel import ENCODER_LAYERS, XLA, NetworkKernel, choose_kernel
from vsfl.ppo.reference_network import HEADS, ReferenceTower, tower_fields


class _DenseParameters(nn.Module):
    """The parameters of flax's `nn.Dense(features)` with orthogonal(gain) weights and zero biases
    on `in_features` inputs (same names, shapes, initialisers and random keys), returned instead
    of applied: () -> (kernel [in_features, features], bias [features])."""

    in_features: int
    features: int
    gain: float

    @nn.compact
    def __call__(self) -> tuple[jnp.ndarray, jnp.ndarray]:
        kernel = self.param("kernel", nn.initializers.orthogonal(self.gain), (self.in_features, self.features),
                            jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32)
        return kernel, bias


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


class Tower(ReferenceTower):
    """One network of Appendix C, obs [..., 122] -> [..., outputs]: `ReferenceTower`'s function,
    fields and parameters, its layers computed by `kernel` (chosen once, by `make_networks`)."""

    kernel: NetworkKernel = XLA
    """The layers' kernel object (`vsfl.ppo.network_kernel`), a static field."""

    @nn.compact
    def __call__(self, obs: jnp.ndarray) -> jnp.ndarray:
        hidden_gain = float(np.sqrt(2.0))
        # One object encoder shared by the 12 rows, one action encoder shared by the 7 slots.
        fans = dict(object_1=(OBJECT_FEATURES, self.object_hidden), object_2=(self.object_hidden, self.object_embed),
                    action_1=(2, self.action_hidden), action_2=(self.action_hidden, self.action_embed))
        encoders = tuple(_DenseParameters(*fans[name], hidden_gain, name=name)() for name in ENCODER_LAYERS)
        x = self.kernel.encode(encoders, obs, self.activation)
        for i, width in enumerate(self.mlp_hidden):
            layer = _DenseParameters(x.shape[-1], width, hidden_gain, name=f"mlp_{i}")()
            x = self.kernel.hidden(i, x, *layer, self.activation)
        head = _DenseParameters(x.shape[-1], self.outputs, self.head_gain, name="head")()
        return narrow_affine(x, *head)


@dataclasses.dataclass(frozen=True)
class Networks:
    """The actor and the critic. Parameters are a dict {"actor": ..., "critic": ...}; the two
    never share a leaf, so one can be swapped for another run's (the critic-swap experiment)."""

    actor: Tower
    critic: Tower

    @property
    def kernel(self) -> NetworkKernel:
        """The kernel object both towers run on."""
        return self.actor.kernel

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
        return self.actor.kernel.infer(self.actor, params["actor"], obs)

    def inference_value(self, params: dict, obs: jnp.ndarray) -> jnp.ndarray:
        """`value` for rollouts and scores (values that are data, not trained through): the same
        function, not differentiable."""
        return self.critic.kernel.infer(self.critic, params["critic"], obs)[..., 0]


def make_networks(config, kernel="auto") -> Networks:
    """The actor and critic of a `PPOConfig` (only its network fields are read), on the kernel
    `network_kernel.choose_kernel(kernel, config)` picks, once, here: "auto" (then
    `$VSFL_NETWORK_KERNEL` when set), "xla", "native" or a kernel object."""
    chosen = choose_kernel(kernel, config, tuple(head["outputs"] for head in HEADS.values()))
    return Networks(**{name: Tower(kernel=chosen, **head, **tower_fields(config)) for name, head in HEADS.items()})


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
