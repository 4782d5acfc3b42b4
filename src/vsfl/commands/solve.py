"""`vsfl solve LEVEL.json`: find a solving click plan by batched search (also the first part of
`vsfl demo`)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from vsfl.commands import simulation_only


def _solve_and_report(level, name: str, out_dir: Path, max_clicks: int) -> dict:
    """Render `level`, search its best plan of at most `max_clicks` clicks, write the PNG, the GIF
    of the solved rollout (when one is found) and `<name>_solution.json`; return that report."""
    from rich.console import Console

    from vsfl.experiments.solve import count_candidates, rollout_gif, search_solution
    from vsfl.game.render import render_level, save_png
    from vsfl.progress import progress_bar, rate_advance

    console = Console(stderr=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    picture = save_png(render_level(level), out_dir / f"{name}.png")
    console.print(f"rendered {picture}")
    total = count_candidates(level, max_clicks)
    with progress_bar("searching plans", elapsed=False, console=console) as progress:
        advance = rate_advance(progress, progress.add_task("search", total=total, rate=""), "plans")
        solution = search_solution(level, max_clicks, progress=advance)
    report = solution.to_json()
    if solution.plan is not None:
        gif = rollout_gif(level, solution.plan, out_dir / f"{name}_solution.gif")
        report["gif"] = str(gif)
        console.print(f"wrote {gif}")
    report["png"] = str(picture)
    (out_dir / f"{name}_solution.json").write_text(json.dumps(report, indent=2) + "\n")
    return report


def solve(
    level_path: Path = typer.Argument(..., metavar="LEVEL.json"),
    out: Path = typer.Option(Path("out"), "-o", "--out", help="Folder for the picture, the GIF and the JSON report."),
    max_clicks: int = typer.Option(2, min=0, max=6, help="Most clicks in a plan."),
) -> None:
    """Search click plans on the 0.4 s decision grid with the batched simulator; print the best
    solving plan (fewest clicks, then earliest solve) that pymunk confirms as JSON and write a
    GIF of it. Exit 1 when no plan is found."""
    from vsfl.commands.levels import load_checked
    from vsfl.errors import UserError
    from vsfl.game.level_arrays import UnsupportedLevel, from_level

    level = load_checked(level_path)
    try:
        from_level(level)
    except UnsupportedLevel as exc:
        raise UserError(f"{level_path}: {exc}") from None
    report = _solve_and_report(level, level_path.stem, out, max_clicks)
    print(json.dumps(report))
    if report["rejected_by_pymunk"]:
        typer.echo(f"vsfl: warning: {level_path}: {report['rejected_by_pymunk']} plan(s) that solve the level on the "
                   "jax backend do not solve it on pymunk; they are not reported", err=True)
    if report["plan"] is None:
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    app.command("solve")(solve)
    simulation_only("solve")
