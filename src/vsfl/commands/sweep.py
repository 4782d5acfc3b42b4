"""`vsfl sweep` (docs/experiments.md, "Sweeps"; extra `ray`):

    vsfl sweep --methods dr,sfl,...|all --seeds S --out SWEEP_DIR [--steps N] [--preset cpu|paper|tiny]
               [--address auto|HOST:PORT | --tasks N] [--pool POOL] [--lr LR] [--eval-every K]
               [--eval-suites S,S|none] [--eval-levels PATH] [--eval-episodes E] [--quiet]

One Ray task per (method, seed), each writing its own run folder SWEEP_DIR/METHOD/seed-S;
the same command run again skips the finished runs and resumes the others. Bad arguments, a
folder that holds another sweep or run, and a cluster that does not answer are one line on
stderr, exit 2; so is a sweep in which some run failed (after the others have ended).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from vsfl.checks import AT_LEAST_ONE, AT_LEAST_ZERO, LEARNING_RATE, number_range
from vsfl.errors import UserError

POSITIVE = number_range(**AT_LEAST_ONE)
NON_NEGATIVE = number_range(**AT_LEAST_ZERO)
LR = number_range(**LEARNING_RATE)


def sweep(
    methods: Annotated[str | None, typer.Option(help="Methods, comma-separated (dr, plr, accel, sfl, v-uniform, "
                                                     "v-plr, v-accel, v-sfl), or all.")] = None,
    seeds: Annotated[int, typer.Option(help="Seeds 0..S-1 of every method, one run (and task) each.",
                                       callback=POSITIVE)] = 1,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Sweep folder (created; a sweep folder is "
                                                                 "continued).")] = None,
    steps: Annotated[int | None, typer.Option(help="Training agent-steps per run (default: the preset's).",
                                              callback=POSITIVE)] = None,
    preset: Annotated[str, typer.Option(help="tiny, cpu or paper.")] = "cpu",
    address: Annotated[str | None, typer.Option(help="A running Ray cluster: auto or HOST:PORT (default: start a "
                                                     "Ray of this machine on 127.0.0.1).")] = None,
    tasks: Annotated[int | None, typer.Option(help="Without --address: tasks at once (default: one per free core).",
                                              callback=POSITIVE)] = None,
    pool: Annotated[str | None, typer.Option(help="Level pool of the v- methods (default: the shipped pool).")] = None,
    lr: Annotated[float | None, typer.Option(help="Adam learning rate, in (0, 1] (default 2.5e-4).",
                                             callback=LR)] = None,
    eval_every: Annotated[int | None, typer.Option(help="Iterations between zero-shot evaluations (0: start and "
                                                        "end only).", callback=NON_NEGATIVE)] = None,
    eval_suites: Annotated[str | None, typer.Option(help="Test suites, comma-separated, or 'none' (default: all "
                                                         "present).")] = None,
    eval_levels: Annotated[list[str] | None, typer.Option(help="More test levels: a folder or pool file "
                                                               "(repeatable).")] = None,
    eval_episodes: Annotated[int | None, typer.Option(help="Episodes per test level (default: the preset's).",
                                                      callback=POSITIVE)] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar.")] = False,
) -> None:
    """Train a grid of methods x seeds as Ray tasks, one run folder each, on this machine or a cluster.

    A rerun of the same command skips finished runs and resumes partial ones from their
    checkpoints; a task whose worker or node dies is retried by Ray and resumes. `vsfl plot
    SWEEP_DIR` and `vsfl eval SWEEP_DIR` read the whole sweep (its sweep.json).
    """
    from rich.console import Console

    from vsfl.commands.learning import suites_option
    from vsfl.experiments import sweep as sw

    if methods is None:
        raise UserError("--methods is required: methods comma-separated, or all")
    if out is None:
        raise UserError("--out SWEEP_DIR is required")
    chosen = sw.parse_methods(methods)
    suites = suites_option(eval_suites)
    settings = sw.SweepSettings(preset=preset, steps=steps, pool=pool, lr=lr, eval_every=eval_every,
                                eval_suites=None if suites is None else tuple(suites),
                                eval_levels=tuple(eval_levels or ()), eval_episodes=eval_episodes).absolute()
    from vsfl.experiments.sweep_ray import check_reachable, require_ray, run_sweep

    if address is not None:
        if tasks is not None:
            raise UserError("--tasks is for the Ray this command starts; a cluster's nodes say their own CPUs")
        check_reachable(address)  # before the specs load
    require_ray()  # a missing extra is said before any work
    console = Console(stderr=True)
    planned = sw.plan(out, chosen, seeds, settings)
    finished = sum(p.finished for p in planned)
    partial = sum(p.partial and not p.finished for p in planned)
    console.print(f"sweep {out}: {len(planned)} run(s) ({', '.join(dict.fromkeys(p.run.method for p in planned))} "
                  f"x seeds), {finished} finished (skipped), {partial} to resume", soft_wrap=True, highlight=False,
                  markup=False)
    results, failures = run_sweep(out, planned, address=address, tasks=tasks, console=console, progress=not quiet)
    unfinished = [r["run"] for r in results if not r["finished"]]
    for name, reason in failures:
        console.print(f"{name}: failed: {reason} (log: {out / sw.LOG_DIR})", soft_wrap=True, highlight=False,
                      markup=False)
    if failures or unfinished:
        shown = "; ".join(f"{name}: {reason}" for name, reason in failures[:2])
        raise UserError(f"{len(failures) + len(unfinished)} of {len(planned)} run(s) of {out} did not finish"
                        f"{' (' + shown + ')' if shown else ''}; rerun the same command to continue them")
    console.print(f"finished: {len(planned)} run(s) in {out}", soft_wrap=True, highlight=False, markup=False)


def register(app: typer.Typer) -> None:
    app.command("sweep")(sweep)
