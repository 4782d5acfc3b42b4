"""`vsfl bench sim` and `vsfl bench parity`."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from vsfl.checks import number_range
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

    from vsfl.errors import UserError
    from vsfl.experiments.bench_sim import machine_description, run_bench_sim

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

    from vsfl.experiments.parity import run_parity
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


def register_bench(bench_app: typer.Typer) -> None:
    bench_app.command("sim")(bench_sim)
    bench_app.command("parity")(bench_parity)
    simulation_only("bench sim", "bench parity")
