"""`vsfl headroom`: per-level headroom of the test suites (docs/experiments.md, "Headroom").

    vsfl headroom [SUITE ...] [--rollouts 500] [--max-clicks 2] [--time-budget 120] [--seed 0]
                  [--out-dir DIR]
    vsfl headroom --check [SUITE ...]

Writes ``<suite>.headroom.json`` beside each suite (default: every present suite): the random
policy's success rate and whether a solving plan is known, per level, with per-suite
aggregates, and prints the aggregates. A killed run resumes from the file. `--check` computes
nothing: it says for each suite whether its file is current, stale (the suite changed) or
missing, and exits 1 unless all are current.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from vsfl.commands import simulation_only


def summary_table(rows: list[tuple[str, dict | None, str]]):
    """A rich Table of per-suite aggregates: (suite, summary or None, status)."""
    from rich.table import Table

    def pct(v):
        return "n/a" if v is None else f"{100 * v:.1f}%"

    table = Table(title="headroom per suite: the random policy (floor) and the share known solvable (ceiling >=)")
    for column in ("suite", "levels", "random mean", "random 0%", "solvable yes", "no", "unknown",
                   "yes by random only", "unknown searched to", "status"):
        table.add_column(column, justify="left" if column in ("suite", "status") else "right")
    for name, s, status in rows:
        if s is None:
            table.add_row(name, "-", "n/a", "n/a", "n/a", "n/a", "n/a", "-", "-", status)
            continue
        clicks = s.get("unknown_searched_clicks") or []
        reach = "-" if not clicks else ", ".join(f"{c} clicks" for c in clicks)
        table.add_row(name, str(s["levels"]), pct(s["random_mean_success"]), pct(s["random_share_zero"]),
                      pct(s["solvable_yes_share"]), pct(s.get("solvable_no_share")), pct(s["solvable_unknown_share"]),
                      str(s["yes_by_random_policy_only"]), reach, status)
    return table


def headroom(
    suites: Annotated[list[str] | None, typer.Argument(metavar="[SUITE]...", help="Suites (default: every present suite).")] = None,
    rollouts: Annotated[int, typer.Option(min=1, help="Random-policy episodes per level.")] = 500,
    max_clicks: Annotated[int, typer.Option(min=0, max=4, help="Most clicks in a searched plan.")] = 2,
    time_budget: Annotated[float, typer.Option(min=0.0, help="Seconds of plan search per level.")] = 120.0,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the random policy's actions.")] = 0,
    out_dir: Annotated[Path | None, typer.Option("--out-dir", metavar="DIR", help="Write here instead of beside the suites.")] = None,
    check: Annotated[bool, typer.Option("--check", help="Only say whether each suite's file is current.")] = False,
) -> None:
    """Random-policy success and solvability per level of the test suites, stored beside them."""
    from rich.console import Console

    from vsfl.commands.ground import _progress, _progress_factory
    from vsfl.experiments import headroom as H
    from vsfl.experiments.testsets import suite_sets

    console = Console(stderr=True)
    sets, notes = suite_sets(suites or None)
    for note in notes:
        console.print(f"note: {note}")
    rows = []
    if check:
        stale = False
        for s in sets:
            found, why = H.lookup(s, out_dir)
            status = "current" if found is not None else ("missing" if why is None else "stale or incomplete")
            stale |= found is None
            rows.append((s.name, None if found is None else found.data["summary"], status))
            if why:
                console.print(f"note: {why}")
        Console().print(summary_table(rows))
        if stale:
            raise typer.Exit(1)
        return
    for s in sets:
        with _progress(console) as bar:
            data = H.compute(s, rollouts=rollouts, seed=seed, max_clicks=max_clicks, time_budget_s=time_budget,
                             directory=out_dir, progress=_progress_factory(bar), log=console.print)
        console.print(f"wrote {H.headroom_path(s.name, out_dir)}")
        rows.append((s.name, data["summary"], "current"))
    Console().print(summary_table(rows))


def register(app: typer.Typer) -> None:
    app.command("headroom")(headroom)
    simulation_only("headroom")
