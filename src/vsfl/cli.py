"""The `vsfl` command line.

Each area of the library contributes its commands from a module in `vsfl.commands` that
defines ``register(app: typer.Typer) -> None``; this file only collects them, so adding a
command never means editing a shared file. Errors the user can fix (`vsfl.errors.UserError`,
a bad level, a missing file) are printed as one line on stderr with exit code 2, never a
traceback.
"""

from __future__ import annotations

import importlib
import os
import pkgutil
import sys

import typer

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

app = typer.Typer(
    name="vsfl",
    help="Grounded environment curricula for physics-based control (V-SFL).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
bench_app = typer.Typer(help="Benchmarks: print the figure, the reference measured in the same run, and their ratio.",
                        no_args_is_help=True)
app.add_typer(bench_app, name="bench")


def _register_commands() -> None:
    from vsfl import commands

    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"vsfl.commands.{info.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(app)
        register_bench = getattr(module, "register_bench", None)
        if register_bench is not None:
            register_bench(bench_app)


_register_commands()


def _command_of(argv: list[str]) -> tuple[str | None, str | None]:
    words = [a for a in argv if not a.startswith("-")]
    return (words[0] if words else None, words[1] if len(words) > 1 else None)


def main() -> None:
    """Entry point: run the app, turning user errors into one line and exit code 2."""
    from vsfl._jax_setup import configure_xla
    from vsfl.commands import SIMULATION_ONLY

    command, sub = _command_of(sys.argv[1:])
    path = f"{command} {sub}" if command == "bench" else command
    configure_xla(simulation_only=path in SIMULATION_ONLY, compilation_cache=True)
    from vsfl.errors import UserError
    from vsfl.game.level import InvalidLevel, LevelFormatError

    try:
        app()
    except (UserError, InvalidLevel, LevelFormatError, FileNotFoundError) as exc:
        print(f"vsfl: error: {exc}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("vsfl: interrupted", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
