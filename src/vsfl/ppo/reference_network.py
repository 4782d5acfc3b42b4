"""The thesis' actor and critic (Appendix C) in plain flax: the network to read first.

One tower reads the 122-float observation as 12 object rows of 9 features and 7 action rows of
2 click coordinates:

    objects [12, 9] -> encoder 9 -> 32 -> 16, one set of weights for every row, then [sum, max]
                       over the rows that are not all zero (padding, eliminated blocks); an empty
                       scene pools to zeros                                          (2 x 16)
    actions [7, 2]  -> encoder 2 -> 8 -> 16, one set of weights for every slot, concatenated in
                       slot order (action k clicks the k-th eliminable block)          (7 x 16)
    [pooled, actions] (144) -> MLP 256 -> 256 -> head: 7 logits (actor) or 1 value (critic)

tanh after every hidden layer; orthogonal weights (gain sqrt 2, heads 0.01 actor / 1 critic) and
zero biases, as CleanRL. The towers that train (`vsfl.ppo.networks.Tower`, a subclass with the same
fields) compute this function from the same parameters (names, shapes, initialisation: one params
dict fits both), only faster: their layers run on a kernel chosen once when the networks are made
(`vsfl.ppo.network_kernel`). tests/test_ppo_reference_network.py holds them to this one.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax.numpy as jnp
import numpy as np

from vsfl.constants import MAX_OBJECTS, NUM_ACTIONS, OBJECT_FEATURES, OBSERVATION_SIZE

ACTIVATIONS = {"tanh": jnp.tanh, "relu": nn.relu}


def split_observation(obs: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """obs [..., 122] -> (objects [..., 12, 9], action positions [..., 7, 2])."""
    if obs.shape[-1] != OBSERVATION_SIZE:
        raise ValueError(f"observation must have {OBSERVATION_SIZE} floats on its last axis, got {obs.shape}")
    objects = obs[..., :MAX_OBJECTS * OBJECT_FEATURES].reshape(obs.shape[:-1] + (MAX_OBJECTS, OBJECT_FEATURES))
    return objects, obs[..., MAX_OBJECTS * OBJECT_FEATURES:].reshape(obs.shape[:-1] + (NUM_ACTIONS, 2))


def pool_present_rows(encodings: jnp.ndarray, present: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(sum, max) of `encodings` [..., rows, E] over the rows where `present` [..., rows, 1]
    holds; both zero where no row does."""
    pooled_max = jnp.max(jnp.where(present, encodings, -jnp.inf), axis=-2)
    return (jnp.sum(jnp.where(present, encodings, 0.0), axis=-2),
            jnp.where(jnp.any(present, axis=-2), pooled_max, 0.0))


class ReferenceTower(nn.Module):
    """One network of Appendix C: obs [..., 122] -> [..., outputs]."""

    outputs: int
    head_gain: float
    object_hidden: int = 32
    object_embed: int = 16
    action_hidden: int = 8
    action_embed: int = 16
    mlp_hidden: Sequence[int] = (256, 256)
    activation: str = "tanh"

    @nn.compact
    def __call__(self, obs: jnp.ndarray) -> jnp.ndarray:
        act = ACTIVATIONS[self.activation]

        def layer(width: int, name: str, gain: float = float(np.sqrt(2.0))) -> nn.Dense:
            return nn.Dense(width, kernel_init=nn.initializers.orthogonal(gain), bias_init=nn.initializers.zeros,
                            name=name)

        objects, actions = split_observation(obs)
        rows = act(layer(self.object_embed, "object_2")(act(layer(self.object_hidden, "object_1")(objects))))
        pooled_sum, pooled_max = pool_present_rows(rows, jnp.any(objects != 0.0, axis=-1, keepdims=True))
        slots = act(layer(self.action_embed, "action_2")(act(layer(self.action_hidden, "action_1")(actions))))
        x = jnp.concatenate([pooled_sum, pooled_max, slots.reshape(slots.shape[:-2] + (-1,))], axis=-1)
        for i, width in enumerate(self.mlp_hidden):
            x = act(layer(width, f"mlp_{i}")(x))
        return layer(self.outputs, "head", self.head_gain)(x)


HEADS = {"actor": {"outputs": NUM_ACTIONS, "head_gain": 0.01}, "critic": {"outputs": 1, "head_gain": 1.0}}
"""The two towers' heads: the actor's 7 logits, the critic's value."""


def tower_fields(config) -> dict:
    """The tower fields (widths, activation) of a `PPOConfig`'s network fields."""
    return dict(object_hidden=config.object_hidden, object_embed=config.object_embed,
                action_hidden=config.action_hidden, action_embed=config.action_embed,
                mlp_hidden=tuple(config.mlp_hidden), activation=config.activation)


def reference_towers(config) -> dict[str, ReferenceTower]:
    """{"actor", "critic"} of a `PPOConfig`; apply each to `params[name]` of
    `vsfl.ppo.networks.Networks.init` (the critic's output [..., 1] is the value)."""
    return {name: ReferenceTower(**head, **tower_fields(config)) for name, head in HEADS.items()}
