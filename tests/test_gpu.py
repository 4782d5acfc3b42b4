"""Checks that need a GPU JAX backend (marker `gpu`; `benchmarks/gpu_check.sh` runs them first).
On a CPU-only machine every test here is skipped, with the reason.

- the native CPU kernels are off by themselves: "auto" resolves to the XLA kernels and the
  traced env step and networks call no custom call;
- the physics plays as on the CPU: every known solving plan of the handmade suite (each
  confirmed on the JAX game and on pymunk, `handmade.headroom.json`) solves on the GPU;
- a PPO update on the GPU equals the CPU's to float32 tolerance (same batch, same parameters,
  "highest" matmul precision: no TF32);
- a tiny run on the GPU learns the trivial level as test_ppo_train's does on the CPU;
- the grid: each lane of a DR + SFL grid equals its run alone on the GPU (to float tolerance:
  GPU reductions need not be bit-reproducible).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytestmark = [pytest.mark.gpu,
              pytest.mark.skipif(jax.default_backend() == "cpu",
                                 reason="needs a GPU JAX backend (this process computes on the CPU; "
                                        "benchmarks/gpu_check.sh runs these on a GPU)")]


def test_the_native_cpu_kernels_are_off_and_the_xla_kernels_run(monkeypatch):
    from test_accelerator_kernels import traced_targets

    from vsfl.physics import jax_sim
    from vsfl.ppo import network_kernel
    from vsfl.ppo.config import PPOConfig

    monkeypatch.delenv(jax_sim.KERNEL_ENV, raising=False)
    monkeypatch.delenv(network_kernel.KERNEL_ENV, raising=False)
    assert jax_sim.resolve_kernel("auto") == "xla"
    assert network_kernel.choose_kernel("auto", PPOConfig()) is network_kernel.XLA
    assert traced_targets() == (set(), set())


def test_every_known_plan_of_the_handmade_suite_solves_on_the_gpu():
    from vsfl.experiments.headroom import headroom_path, read
    from vsfl.experiments.testsets import load_level_set
    from vsfl.game.plans import simulate_plans_jax

    suite = load_level_set("handmade")
    data = read(headroom_path("handmade"))
    plans = {entry["name"]: entry["plan"] for entry in data["levels"] if entry["solvable"] == "yes"}
    names = [n for n in suite.names if n in plans]
    assert len(names) == suite.size  # every handmade level is known solvable
    levels = [suite.levels[suite.names.index(n)] for n in names]
    results = simulate_plans_jax(levels, [plans[n] for n in names])
    assert [r.solved for r in results] == [True] * len(names)


def test_a_ppo_update_on_the_gpu_equals_the_cpus():
    from vsfl.ppo.config import PPOConfig
    from vsfl.ppo.networks import make_networks
    from vsfl.ppo.runner import init_runner
    from vsfl.ppo.update import Batch, make_update

    config = PPOConfig(num_envs=8, num_steps=32, num_minibatches=2, update_epochs=2, target_kl=None)
    networks = make_networks(config)
    n = config.batch_size
    keys = jax.random.split(jax.random.PRNGKey(0), 5)
    obs = jax.random.uniform(keys[0], (n, 122), minval=-1.0, maxval=1.0)
    batch = Batch(obs=obs, actions=jax.random.randint(keys[1], (n,), 0, 7),
                  log_probs=jnp.full((n,), -np.log(7.0), jnp.float32),
                  advantages=jax.random.normal(keys[2], (n,)), returns=jax.random.normal(keys[3], (n,)),
                  values=jnp.zeros((n,)))
    update = make_update(config, networks)

    def run(device):
        with jax.default_device(device), jax.default_matmul_precision("highest"):
            runner = init_runner(config, networks, jax.random.PRNGKey(1))
            on = jax.device_put((runner, batch), device)
            return jax.device_get(jax.jit(update)(on[0], keys[4], on[1]))

    gpu, cpu = run(jax.devices()[0]), run(jax.devices("cpu")[0])
    for a, b in zip(jax.tree.leaves(gpu), jax.tree.leaves(cpu), strict=True):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=1e-4, atol=1e-6)


def test_a_tiny_run_learns_to_click_at_once_on_the_gpu(tmp_path):
    import json

    from test_ppo_train import CONFIG, TRIVIAL

    from vsfl.experiments.loop import METRICS_FILE, Program, run_loop
    from vsfl.game import env
    from vsfl.game.level_arrays import from_level
    from vsfl.ppo.train import constant_level_source, make_train, seed_keys

    trainer = make_train(CONFIG, level_source=constant_level_source(TRIVIAL))
    program = Program.from_train(trainer, [{"seed": 3}], lambda: trainer.init_lanes(seed_keys([3])))
    state, finished = run_loop(program, tmp_path, progress=False)
    assert finished
    lines = [json.loads(line) for line in (tmp_path / METRICS_FILE).read_text().splitlines()]
    assert lines[0]["charts/episode_length"] > 6.0 and lines[-1]["charts/episode_length"] < 4.5
    params = jax.tree.map(lambda x: x[0], state.runner.params)
    obs, _ = env.reset_to_level(None, from_level(TRIVIAL), CONFIG.env_params())
    assert float(jax.nn.softmax(trainer.networks.logits(params, obs))[1]) > 0.35
    assert int(state.runner.train_steps[0]) == CONFIG.total_timesteps


def test_each_lane_of_a_grid_equals_its_run_alone_on_the_gpu(tmp_path):
    from vsfl.experiments import train_run

    def request(method, folder):
        spec, pool = train_run.resolve_spec(method, preset="tiny", seeds=2, eval_suites=[])
        return train_run.RunRequest(spec, pool, tmp_path / folder)

    together = train_run.train_all([request("dr", "grid-dr"), request("sfl", "grid-sfl")], progress=False)
    alone = train_run.train_all([request("dr", "dr")], progress=False)
    for a, b in zip(jax.tree.leaves(together[0][0]), jax.tree.leaves(alone[0][0]), strict=True):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=1e-5, atol=1e-6)
