"""`vsfl validate` and `vsfl render`: check level files, draw them.

Forms other tools rely on:

    vsfl validate LEVEL.json ...     "<file>: ok" per valid file, else one line per problem,
                                     "<file>: <field>: <what is wrong>"; exit 0 when all are
                                     valid, 1 otherwise (never a traceback). A valid file's
                                     warnings come first, "<file>: warning: <field>: <what>"
    vsfl render LEVEL.json -o OUT.png  the level drawn as I-PHYRE draws it; bad input is one
                                     line on stderr and exit 2
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from vsfl.commands import simulation_only
from vsfl.errors import UserError
from vsfl.game.level import Level, LevelFormatError, LevelProblem

VALIDATE_FAILED = 1
"""`vsfl validate`'s exit code when any file has a problem."""


def read_level(path: Path) -> Level:
    """Read a level file without validating it (`Level.load`, i.e. `vsfl.game.jsonfile`).

    Raises `UserError` whose message is ``"<path>: <field>: <what is wrong>"``: the field is
    ``file`` when the file cannot be read (missing, a folder, not UTF-8), ``json`` when it is not
    JSON (with line and column) or nested too deeply, else the level field that has the wrong
    type or structure, or a number out of range.
    """
    try:
        return Level.load(path)
    except LevelFormatError as exc:
        raise UserError(str(exc)) from None


def level_problems(path: Path) -> list[str]:
    """Every problem with the level file at `path`, one ``"<path>: <field>: <what>"`` line
    each; empty when the file holds a valid level."""
    try:
        level = read_level(path)
    except UserError as exc:
        return [str(exc)]
    problems: list[LevelProblem] = level.validate()
    return [f"{path}: {problem.field}: {problem.message}" for problem in problems]


def warning_lines(level: Level, source: str | Path) -> list[str]:
    """`level.warnings()` as ``"<source>: warning: <field>: <what>"`` lines."""
    return [f"{source}: warning: {w.field}: {w.message}" for w in level.warnings()]


def load_checked(path: Path) -> Level:
    """Read and validate the level file of a command that simulates it (`simulate`, `solve`):
    an invalid level raises `InvalidLevel` (one line, as `validate` words it); its warnings
    (`Level.warnings`) are printed on stderr as ``"vsfl: warning: <file>: <field>: <what>"``."""
    level = Level.load(path).check(str(path))
    for w in level.warnings():
        typer.echo(f"vsfl: warning: {path}: {w.field}: {w.message}", err=True)
    return level


def validate(
    files: Annotated[list[Path], typer.Argument(metavar="LEVEL.json", help="Level files to check.")],
) -> None:
    """Check level files; exit 1 if any is invalid.

    Prints "<file>: ok" for each valid file, else one line per problem:
    "<file>: <field>: <what is wrong>". A valid file's warnings (a ball that starts overlapping
    a block: the jax and pymunk backends may then disagree) come before its "ok", as
    "<file>: warning: <field>: <what>".
    """
    failed = False
    for path in files:
        lines = level_problems(path)
        if lines:
            failed = True
            for line in lines:
                typer.echo(line)
        else:
            for line in warning_lines(Level.load(path), path):
                typer.echo(line)
            typer.echo(f"{path}: ok")
    if failed:
        raise typer.Exit(VALIDATE_FAILED)


def render(
    level_file: Annotated[Path, typer.Argument(metavar="LEVEL.json", help="The level to draw.")],
    output: Annotated[
        Path | None, typer.Option("--output", "-o", help="PNG to write (default: the level file with .png).")
    ] = None,
    size: Annotated[int, typer.Option(min=1, max=4096, help="Side of the picture in pixels.")] = 600,
) -> None:
    """Draw a level as a PNG, in I-PHYRE's picture and colours.

    White background, eliminable blocks gray, fixed blocks black, dynamic blocks blue, balls
    red, joints and springs purple. A bad or invalid level is one line on stderr, exit 2.
    """
    from vsfl.game.render import render_level, save_png

    level = read_level(level_file)
    problems = level.validate()
    if problems:
        raise UserError(f"{level_file}: " + "; ".join(str(p) for p in problems))
    output = output if output is not None else level_file.with_suffix(".png")
    if output.suffix.lower() != ".png":
        raise UserError(f"{output}: the picture is written as PNG; give a file name ending in .png")
    save_png(render_level(level, size=size), output)
    typer.echo(f"wrote {output} ({size} x {size} px)")


def register(app: typer.Typer) -> None:
    app.command("validate")(validate)
    app.command("render")(render)
    simulation_only("validate", "render")
