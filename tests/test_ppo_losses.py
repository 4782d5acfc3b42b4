"""PPO losses on hand-computed values."""

import math

import jax.numpy as jnp
import pytest

from vsfl.ppo.losses import action_log_probs, entropy, ppo_loss


def test_log_probs_and_entropy_of_a_known_distribution():
    logits = jnp.log(jnp.array([[0.5, 0.25, 0.25]]))
    assert float(action_log_probs(logits, jnp.array([1]))[0]) == pytest.approx(math.log(0.25), rel=1e-6)
    expected = -(0.5 * math.log(0.5) + 2 * 0.25 * math.log(0.25))
    assert float(entropy(logits)[0]) == pytest.approx(expected, rel=1e-6)


def test_clipped_surrogate_value_and_entropy_terms():
    # Two samples, two actions, uniform new policy: new log prob = log 0.5 for both.
    logits = jnp.zeros((2, 2))
    actions = jnp.array([0, 1])
    # Old probabilities 0.25 and 0.8 -> ratios 2.0 and 0.625.
    old_log_probs = jnp.log(jnp.array([0.25, 0.8]))
    advantages = jnp.array([1.0, -2.0])
    values = jnp.array([1.0, 0.0])
    returns = jnp.array([3.0, 1.0])
    terms = ppo_loss(logits, values, actions, old_log_probs, advantages, returns, clip_coef=0.2, vf_coef=0.5,
                     ent_coef=0.01)
    # sample 0: A=1, r=2 -> max(-2, -1.2) = -1.2; sample 1: A=-2, r=0.625 -> max(1.25, 1.6) = 1.6
    assert float(terms.policy) == pytest.approx((-1.2 + 1.6) / 2, rel=1e-5)
    # value: 0.5 * mean((1-3)^2, (0-1)^2) = 0.5 * 2.5
    assert float(terms.value) == pytest.approx(1.25, rel=1e-6)
    assert float(terms.entropy) == pytest.approx(math.log(2), rel=1e-6)
    assert float(terms.total) == pytest.approx(0.2 - 0.01 * math.log(2) + 0.5 * 1.25, rel=1e-5)
    # approx KL: mean((r - 1) - log r) over r = 2, 0.625
    kl = ((2 - 1) - math.log(2) + (0.625 - 1) - math.log(0.625)) / 2
    assert float(terms.approx_kl) == pytest.approx(kl, rel=1e-5)
    assert float(terms.clip_fraction) == pytest.approx(1.0)


def test_ratio_inside_the_clip_range_is_not_clipped():
    logits = jnp.zeros((1, 2))
    terms = ppo_loss(logits, jnp.zeros(1), jnp.array([0]), jnp.log(jnp.array([0.45])), jnp.array([2.0]),
                     jnp.zeros(1), clip_coef=0.2, vf_coef=0.5, ent_coef=0.0)
    assert float(terms.policy) == pytest.approx(-2.0 * 0.5 / 0.45, rel=1e-5)
    assert float(terms.clip_fraction) == 0.0
