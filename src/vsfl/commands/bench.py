"""`vsfl bench ...`: every benchmark's command. Each prints the figure, the reference measured in
the same run and their ratio; the measurements themselves are in `vsfl.bench`.

    vsfl bench sim      simulator and env throughput vs pymunk and iphyre's env (simulation only)
    vsfl bench parity   outcome agreement of the JAX and pymunk backends (simulation only)
    vsfl bench ground   grounding speed of the random policy (simulation only)
    vsfl bench train    PPO training speed per phase vs SB3 + iphyre
    vsfl bench run      a whole cpu-preset run vs its PPO updates alone and SB3 on vsfl's env
    vsfl bench lanes    training agent-steps/s of 1, 8, 24 vmapped lanes (Table C.1; a GPU's figure)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from vsfl.checks import LEARNING_RATE, number_range
from vsfl.commands import simulation_only


def bench_sim(
    batches: str = typer.Option("1,256,4096,16384", help="Comma-separated batch sizes."),
    repeats: int = typer.Option(5, min=1, help="Timed calls per figure (the median is reported)."),
    reference_seconds: float = typer.Option(5.0, help="Seconds to run each single-environment reference (0.5-3600).",
                                            callback=number_range(minimum=0.5, maximum=3600.0)),
    kernels: str = typer.Option("", help="Comma-separated physics kernels to measure (native, xla); "
                                "default: every kernel this machine can run."),
    json_out: Path = typer.Option(None, "--json", help="Also write the figures to this JSON file."),
) -> None:
    """Simulator and env throughput on the template vs the pymunk backend and iphyre's own env."""
    from rich.console import Console
    from rich.table import Table

    from vsfl.bench.sim import machine_description, run_bench_sim
    from vsfl.errors import UserError

    try:
        sizes = tuple(int(b) for b in batches.split(","))
    except ValueError:
        raise UserError(f"--batches: expected comma-separated integers, got {batches!r}") from None
    if any(b < 1 for b in sizes):
        raise UserError("--batches: sizes must be >= 1")
    from vsfl.physics.jax_sim import KERNELS

    chosen = tuple(k.strip() for k in kernels.split(",") if k.strip()) or None
    if chosen and any(k not in KERNELS or k == "auto" for k in chosen):
        raise UserError(f"--kernels: expected native and/or xla, got {kernels!r}")
    console = Console()
    console.print(f"machine: {machine_description()}")
    with console.status("measuring...") as status:
        results = run_bench_sim(sizes, repeats, reference_seconds,
                                log=lambda m: status.update(f"measured {m.name} batch {m.batch}"), kernels=chosen)
    reference = next(m for m in results if m.name.startswith("iphyre"))
    table = Table(title="vsfl bench sim (template, random actions)")
    for col in ("what", "batch", "rate", "sim s / wall s", "x iphyre", "compile s"):
        table.add_column(col, justify="right" if col != "what" else "left")
    for m in results:
        ratio = m.sim_seconds_per_second / reference.sim_seconds_per_second
        table.add_row(m.name, str(m.batch), f"{m.per_second:,.0f} {m.unit}/s", f"{m.sim_seconds_per_second:,.0f}",
                      f"{ratio:,.1f}", "" if m.compile_s is None else f"{m.compile_s:.1f}")
    console.print(table)
    if json_out:
        json_out.write_text(json.dumps({"machine": machine_description(), "results": [m.__dict__ for m in results]}, indent=2))


