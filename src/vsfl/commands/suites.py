"""`vsfl suites`: list the frozen test suites with their level counts; draw contact sheets.

    vsfl suites                         a table: suite, present, levels, headroom file, how it is made
    vsfl suites --sheet DIR             also DIR/<suite>.png, one contact sheet per present suite
    vsfl suites --suite handmade --sheet DIR   only the named suite(s)

The files are remade by ``python -m vsfl.generators.suites --regenerate procedural|handmade|dr-fresh``
(the VLM suites by the VLM pipeline) and their headroom files by ``vsfl headroom``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from vsfl.commands import simulation_only


def suites(
    sheet: Annotated[Path | None, typer.Option("--sheet", metavar="DIR", help="Write one contact sheet PNG per present suite into "
                                                              "this folder.")] = None,
    suite: Annotated[list[str] | None, typer.Option("--suite", metavar="NAME", help="Only this suite (repeatable).")] = None,
    columns: Annotated[int, typer.Option(min=1, help="Contact sheet columns.")] = 10,
    tile: Annotated[int, typer.Option(min=32, help="Contact sheet tile size in pixels.")] = 150,
) -> None:
    """List the test suites (procedural-shift, procedural-rotate, handmade, vlm-shift, vlm-rotate,
    dr-fresh) with their level counts and headroom files, and optionally draw them."""
    from rich.console import Console
    from rich.table import Table

    from vsfl.errors import UserError
    from vsfl.generators.suites import list_suites, write_contact_sheet

    infos = list_suites()
    if suite:
        known = {info.name for info in infos}
        unknown = [name for name in suite if name not in known]
        if unknown:
            raise UserError(f"unknown suite {unknown[0]!r}; known: {', '.join(sorted(known))}")
        infos = [info for info in infos if info.name in suite]
    console = Console()
    table = Table(title="vsfl test suites")
    for column in ("suite", "present", "levels", "headroom", "made by"):
        table.add_column(column, justify="right" if column == "levels" else "left")
    for info in infos:
        table.add_row(info.name, "yes" if info.present else "no", str(info.count) if info.present else "-",
                      _headroom_status(info.name) if info.present else "-", info.made_by)
    console.print(table)
    if sheet is not None:
        sheet.mkdir(parents=True, exist_ok=True)
        for info in infos:
            if not info.present:
                console.print(f"{info.name}: not present, no sheet")
                continue
            path = write_contact_sheet(info.name, sheet / f"{info.name}.png", columns=columns, tile_size=tile)
            console.print(f"wrote {path}")


def _headroom_status(name: str) -> str:
    """"current", "stale" (the suite changed since `vsfl headroom` ran), "incomplete" or "missing"."""
    from vsfl.errors import UserError
    from vsfl.experiments import headroom
    from vsfl.experiments.testsets import load_level_set

    try:
        found, why = headroom.lookup(load_level_set(name))
    except UserError:
        return "-"
    if found is not None:
        return "current"
    return "missing" if why is None else ("stale" if "stale" in why else "incomplete")


def register(app: typer.Typer) -> None:
    app.command("suites")(suites)
    simulation_only("suites")
