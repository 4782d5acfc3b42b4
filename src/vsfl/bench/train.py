"""Training-speed measurements of vsfl's PPO, per phase (`vsfl bench train`,
`vsfl.commands.bench`). Timings are medians over repeats after a warm-up (compile) call.

- rollout: `play` at Table C.1 size (64 envs x 256 steps) on the template: simulate + act,
  values and log-probs included;
- update: the 30 epochs x 4 minibatches of one iteration on a real rollout's batch, with the KL
  stop off so every epoch runs (the phase's arithmetic is then fixed: `update_flops`);
- overall: whole training iterations (rollout, GAE, scores, update with the KL stop as
  configured), agent-steps per second;
- the dense float32 matmul rate of this machine in the same process (jitted 4096x256 @
  256x256), the yardstick for the update's achieved GFLOP/s.
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp

from vsfl import native_build
from vsfl.physics import native as physics_native
from vsfl.ppo import native as network_native
from vsfl.ppo.config import PPOConfig
from vsfl.ppo.gae import gae
from vsfl.ppo.networks import dense_layer_shapes, make_networks
from vsfl.ppo.rollout import make_play
from vsfl.ppo.runner import init_runner
from vsfl.ppo.scoring import make_rollout_and_score
from vsfl.ppo.train import template_level_source
from vsfl.ppo.update import Batch, make_update


def timed(fn: Callable[[], object], repeats: int) -> list[float]:
    """Wall seconds of `repeats` calls of fn (each blocked until its outputs are ready)."""
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - started)
    return times


def matmul_gflops(repeats: int = 50, m: int = 4096, k: int = 256, n: int = 256) -> float:
    """Median GFLOP/s of a jitted float32 [m, k] @ [k, n] matmul."""
    a = jax.random.normal(jax.random.PRNGKey(0), (m, k), jnp.float32)
    b = jax.random.normal(jax.random.PRNGKey(1), (k, n), jnp.float32)
    product = jax.jit(lambda x, y: x @ y)
    jax.block_until_ready(product(a, b))
    batches = [statistics.median(timed(lambda: product(a, b), 10)) for _ in range(max(1, repeats // 10))]
    return 2.0 * m * k * n / min(batches) / 1e9


def tower_forward_flops(config: PPOConfig, outputs: int) -> float:
    """Forward FLOPs of one tower per sample (2 per multiply-add of every dense layer)."""
    shapes = dense_layer_shapes(config)
    rows, fan_in, _ = shapes[-1]
    shapes[-1] = (rows, fan_in, outputs)
    return float(sum(2 * r * i * o for r, i, o in shapes))


def tower_train_flops(config: PPOConfig, outputs: int) -> float:
    """Forward + backward FLOPs of one tower per sample: the forward, the weight gradients of
    every layer (same count) and the input gradients of every layer but the two encoders' first
    (their input is the observation, which needs no gradient)."""
    shapes = dense_layer_shapes(config)
    rows, fan_in, _ = shapes[-1]
    shapes[-1] = (rows, fan_in, outputs)
    forward = sum(2 * r * i * o for r, i, o in shapes)
    no_input_grad = {0, 2}  # object_1 and action_1
    input_grads = sum(2 * r * i * o for j, (r, i, o) in enumerate(shapes) if j not in no_input_grad)
    return float(2 * forward + input_grads)


def update_flops(config: PPOConfig) -> float:
    """Matmul FLOPs of one iteration's update with every epoch run: actor (7 outputs) and critic
    (1 output), forward + backward, over update_epochs x batch_size samples."""
    from vsfl.constants import NUM_ACTIONS

    per_sample = tower_train_flops(config, NUM_ACTIONS) + tower_train_flops(config, 1)
    return per_sample * config.batch_size * config.update_epochs


ROLLOUT_REPEATS_PER_REPEAT = 15
"""The rollout phase is timed over this many times `repeats` calls (median): one takes ~0.075 s
on the 2-core machine, where single calls vary by +-30%, and 45 calls (~3.4 s) keep a slow
stretch of the VM of a second or two from setting the median (15 calls, ~1.1 s, gave 0.102 and
0.119 s in two runs of five against ~0.075 s; the baseline's rollout is timed over ~18 s)."""


def measure_ours(config: PPOConfig | None = None, repeats: int = 3, log: Callable[[str], None] = print) -> dict:
    """Per-phase speed of vsfl's PPO at `config` (default Table C.1) on the template."""
    config = config or PPOConfig()
    networks = make_networks(config)
    env_params = config.env_params()
    runner = init_runner(config, networks, jax.random.PRNGKey(0))
    source = template_level_source()
    levels = jax.vmap(source)(jax.random.split(jax.random.PRNGKey(1), config.num_envs))

    play = jax.jit(make_play(env_params, networks, config.num_steps))
    log("ours: compiling the rollout")
    traj, last_value = jax.block_until_ready(play(runner.params, jax.random.PRNGKey(2), levels))
    keys = iter(jax.random.split(jax.random.PRNGKey(3), 1000))
    # A rollout takes ~0.1 s: time ROLLOUT_REPEATS_PER_REPEAT times as many calls as of the others.
    rollout_s = statistics.median(timed(lambda: play(runner.params, next(keys), levels),
                                        repeats * ROLLOUT_REPEATS_PER_REPEAT))

    advantages, returns = gae(traj.rewards, traj.values, traj.terminated, traj.truncated, traj.truncation_values,
                              last_value, config.gamma, config.gae_lambda)
    flat = lambda x: x.reshape((config.batch_size,) + x.shape[2:])
    batch = Batch(obs=flat(traj.obs), actions=flat(traj.actions), log_probs=flat(traj.log_probs),
                  advantages=flat(advantages), returns=flat(returns), values=flat(traj.values))
    all_epochs = config.replace(target_kl=None)
    update = jax.jit(make_update(all_epochs, networks))
    log("ours: compiling the update")
    jax.block_until_ready(update(runner, jax.random.PRNGKey(4), batch))
    update_s = statistics.median(timed(lambda: update(runner, next(keys), batch), repeats))

    rollout_and_score = make_rollout_and_score(config, env_params, networks)
    iteration = jax.jit(lambda r, k: rollout_and_score(r, k, levels, True)[::2])
    log("ours: compiling a training iteration")
    state, metrics = jax.block_until_ready(iteration(runner, jax.random.PRNGKey(5)))
    iteration_times, epochs_run = [], []
    for _ in range(repeats):
        started = time.perf_counter()
        state, metrics = jax.block_until_ready(iteration(state, next(keys)))
        iteration_times.append(time.perf_counter() - started)
        epochs_run.append(float(metrics["losses/epochs_run"]))
    iteration_s = statistics.median(iteration_times)
    flops = update_flops(config)
    return {
        "rollout_s": rollout_s,
        "rollout_steps_per_s": config.batch_size / rollout_s,
        "update_s": update_s,
        "update_flops": flops,
        "update_gflops_per_s": flops / update_s / 1e9,
        "iteration_s": iteration_s,
        "steps_per_s": config.batch_size / iteration_s,
        "epochs_run_in_iterations": epochs_run,
    }


TARGETS = {"rollout_ratio": 20.0, "update_fraction_of_matmul": 0.70, "overall_ratio": 1.5}
"""The issue's per-phase targets: rollout >= 20x the baseline's rate, update at >= 70% of the
dense matmul rate, overall >= 1.5x the baseline."""


def machine() -> dict:
    """The CPU and the instruction set each native kernel was compiled for on it."""
    return {"cpu": native_build.cpu_model(), "cores": os.cpu_count(),
            "physics_kernel": physics_native.instruction_set(), "network_kernel": network_native.instruction_set()}


def machine_load() -> tuple[float, float, float]:
    return os.getloadavg()


def run_bench_train(config: PPOConfig | None = None, repeats: int = 3, baseline_iterations: int = 3,
                    baseline_processes: int = 0, skip_baseline: bool = False,
                    log: Callable[[str], None] = print) -> dict:
    """Ours, the baseline and the matmul yardstick, measured in this one process. Returns a dict
    of the figures (see `format_report`)."""
    config = config or PPOConfig()
    load_before = machine_load()
    results: dict = {"config": config.to_dict(), "load_before": load_before, "machine": machine()}
    results["matmul_gflops_per_s"] = matmul_gflops()
    log(f"dense float32 matmul (4096x256 @ 256x256): {results['matmul_gflops_per_s']:.0f} GFLOP/s")
    results["ours"] = measure_ours(config, repeats=repeats, log=log)
    if not skip_baseline:
        results["baseline"] = measure_baseline_lazily(config, baseline_iterations, baseline_processes, log)
    results["matmul_gflops_per_s_after"] = matmul_gflops()
    results["load_after"] = machine_load()
    return results


def measure_baseline_lazily(config, iterations, processes, log):
    from vsfl.bench.sb3_iphyre import measure_baseline

    return measure_baseline(config, iterations=iterations, processes=processes, log=log)


def format_report(results: dict) -> list[str]:
    """Markdown table lines of a `run_bench_train` result."""
    ours, base = results["ours"], results.get("baseline")
    matmul = max(results["matmul_gflops_per_s"], results.get("matmul_gflops_per_s_after", 0.0))
    fraction = ours["update_gflops_per_s"] / matmul
    lines = []
    if "machine" in results:
        m = results["machine"]
        lines += [(f"Machine: {m['cpu']}, {m['cores']} cores; native kernels built for {m['physics_kernel']} "
                   f"(physics) and {m['network_kernel']} (networks)."), ""]
    lines += ["| phase | vsfl (JAX) | baseline (SB3 + iphyre) | ratio | target |", "|---|---|---|---|---|"]

    def ratio(a, b):
        return f"{a / b:.2f}x" if b else "-"

    if base:
        rollout_ratio = ratio(ours["rollout_steps_per_s"], base["rollout_steps_per_s"])
        lines.append(f"| rollout (simulate + act), steps/s | {ours['rollout_steps_per_s']:,.0f} | "
                     f"{base['rollout_steps_per_s']:,.0f} | {rollout_ratio} | >= {TARGETS['rollout_ratio']:.0f}x |")
        lines.append(f"| update per 16,384-step iteration (30 epochs), s | {ours['update_s']:.2f} | "
                     f"{base['update_s']:.2f} | {ratio(base['update_s'], ours['update_s'])} speed-up | |")
    else:
        lines.append(f"| rollout (simulate + act), steps/s | {ours['rollout_steps_per_s']:,.0f} | - | - | |")
        lines.append(f"| update per iteration (30 epochs), s | {ours['update_s']:.2f} | - | - | |")
    lines.append(f"| update FLOPs (fwd+bwd, both nets, 30 x 16,384 samples) | {ours['update_flops'] / 1e9:,.0f} GFLOP"
                 " | | | |")
    lines.append(f"| update achieved GFLOP/s vs dense matmul {matmul:.0f} GFLOP/s | {ours['update_gflops_per_s']:.0f}"
                 f" ({fraction:.0%}) | | | >= {TARGETS['update_fraction_of_matmul']:.0%} |")
    if base:
        lines.append(f"| overall training, steps/s | {ours['steps_per_s']:,.0f} | {base['steps_per_s']:,.0f} | "
                     f"{ratio(ours['steps_per_s'], base['steps_per_s'])} | >= {TARGETS['overall_ratio']}x |")
    else:
        lines.append(f"| overall training, steps/s | {ours['steps_per_s']:,.0f} | - | - | |")
    lines.append("")
    lines.append(f"Epochs run by the KL stop in the timed vsfl iterations: {ours['epochs_run_in_iterations']}. "
                 f"Load average (1, 5, 15 min) before: {tuple(round(x, 2) for x in results['load_before'])}, after: "
                 f"{tuple(round(x, 2) for x in results['load_after'])}.")
    return lines