def bench_parity(
    random_levels: int = typer.Option(500, min=1, help="Random variations of the template (§5.1 generator)."),
    plans_per_level: int = typer.Option(20, min=1, help="Plans per level (the no-op plan plus random ones); the template gets 10x."),
    seed: int = typer.Option(0),
    contact_slots: int = typer.Option(2, min=1, max=11, help="Contacts the JAX solver handles per step."),
    json_out: Path = typer.Option(None, "--json", help="Also write the table to this JSON file."),
) -> None:
    """Outcome agreement (solved within 15 s or not) of the JAX and pymunk backends at 60 Hz."""
    from rich.console import Console
    from rich.table import Table

    from vsfl.bench.parity import run_parity
    from vsfl.physics.jax_sim import resolve_kernel
    from vsfl.progress import progress_bar, rate_advance

    console = Console()
    console.print(f"JAX physics kernel: {resolve_kernel()}")
    with progress_bar(elapsed=False, console=console) as progress:
        def factory(family, total):
            return rate_advance(progress, progress.add_task(family, total=total, rate=""), "cases")

        rows, seconds = run_parity(random_levels, plans_per_level, seed, factory, contact_slots)
    table = Table(title=f"vsfl bench parity: JAX vs pymunk at 60 Hz ({seconds:.0f} s)")
    for col in ("family", "levels", "cases", "agree", "solved (pymunk)", "solved (jax)", "dev. median px", "dev. p90 px", "dev. max px"):
        table.add_column(col, justify="right" if col != "family" else "left")
    total_cases = sum(r.cases for r in rows)
    total_agree = sum(r.agree for r in rows)
    for r in rows:
        s = r.summary()
        table.add_row(r.family, str(r.levels), str(r.cases), f"{100 * r.agreement:.2f}%", str(r.solved_reference),
                      str(r.solved_jax), f"{s['deviation_median_px']:.3f}", f"{s['deviation_p90_px']:.3f}",
                      f"{s['deviation_max_px']:.3f}")
    table.add_row("all", "", str(total_cases), f"{100 * total_agree / total_cases:.2f}%", "", "", "", "", "")
    console.print(table)
    console.print("dev.: distance between the backends' ball centres at t = 1, 2, 3, 5 s in agreeing cases")
    if json_out:
        json_out.write_text(json.dumps({"seconds": seconds, "rows": [r.summary() for r in rows]}, indent=2))


def bench_ground(
    levels: Annotated[int, typer.Option(min=1, help="Random-generator levels in the pool.")] = 1000,
    rollouts: Annotated[int, typer.Option(min=1, help="Episodes per level.")] = 500,
    lanes: Annotated[int, typer.Option(min=1, help="Episodes in flight per device.")] = 2048,
    seed: Annotated[int, typer.Option()] = 0,
    check: Annotated[int, typer.Option(min=0, help="Also replay the first N levels as full 15 s rollouts and "
                                                   "count the levels whose success counts differ (0: no check).")] = 0,
    json_out: Annotated[Path | None, typer.Option("--json", help="Also write the figures to this JSON file.")] = None,
) -> None:
    """Grounding speed: levels x rollouts, seconds, episodes/s, and the projected time for
    10,000 levels x 500 rollouts (target: 10 minutes)."""
    from rich.console import Console

    from vsfl.bench.ground import bench_grounding, check_early_stopping
    from vsfl.progress import progress_bar, rate_advance

    console = Console()
    with progress_bar(console=console) as progress:
        task = progress.add_task("random-policy rollouts", total=levels * rollouts, rate="")
        result = bench_grounding(levels, rollouts, seed=seed, lanes_per_device=lanes,
                                 progress=rate_advance(progress, task, "episodes"))
    for line in result.lines():
        console.print(line)
    figures = result.to_json()
    if check:
        differing = check_early_stopping(min(check, levels), rollouts, seed, lanes)
        console.print(f"check: {min(check, levels)} levels x {rollouts}: per-level success counts differing from "
                      f"full 15 s rollouts: {differing}")
        figures["check"] = {"levels": min(check, levels), "levels_differing": differing}
    if json_out:
        json_out.write_text(json.dumps(figures, indent=2) + "\n")


def bench_train(
    repeats: int = typer.Option(3, min=1, help="Timed calls per vsfl figure (the median is reported; "
                                               "the rollout, ~0.1 s a call, is timed over 5x as many)."),
    baseline_iterations: int = typer.Option(3, min=1, help="Timed SB3 iterations (after one warm-up)."),
    baseline_processes: int = typer.Option(0, min=0, help="SB3 env worker processes (0: all 64 envs in-process)."),
    skip_baseline: bool = typer.Option(False, help="Measure vsfl only (no torch needed)."),
    learning_rate: float = typer.Option(None, help="Override the PPO learning rate, in (0, 1] (no effect on speed).",
                                        callback=number_range(**LEARNING_RATE)),
    json_out: Path = typer.Option(None, "--json", help="Also write the figures to this JSON file."),
) -> None:
    """Training agent-steps/s at Table C.1 settings on the template: rollout, update (with its
    FLOPs and GFLOP/s against this machine's dense matmul rate) and overall, for vsfl and the
    stable-baselines3 PPO on iphyre's on-the-fly env."""
    from rich.console import Console

    from vsfl.bench.train import format_report, run_bench_train
    from vsfl.ppo.config import PPOConfig

    config = PPOConfig() if learning_rate is None else PPOConfig(learning_rate=learning_rate)
    console = Console()
    with console.status("measuring...") as status:
        results = run_bench_train(config, repeats=repeats, baseline_iterations=baseline_iterations,
                                  baseline_processes=baseline_processes, skip_baseline=skip_baseline,
                                  log=lambda m: status.update(m))
    for line in format_report(results):
        console.print(line, markup=False, highlight=False, soft_wrap=True)  # a table row stays one line
    if json_out:
        json_out.write_text(json.dumps(results, indent=2))


