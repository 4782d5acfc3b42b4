"""CVaR evaluation (`vsfl eval --cvar`): the statistic by hand; the policy's evaluation played
one chunk at a time (for its progress bar) equals the one call bit for bit, on one device and
two, with every real (level, episode) pair reported once; and the command on a checkpoint of
freshly initialised tiny networks: per seed and for the random policy, CVaR at alpha 1 is the
mean and never exceeds it below, both bars end at their totals; a bad alpha is one line and
exit 2."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tests import cli_inprocess

from vsfl.errors import UserError
from vsfl.experiments.cvar import cvar, cvar_table
from vsfl.experiments.presets import get_preset
from vsfl.ppo import checkpoint
from vsfl.ppo.networks import make_networks
from vsfl.ppo.runner import init_runner
from vsfl.ppo.train import TrainState


def test_cvar_by_hand():
    rates = [1.0, 0.2, 0.6, 0.0, 0.8, 0.4]
    assert cvar(rates, 1.0) == pytest.approx(0.5)
    assert cvar(rates, 0.5) == pytest.approx((0.0 + 0.2 + 0.4) / 3)  # worst 3 of 6
    assert cvar(rates, 0.34) == pytest.approx(0.2)  # ceil(2.04) = 3 levels
    assert cvar(rates, 1 / 3) == pytest.approx(0.1)  # exactly 2 levels, not 3
    assert cvar(rates, 0.01) == 0.0  # at least one level
    assert cvar_table(rates, (0.5, 1.0)) == {"0.5": pytest.approx(0.2), "1.0": pytest.approx(0.5)}
    for bad in (0.0, -0.1, 1.5):
        with pytest.raises(UserError, match="alpha"):
            cvar(rates, bad)


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    path = tmp_path_factory.mktemp("cvar-run")
    config = get_preset("tiny").ppo_config()
    networks = make_networks(config)
    keys = jnp.stack([jax.random.PRNGKey(3 + s) for s in (0, 1)])
    runner = jax.vmap(lambda k: init_runner(config, networks, k))(keys)
    info = {"method": "dr", "seeds": [0, 1], "num_seeds": 2, "lanes": [{"seed": 0}, {"seed": 1}]}
    checkpoint.save_checkpoint(path, 2, TrainState(runner=runner, curriculum_state=None, key=keys), config, info)
    return path


@pytest.fixture(scope="module")
def tiny_policy():
    config = get_preset("tiny").ppo_config()
    networks = make_networks(config)
    keys = jnp.stack([jax.random.PRNGKey(3 + s) for s in (0, 1)])
    runner = jax.vmap(lambda k: init_runner(config, networks, k))(keys)
    return config, networks, runner.params


@pytest.mark.parametrize("devices", [1, 2])
def test_the_policys_evaluation_chunk_by_chunk_equals_the_one_call(tiny_policy, devices):
    from vsfl.experiments.evaluate import Evaluator
    from vsfl.experiments.testsets import level_set
    from vsfl.generators import sample_levels

    if jax.local_device_count() < devices:
        pytest.skip(f"{devices} JAX devices needed, {jax.local_device_count()} here")
    config, networks, params = tiny_policy
    drawn = sample_levels("random", 7, 13)
    test = level_set("fresh", [(f"random-{i}", lv) for i, lv in enumerate(drawn)])
    # 13 levels x 3 episodes = 39 pairs in chunks of 8: the last chunk (of each device) padded
    evaluator = Evaluator(networks, config.env_params(), [test], episodes=3, chunk_size=8, devices=devices)
    key = jax.random.PRNGKey(11)
    whole = evaluator(params, key)["fresh"]
    told: list[int] = []
    chunked = evaluator(params, key, progress=told.append)["fresh"]
    assert chunked.dtype == whole.dtype and chunked.shape == whole.shape == (2, 13)
    assert np.array_equal(chunked, whole)
    assert len(np.unique(whole)) > 1  # the rates differ between levels: the comparison can fail
    # one call per chunk index (every device's chunk of that index), each real pair told once
    assert told == ([8, 8, 8, 8, 7] if devices == 1 else [16, 15, 8]) and sum(told) == 13 * 3


def test_evaluate_cvar_reports_the_policys_episodes_with_the_same_result(tiny_checkpoint):
    from vsfl.experiments.cvar import evaluate_cvar

    kwargs = dict(levels=10, episodes=2, alphas=(0.5, 1.0), chunk_size=6)
    told: list[int] = []
    result = evaluate_cvar(tiny_checkpoint, policy_progress=told.append, **kwargs)
    assert told == [6, 6, 6, 2] and result["success"] == evaluate_cvar(tiny_checkpoint, **kwargs)["success"]


@pytest.mark.slow
def test_eval_cvar_writes_per_seed_cvar_beside_the_random_policy(tiny_checkpoint, tmp_path):
    out = tmp_path / "cvar"
    result = cli_inprocess.run("eval", tiny_checkpoint, "--cvar", "--cvar-levels", 12, "--episodes", 4,
                               "--alpha", 0.25, "--alpha", 1, "--out", out)
    assert result.code == 0, result.stderr
    data = json.loads((out / "cvar.json").read_text())
    assert data["levels"] == 12 and data["episodes"] == 4 and data["alphas"] == [0.25, 1.0]
    assert [lane["seed"] for lane in data["lanes"]] == [0, 1]
    for entry in [*data["lanes"], data["random_policy"]]:
        assert entry["cvar"]["1.0"] == pytest.approx(entry["mean"], abs=1e-6)
        assert entry["cvar"]["0.25"] <= entry["mean"] + 1e-9
    for lane, rates in zip(data["lanes"], data["success"]):
        assert len(rates) == 12 and lane["cvar"]["0.25"] == pytest.approx(cvar(rates, 0.25), abs=1e-4)
    assert data["random_policy"]["levels_played"] == 12
    assert (out / "cvar.png").stat().st_size > 5000
    assert "random policy" in result.stdout and "CVaR 0.25" in result.stdout
    # the policy's bar and the random policy's, each at its total
    bars = [line.split() for line in result.stderr.splitlines() if "48/48 episodes" in line]
    assert [words[0] for words in bars][-2:] == ["policy", "random"], result.stderr
    assert "episodes/s" in result.stderr


@pytest.mark.slow
def test_eval_cvar_refuses_a_bad_alpha_in_one_line(tiny_checkpoint, tmp_path):
    result = cli_inprocess.run("eval", tiny_checkpoint, "--cvar", "--alpha", 2, "--out", tmp_path / "x")
    assert result.code == 2 and result.stderr.strip().count("\n") == 0
    assert "alpha must be in (0, 1]" in result.stderr
    assert not (tmp_path / "x").exists()
