"""End to end on the real env: a tiny PPO run (`make_train` through the loop of `vsfl train`,
`run_loop`) learns a trivial level, and its policy rebuilds from the checkpoint alone. (The
loop's exact resume is tested in test_experiments_loop.py and, on real runs, in
test_cli_learning.py.)"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsfl.errors import UserError
from vsfl.experiments.loop import METRICS_FILE, Program, run_loop
from vsfl.game import env
from vsfl.game.level import Level
from vsfl.game.level_arrays import from_level
from vsfl.ppo import checkpoint
from vsfl.ppo.config import PPOConfig
from vsfl.ppo.scoring import make_evaluate
from vsfl.ppo.train import constant_level_source, make_train, seed_keys

# One eliminable block right under the ball: clicking it (action 1) at once solves in 3
# decisions (1.1 s); never clicking times out at 15 s. Actions 2-6 click nothing.
TRIVIAL = Level(blocks=(((250.0, 560.0), (350.0, 560.0)),), balls=((300.0, 540.0, 10.0),), eli=(1, 0),
                dynamic=(0, 1))

CONFIG = PPOConfig(num_envs=16, num_steps=64, num_minibatches=2, update_epochs=4, learning_rate=1e-3,
                   total_timesteps=16 * 64 * 12, iterations_per_chunk=6)


@pytest.fixture(scope="module")
def trainer():
    return make_train(CONFIG, level_source=constant_level_source(TRIVIAL))


@pytest.fixture(scope="module")
def uninterrupted(trainer, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("full")
    program = Program.from_train(trainer, [{"seed": 3}], lambda: trainer.init_lanes(seed_keys([3])))
    state, finished = run_loop(program, run_dir, progress=False, run_info={"seeds": [3]})
    assert finished
    return run_dir, state


@pytest.mark.slow
def test_tiny_run_learns_to_click_at_once(trainer, uninterrupted):
    run_dir, state = uninterrupted
    lines = [json.loads(line) for line in (run_dir / METRICS_FILE).read_text().splitlines()]
    assert [line["iteration"] for line in lines] == list(range(1, 13))
    # A uniformly random policy clicks the block after ~7 decisions on average (p = 1/7 per
    # decision) and then needs 3 more: ~9.5 decisions per episode. Acting at once takes 3.
    first, last = lines[0]["charts/episode_length"], lines[-1]["charts/episode_length"]
    assert first > 6.0
    assert last < 4.5
    params = jax.tree.map(lambda x: x[0], state.runner.params)
    level = jax.tree.map(lambda x: x[None], from_level(TRIVIAL))
    obs, _ = env.reset_to_level(None, from_level(TRIVIAL), CONFIG.env_params())
    probs = jax.nn.softmax(trainer.networks.logits(params, obs))
    assert float(probs[1]) > 0.35  # random: 1/7
    evaluate = jax.jit(make_evaluate(CONFIG.env_params(), trainer.networks, greedy=True), static_argnums=3)
    assert float(evaluate(params, jax.random.PRNGKey(0), level, 1)[0]) == 1.0
    assert int(state.runner.train_steps[0]) == CONFIG.total_timesteps
    assert int(state.runner.score_steps[0]) == 0


@pytest.mark.slow
def test_policy_rebuilds_from_the_checkpoint_alone(uninterrupted):
    run_dir, state = uninterrupted
    config, networks, params, info = checkpoint.load_policy(run_dir)
    assert config == CONFIG and info["seeds"] == [3]
    obs = jnp.zeros((1, 122)).at[0, 0].set(0.5)
    expected = make_train(CONFIG).networks.logits(jax.tree.map(lambda x: x[0], state.runner.params), obs)
    got = networks.logits(jax.tree.map(lambda x: jnp.asarray(x)[0], params), obs)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(expected))


def test_missing_checkpoint_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="no checkpoint"):
        checkpoint.load_policy(tmp_path / "nowhere")
    with pytest.raises(UserError, match="no checkpoint"):
        checkpoint.load_policy(tmp_path)
