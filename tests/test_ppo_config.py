"""PPOConfig: Table C.1 defaults, bad values refused in one line, JSON round trip, and the
learning-rate schedule that reaches 0 on the run's last gradient-step slot."""

import jax.numpy as jnp
import pytest

from vsfl.errors import UserError
from vsfl.ppo.config import PPOConfig
from vsfl.ppo.runner import learning_rate_at


def test_table_c1_defaults():
    c = PPOConfig()
    assert (c.num_envs, c.num_steps, c.num_minibatches, c.update_epochs) == (64, 256, 4, 30)
    assert (c.gamma, c.gae_lambda, c.clip_coef, c.ent_coef, c.max_grad_norm, c.target_kl) == (0.99, 0.995, 0.2, 0.01,
                                                                                             0.5, 0.3)
    assert (c.reward_scale, c.frame_skip, c.action_repeat, c.adam_eps) == (0.001, 6, 4, 1e-5)
    assert c.anneal_lr and not c.normalize_advantages
    assert c.batch_size == 16384 and c.minibatch_size == 4096


@pytest.mark.parametrize("changes, message", [
    ({"num_minibatches": 3}, "divisible"),
    ({"num_envs": 0}, "num_envs"),
    ({"total_timesteps": 10}, "less than one iteration"),
    ({"total_timesteps": 2**31}, "int32 step counters"),
    ({"learning_rate": -1.0}, "learning_rate"),
    ({"activation": "gelu"}, "activation"),
    ({"gamma": 1.5}, "gamma"),
])
def test_bad_values_are_user_errors(changes, message):
    with pytest.raises(UserError, match=message) as error:
        PPOConfig().replace(**changes)
    assert "\n" not in str(error.value)


def test_unknown_fields_and_bad_json_are_user_errors():
    with pytest.raises(UserError, match="unknown"):
        PPOConfig().replace(learnin_rate=1.0)
    with pytest.raises(UserError, match="not valid JSON"):
        PPOConfig.from_json("{oops")
    with pytest.raises(UserError, match="unknown field"):
        PPOConfig.from_json('{"nope": 1}')


def test_json_round_trip():
    c = PPOConfig(learning_rate=1e-4, mlp_hidden=(128, 64), target_kl=None, total_timesteps=10**6)
    assert PPOConfig.from_json(c.to_json()) == c
    assert hash(PPOConfig.from_json(c.to_json())) == hash(c)


def test_chunks_cover_the_run():
    c = PPOConfig(total_timesteps=16384 * 23, iterations_per_chunk=10)
    assert c.num_iterations == 23 and c.chunk_lengths() == [10, 10, 3] and c.num_chunks == 3


def test_learning_rate_anneals_linearly_to_zero_over_the_slots():
    c = PPOConfig(total_timesteps=16384 * 10, learning_rate=1e-3)  # 10 iterations x 120 slots
    total = 10 * 30 * 4
    assert float(learning_rate_at(c, jnp.int32(0))) == pytest.approx(1e-3)
    assert float(learning_rate_at(c, jnp.int32(total // 2))) == pytest.approx(5e-4)
    assert float(learning_rate_at(c, jnp.int32(total - 1))) == pytest.approx(1e-3 / total)
    assert float(learning_rate_at(c, jnp.int32(total))) == 0.0
    assert float(learning_rate_at(c.replace(anneal_lr=False), jnp.int32(total - 1))) == pytest.approx(1e-3)
