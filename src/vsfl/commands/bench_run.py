"""`vsfl bench run`: a whole cpu-preset training run against its PPO updates alone and SB3."""

from __future__ import annotations

import json
from pathlib import Path

import typer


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


def register_bench(bench_app: typer.Typer) -> None:
    bench_app.command("run")(bench_run)
