"""`vsfl bench run`: a whole training run against its PPO updates alone and against
stable-baselines3, all measured in one process, one after the other.

1. The run: `vsfl train` at the cpu preset (method, seeds and budget as given; its default
   zero-shot evaluation, scoring, metric lines and checkpoints included) in a temporary
   folder, timed from the start of `train_run.train` to its return; its `timing.json` says where
   the time went (`vsfl.experiments.timing`).
2. Its updates alone: the same PPO update (same config and KL stop, the seeds vmapped as in the
   run) on a real rollout's batch, timed over `update_repeats` calls after a compile; the
   median times the run's training iterations is what the run's updates cost.
3. The reference: SB3 PPO with the same sizes and hyperparameters (`vsfl.bench.sb3_iphyre`) on
   vsfl's own batched env with a fresh DR level at every reset (`vsfl.bench.sb3_env`), torch on
   every core, `sb3_steps` agent-steps after a one-iteration warm-up, without evaluation.

Targets (issue "Results that show", item 2): the whole run at most 1.5x its updates alone,
evaluation at most 10% of the run, and the run's agent-steps/s (all seeds, evaluation included)
at least 1.5x SB3's.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import jax

from vsfl.bench.train import machine, machine_load, timed
from vsfl.experiments.timing import read_timing

TARGETS = {"run_over_updates": 1.5, "evaluation_share": 0.10, "over_sb3": 1.5}


def update_seconds(config, seeds: int, repeats: int = 10) -> float:
    """Median seconds of one iteration's PPO update for `seeds` vmapped learners at `config`, on
    a batch from a real rollout of the template."""
    from vsfl.ppo.gae import gae
    from vsfl.ppo.networks import make_networks
    from vsfl.ppo.rollout import make_play
    from vsfl.ppo.runner import init_runner
    from vsfl.ppo.train import template_level_source
    from vsfl.ppo.update import Batch, make_update

    networks = make_networks(config)
    runners = jax.vmap(lambda k: init_runner(config, networks, k))(jax.random.split(jax.random.PRNGKey(0), seeds))
    levels = jax.vmap(template_level_source())(jax.random.split(jax.random.PRNGKey(1), config.num_envs))
    play = make_play(config.env_params(), networks, config.num_steps)

    def batch_of(params, key):
        traj, last_value = play(params, key, levels)
        advantages, returns = gae(traj.rewards, traj.values, traj.terminated, traj.truncated,
                                  traj.truncation_values, last_value, config.gamma, config.gae_lambda)
        flat = lambda x: x.reshape((config.batch_size,) + x.shape[2:])
        return Batch(obs=flat(traj.obs), actions=flat(traj.actions), log_probs=flat(traj.log_probs),
                     advantages=flat(advantages), returns=flat(returns), values=flat(traj.values))

    keys = jax.random.split(jax.random.PRNGKey(2), seeds)
    batch = jax.block_until_ready(jax.jit(jax.vmap(batch_of))(runners.params, keys))
    update = jax.jit(jax.vmap(make_update(config, networks)))
    jax.block_until_ready(update(runners, keys, batch))
    return statistics.median(timed(lambda: update(runners, keys, batch), repeats))


def measure_run(method: str, steps: int, seeds: int, log: Callable[[str], None], keep: Path | None = None) -> dict:
    """Run `vsfl train --method METHOD --preset cpu --steps STEPS --seeds SEEDS` in a temporary
    folder (or `keep`) and return its wall time, counters and timing phases."""
    from vsfl.experiments import train_run
    from vsfl.experiments.loop import progress_of

    spec, pool = train_run.resolve_spec(method, preset="cpu", steps=steps, seeds=seeds)
    with tempfile.TemporaryDirectory(prefix="vsfl-bench-run-") as scratch:
        run_dir = Path(keep) if keep is not None else Path(scratch) / "run"
        log(f"run: {method}, cpu preset, {spec.ppo.total_timesteps:,} steps x {seeds} seeds -> {run_dir}")
        started = time.perf_counter()
        state, finished = train_run.train(spec, pool, run_dir, progress=False)
        wall = time.perf_counter() - started
        counters = progress_of(state)
        timing = read_timing(run_dir)
    return {"method": method, "seeds": seeds, "wall_s": wall, "finished": finished,
            "train_steps": sum(counters["train_steps"]), "score_steps": sum(counters["score_steps"]),
            "train_iterations": max(counters["train_iterations"]), "timing": timing,
            "config": spec.ppo.to_dict(), "eval_every": spec.eval_every, "eval_episodes": spec.eval_episodes}


def measure_sb3(config, steps: int, log: Callable[[str], None]) -> dict:
    """SB3 PPO at `config`'s sizes on vsfl's batched DR env: agent-steps/s over `steps` steps
    after one warm-up iteration."""
    from vsfl.bench.sb3_env import make_vec_env
    from vsfl.bench.sb3_iphyre import make_baseline

    model, timers = make_baseline(config, vec=make_vec_env(config.num_envs, config.env_params()))
    log(f"reference: SB3 PPO, {config.num_envs} x {config.num_steps}, {config.update_epochs} epochs, "
        f"{steps:,} steps on vsfl's DR env")
    model.learn(total_timesteps=config.batch_size)
    for values in timers.values():
        values.clear()
    started = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    elapsed = time.perf_counter() - started
    steps_run = config.batch_size * len(timers["update_s"])
    return {"steps": steps_run, "wall_s": elapsed, "steps_per_s": steps_run / elapsed,
            "rollout_s": sum(timers["rollout_s"]), "update_s": sum(timers["update_s"])}


def run_bench_run(method: str = "v-sfl", steps: int = 1_000_000, seeds: int = 3, sb3_steps: int = 200_000,
                  update_repeats: int = 10, skip_baseline: bool = False, keep: Path | None = None,
                  log: Callable[[str], None] = print) -> dict:
    """The three measurements of the module docstring, with the figures derived from them."""
    from vsfl._jax_setup import compilation_cache_dir
    from vsfl.ppo.config import PPOConfig

    cache = jax.config.jax_compilation_cache_dir
    results: dict = {"machine": machine(), "load_before": machine_load(),
                     "compilation_cache": cache or None, "cache_default": compilation_cache_dir()}
    run = measure_run(method, steps, seeds, log, keep)
    results["run"] = run
    config = PPOConfig.from_dict(run["config"])
    log("updates alone: compiling and timing the PPO update")
    update_s = update_seconds(config, seeds, update_repeats)
    results["updates"] = {"per_iteration_s": update_s, "iterations": run["train_iterations"],
                          "total_s": update_s * run["train_iterations"]}
    if not skip_baseline:
        results["sb3"] = measure_sb3(config, sb3_steps, log)
    results["load_after"] = machine_load()
    results["figures"] = figures(results)
    return results


def figures(results: dict) -> dict:
    """Ratios of a `run_bench_run` result: run / updates, evaluation share, compile share,
    agent-steps/s of the run (all seeds) and against SB3."""
    run, timing = results["run"], results["run"]["timing"] or {"seconds": {}, "counts": {}}
    seconds, counts = timing["seconds"], timing["counts"]
    wall = run["wall_s"]
    evaluation = seconds.get("evaluation", 0.0) + seconds.get("first_evaluation", 0.0)
    steady_chunk = seconds.get("chunks", 0.0) / max(counts.get("chunks", 0), 1)
    out = {"run_over_updates": wall / results["updates"]["total_s"],
           "evaluation_share": evaluation / wall,
           "checkpoint_share": seconds.get("checkpoints", 0.0) / wall,
           "start_up_s": seconds.get("setup", 0.0) + max(seconds.get("first_chunk", 0.0) - steady_chunk, 0.0),
           "run_steps_per_s": run["train_steps"] / wall}
    if "sb3" in results:
        out["over_sb3"] = out["run_steps_per_s"] / results["sb3"]["steps_per_s"]
    return out


def format_report(results: dict) -> list[str]:
    """Markdown lines of a `run_bench_run` result."""
    m, run, f = results["machine"], results["run"], results["figures"]
    seconds = (run["timing"] or {}).get("seconds", {})
    cache = results["compilation_cache"] or "off"
    machine_line = (f"Machine: {m['cpu']}, {m['cores']} cores; native kernels {m['physics_kernel']} (physics), "
                    f"{m['network_kernel']} (networks); JAX compilation cache: {cache}.")
    run_line = (f"Run: `vsfl train --method {run['method']} --preset cpu --steps {run['config']['total_timesteps']} "
                f"--seeds {run['seeds']}` (evaluation every {run['eval_every']} iterations, {run['eval_episodes']} "
                f"episodes per level): {run['train_steps']:,} training + {run['score_steps']:,} scoring "
                f"agent-steps, {run['train_iterations']} iterations per seed, {run['wall_s']:.1f} s.")
    lines = [machine_line, "", run_line, "", "| phase | s | share of the run |", "|---|---|---|"]
    for phase, value in seconds.items():
        lines.append(f"| {phase} | {value:.1f} | {value / run['wall_s']:.1%} |")
    lines += ["", "| figure | measured | reference | ratio | target |", "|---|---|---|---|---|"]
    updates = results["updates"]
    lines.append(f"| whole run vs its PPO updates alone ({updates['per_iteration_s'] * 1e3:.0f} ms x "
                 f"{updates['iterations']}) | {run['wall_s']:.1f} s | {updates['total_s']:.1f} s | "
                 f"{f['run_over_updates']:.2f}x | <= {TARGETS['run_over_updates']}x |")
    lines.append(f"| evaluation share of the run | {f['evaluation_share']:.1%} | | | <= {TARGETS['evaluation_share']:.0%} |")
    if "sb3" in results:
        sb3 = results["sb3"]
        lines.append(f"| agent-steps/s, whole run (all seeds, evaluation included) vs SB3 PPO (same sizes, "
                     f"vsfl's DR env, {sb3['steps']:,} steps, no evaluation) | {f['run_steps_per_s']:,.0f} | "
                     f"{sb3['steps_per_s']:,.0f} | {f['over_sb3']:.2f}x | >= {TARGETS['over_sb3']}x |")
    load = (f"Load average before {tuple(round(x, 2) for x in results['load_before'])}, "
            f"after {tuple(round(x, 2) for x in results['load_after'])}.")
    lines += ["", (f"Start-up (set-up and the first chunk's compile): {f['start_up_s']:.1f} s; checkpoints "
                  f"{f['checkpoint_share']:.1%}. {load}")]
    return lines


__all__ = ["TARGETS", "figures", "format_report", "run_bench_run", "update_seconds"]
