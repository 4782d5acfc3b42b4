"""`vsfl bench train`: PPO training speed per phase, vsfl vs SB3 + I-PHYRE measured in one run."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from vsfl.checks import LEARNING_RATE, number_range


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

    from vsfl.ppo.config import PPOConfig
    from vsfl.ppo.speed import format_report, run_bench_train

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


def register_bench(bench_app: typer.Typer) -> None:
    bench_app.command("train")(bench_train)
