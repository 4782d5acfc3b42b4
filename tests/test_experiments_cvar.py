"""CVaR evaluation (`vsfl eval --cvar`): the statistic by hand, and the command on a checkpoint
of freshly initialised tiny networks: per seed and for the random policy, CVaR at alpha 1 is
the mean and never exceeds it below; a bad alpha is one line and exit 2."""

import json

import jax
import jax.numpy as jnp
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
    assert "48/48 episodes" in result.stderr and "episodes/s" in result.stderr  # the random policy's bar


@pytest.mark.slow
def test_eval_cvar_refuses_a_bad_alpha_in_one_line(tiny_checkpoint, tmp_path):
    result = cli_inprocess.run("eval", tiny_checkpoint, "--cvar", "--alpha", 2, "--out", tmp_path / "x")
    assert result.code == 2 and result.stderr.strip().count("\n") == 0
    assert "alpha must be in (0, 1]" in result.stderr
    assert not (tmp_path / "x").exists()
