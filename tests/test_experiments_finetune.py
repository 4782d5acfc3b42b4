"""Fine-tuning set-up (`vsfl.experiments.finetune`) without training: the critic swap puts the
other run's critic next to this run's actor, seed by seed; lanes of a single-task run; level
specs; the errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsfl.errors import UserError
from vsfl.experiments import finetune as ft
from vsfl.experiments.presets import get_preset
from vsfl.ppo import checkpoint
from vsfl.ppo.networks import make_networks
from vsfl.ppo.runner import init_runner
from vsfl.ppo.train import TrainState

CONFIG = get_preset("tiny").ppo_config()


def fake_run(path, seeds, method):
    """A run folder with one checkpoint of freshly initialised seeds (what a training run saves)."""
    networks = make_networks(CONFIG)
    keys = jnp.stack([jax.random.PRNGKey(100 + s) for s in seeds])
    runner = jax.vmap(lambda k: init_runner(CONFIG, networks, k))(keys)
    state = TrainState(runner=runner, curriculum_state=None, key=keys)
    info = {"method": method, "seeds": seeds, "num_seeds": len(seeds), "lanes": [{"seed": s} for s in seeds]}
    checkpoint.save_checkpoint(path, 4, state, CONFIG, info)
    return runner.params


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    a = fake_run(root / "a", [0, 1], "v-sfl")
    b = fake_run(root / "b", [0, 1], "v-plr")
    c = fake_run(root / "c", [0, 1, 2], "dr")
    return root, a, b, c


@pytest.mark.slow
def test_critic_swap_keeps_the_actor_and_takes_the_other_critic(two_runs):
    root, a, b, _ = two_runs
    spec, levels = ft.resolve_spec(str(root / "a"), "handmade", 512, preset="tiny", critic_from=str(root / "b"))
    assert spec.source_method == "v-sfl" and spec.critic_method == "v-plr" and spec.seeds == [0, 1]
    assert spec.ppo.total_timesteps == 512 and levels.size == 15
    params = ft.initial_params(spec)
    for got, want in zip(jax.tree.leaves(params["actor"]), jax.tree.leaves(a["actor"])):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    for got, want in zip(jax.tree.leaves(params["critic"]), jax.tree.leaves(b["critic"])):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    # and without a swap, the source's own critic
    plain, _ = ft.resolve_spec(str(root / "a"), "handmade", 512, preset="tiny")
    for got, want in zip(jax.tree.leaves(ft.initial_params(plain)["critic"]), jax.tree.leaves(a["critic"])):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


@pytest.mark.slow
def test_a_critic_run_with_other_seeds_is_refused(two_runs):
    root, _, _, _ = two_runs
    with pytest.raises(UserError, match="has 3 seeds; the source has 2"):
        ft.resolve_spec(str(root / "a"), "handmade", 512, preset="tiny", critic_from=str(root / "c"))


@pytest.mark.slow
def test_single_task_lanes_are_seed_major_and_specs_split_on_commas(two_runs):
    root, _, _, _ = two_runs
    spec, levels = ft.resolve_spec(str(root / "a"), "procedural-shift,procedural-rotate", None, preset="tiny",
                                   mode="single")
    assert spec.level_specs == ["procedural-shift", "procedural-rotate"] and levels.size == 200
    assert levels.names[0] == "procedural-shift/procedural-shift-000"
    assert levels.names[100].startswith("procedural-rotate/")
    lanes = ft.lanes_of(spec, levels)
    assert len(lanes) == 400 and lanes[0] == {"seed": 0, "level": levels.names[0]}
    assert lanes[200] == {"seed": 1, "level": levels.names[0]}
    assert spec.ppo.total_timesteps == get_preset("tiny").finetune_steps


def test_bad_fine_tuning_arguments():
    with pytest.raises(UserError, match="--from is required"):
        ft.resolve_spec(None, "handmade", 10)
    with pytest.raises(UserError, match="unknown --mode"):
        ft.resolve_spec("scratch", "handmade", 10, mode="both")
    with pytest.raises(UserError, match="--seeds is only for --from scratch"):
        ft.resolve_spec("scratch-not", "handmade", 10, seeds=2)
    spec, _ = ft.resolve_spec("scratch", "handmade", 300, preset="tiny", seeds=3)
    assert spec.seeds == [0, 1, 2] and spec.ppo.total_timesteps == 256