def bench_run(
    method: str = typer.Option("v-sfl", help="Curriculum method of the timed run."),
    steps: int = typer.Option(1_000_000, min=1, help="Training agent-steps per seed of the timed run."),
    seeds: int = typer.Option(3, min=1, help="Seeds of the timed run (vmapped, as `vsfl train --seeds`)."),
    sb3_steps: int = typer.Option(200_000, min=1, help="Agent-steps of the SB3 reference (after a warm-up iteration)."),
    update_repeats: int = typer.Option(10, min=1, help="Timed calls of the update alone (the median is used)."),
    skip_baseline: bool = typer.Option(False, help="No SB3 reference (no torch needed)."),
    keep: Path = typer.Option(None, help="Keep the timed run in this (new) folder instead of a temporary one."),
    json_out: Path = typer.Option(None, "--json", help="Also write the figures to this JSON file."),
) -> None:
    """Time a whole `vsfl train` run at the cpu preset (evaluation, scoring, logging and
    checkpoints included), its PPO updates alone and SB3 PPO of the same sizes on vsfl's env,
    one after the other in this process; print each figure with its reference and ratio."""
    from rich.console import Console

    from vsfl.bench.run import format_report, run_bench_run

    console = Console()
    with console.status("measuring...") as status:
        results = run_bench_run(method, steps, seeds, sb3_steps, update_repeats, skip_baseline, keep,
                                log=lambda m: status.update(m))
    for line in format_report(results):
        console.print(line, markup=False, highlight=False, soft_wrap=True)
    if json_out:
        json_out.write_text(json.dumps(results, indent=2))


def bench_lanes(
    lanes: str = typer.Option("1,8,24", help="Comma-separated lane counts (seeds vmapped in one program), "
                                             "measured in this order."),
    method: str = typer.Option("dr", help="Curriculum method of the lanes."),
    preset: str = typer.Option("paper", help="Sizes of a lane: paper (Table C.1), cpu or tiny."),
    chunks: int = typer.Option(1, min=1, help="Timed chunks per lane count (after the first, which compiles)."),
    json_out: Path = typer.Option(None, "--json", help="Also write the figures to this JSON file (after each lane count)."),
    plot: Path = typer.Option(None, help="Also draw agent-steps/s against lanes into this PNG (after each lane count)."),
) -> None:
    """Training agent-steps/s of L lanes of one method in the chunk program `vsfl train` runs, for
    each L, and the thesis' grid (720 M agent-steps) projected from the largest."""
    from rich.console import Console

    from vsfl.bench.lanes import format_report, measure_lanes, plot_lanes
    from vsfl.errors import UserError

    try:
        counts = tuple(int(n) for n in lanes.split(","))
    except ValueError:
        raise UserError(f"--lanes: expected comma-separated integers, got {lanes!r}") from None
    if not counts or any(n < 1 for n in counts):
        raise UserError("--lanes: lane counts must be >= 1")
    from vsfl.curriculum.registry import METHODS
    from vsfl.experiments.presets import get_preset

    if method not in METHODS:
        raise UserError(f"unknown method {method!r}; known: {', '.join(METHODS)}")
    get_preset(preset)
    def write(result: dict) -> None:  # after every lane count: a run cut short keeps its figures
        if json_out:
            json_out.write_text(json.dumps(result, indent=2) + "\n")
        if plot:
            plot_lanes(result, plot)

    console = Console()
    with console.status("measuring...") as status:
        result = measure_lanes(counts, method=method, preset=preset, chunks=chunks, log=lambda m: status.update(m),
                               on_result=write)
    for line in format_report(result):
        console.print(line, markup=False, highlight=False, soft_wrap=True)


def register_bench(bench_app: typer.Typer) -> None:
    bench_app.command("sim")(bench_sim)
    bench_app.command("parity")(bench_parity)
    bench_app.command("ground")(bench_ground)
    bench_app.command("train")(bench_train)
    bench_app.command("run")(bench_run)
    bench_app.command("lanes")(bench_lanes)
    simulation_only("bench sim", "bench parity", "bench ground")
