"""Training agent-steps/s against the number of lanes (`vsfl bench lanes`): L seeds of one method
vmapped in the very chunk program `vsfl train --method M --seeds L` runs (`loop.chunk_function`
of `train_run.make_program`), at a preset's sizes (default `paper`: Table C.1, 64 envs x 256
steps, 30 epochs), on whatever JAX backend the process has (a GPU where there is one).

For each L: the first chunk (it compiles), then `chunks` timed chunks; the rate is the training
agent-steps of all lanes (`runner.train_steps`, scoring steps not counted) over the timed chunks'
wall time. From the largest L's rate it projects the thesis' grid: 8 methods x 3 seeds x 30 M
training steps = 720 M agent-steps (a lower bound on its time: PLR⊥, ACCEL and SFL-family
methods also spend steps on scoring, and evaluation is left out).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

THESIS_GRID_STEPS = 8 * 3 * 30_000_000
"""The thesis' comparison: 8 methods x 3 seeds x 30 M training agent-steps."""
GOAL_STEPS_PER_S = 300_000
"""Issue 16's goal for 24 lanes on one H100 (the thesis' grid in under 45 minutes)."""


def device_description() -> str:
    """The default JAX backend and its first device, e.g. "gpu: NVIDIA H100 80GB HBM3 (x1)"."""
    devices = jax.devices()
    kind = getattr(devices[0], "device_kind", str(devices[0]))
    return f"{jax.default_backend()}: {kind} (x{len(devices)})"


def measure_lanes(lane_counts: Sequence[int] = (1, 8, 24), method: str = "dr", preset: str = "paper",
                  chunks: int = 1, log: Callable[[str], None] = print,
                  on_result: Callable[[dict], None] | None = None) -> dict:
    """Agent-steps/s of `method` at `preset` for each lane count, measured in the order given
    (see the module docstring); `on_result(partial result)` after each one (a caller that may be
    cut short keeps what was measured)."""
    from vsfl.experiments import train_run
    from vsfl.experiments.loop import chunk_function, lane_devices, progress_of

    results = []
    config = None
    for lanes in lane_counts:
        spec, pool = train_run.resolve_spec(method, preset=preset, steps=2**30, seeds=lanes, eval_suites=[])
        config = spec.ppo
        program = train_run.make_program(spec, pool)
        devices = lane_devices(lanes)
        run = chunk_function(program, devices)
        log(f"{lanes} lane(s): initial state")
        state = jax.block_until_ready(program.initial_state())
        log(f"{lanes} lane(s): compiling and running the first chunk")
        started = time.perf_counter()
        state, _ = jax.block_until_ready(run(state, jnp.int32(0)))
        first_s = time.perf_counter() - started
        done = config.iterations_per_chunk
        times, steps = [], []
        for _ in range(chunks):
            before = sum(progress_of(state)["train_steps"])
            started = time.perf_counter()
            state, _ = jax.block_until_ready(run(state, jnp.int32(done)))
            times.append(time.perf_counter() - started)
            steps.append(sum(progress_of(state)["train_steps"]) - before)
            done += config.iterations_per_chunk
        rate = float(np.sum(steps) / np.sum(times))
        results.append({"lanes": lanes, "devices": devices, "first_chunk_s": first_s,
                        "chunk_s": statistics.median(times), "timed_chunks": chunks,
                        "steps_per_chunk": int(steps[0]), "agent_steps_per_s": rate,
                        "agent_steps_per_s_per_lane": rate / lanes})
        log(f"{lanes} lane(s): {rate:,.0f} agent-steps/s")
        if on_result is not None:
            on_result(_result(results, method, preset, config))
    return _result(results, method, preset, config)


def _result(results: list[dict], method: str, preset: str, config) -> dict:
    results = sorted(results, key=lambda r: r["lanes"])
    best = results[-1]
    return {"device": device_description(), "jax": jax.__version__, "method": method, "preset": preset,
            "config": None if config is None else config.to_dict(), "results": results,
            "thesis_grid": {"agent_steps": THESIS_GRID_STEPS, "lanes": best["lanes"],
                            "minutes_at_least": THESIS_GRID_STEPS / best["agent_steps_per_s"] / 60.0},
            "goal": {"lanes": 24, "agent_steps_per_s": GOAL_STEPS_PER_S,
                     "met": any(r["lanes"] == 24 and r["agent_steps_per_s"] >= GOAL_STEPS_PER_S for r in results)}}


def format_report(result: dict) -> list[str]:
    """Markdown lines of a `measure_lanes` result."""
    c = result["config"] or {}
    lines = [(f"Device: {result['device']}, jax {result['jax']}; {result['method']} at the {result['preset']} preset "
              f"({c.get('num_envs')} envs x {c.get('num_steps')} steps, {c.get('update_epochs')} epochs, "
              f"{c.get('iterations_per_chunk')} iterations per chunk)."), "",
             "| lanes | devices | first chunk (compiles), s | chunk, s | agent-steps/s | per lane |",
             "|---:|---:|---:|---:|---:|---:|"]
    for r in result["results"]:
        lines.append(f"| {r['lanes']} | {r['devices']} | {r['first_chunk_s']:.1f} | {r['chunk_s']:.2f} | "
                     f"{r['agent_steps_per_s']:,.0f} | {r['agent_steps_per_s_per_lane']:,.0f} |")
    grid, goal = result["thesis_grid"], result["goal"]
    lines += ["", (f"The thesis' grid ({grid['agent_steps'] / 1e6:,.0f} M agent-steps) at the {grid['lanes']}-lane "
                   f"rate: at least {grid['minutes_at_least']:,.0f} minutes (scoring steps and evaluation not counted)."),
              (f"Goal: {goal['agent_steps_per_s']:,} agent-steps/s with {goal['lanes']} lanes: "
               f"{'met' if goal['met'] else 'not met'}.")]
    return lines


def plot_lanes(result: dict, path) -> None:
    """agent-steps/s against lanes (PNG at `path`), the goal as a dashed line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lanes = [r["lanes"] for r in result["results"]]
    rates = [r["agent_steps_per_s"] for r in result["results"]]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot(lanes, rates, "o-", label=f"{result['method']} ({result['preset']} preset)")
    ax.axhline(GOAL_STEPS_PER_S, ls="--", c="grey", label=f"goal {GOAL_STEPS_PER_S:,}/s")
    ax.set_xlabel("lanes (seeds in one program)")
    ax.set_ylabel("training agent-steps/s")
    ax.set_title(result["device"], fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


__all__ = ["GOAL_STEPS_PER_S", "THESIS_GRID_STEPS", "device_description", "format_report", "measure_lanes",
           "plot_lanes"]
