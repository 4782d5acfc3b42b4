"""Run the `vsfl` command line in this process, through its real entry point (`vsfl.cli.main`,
which turns user errors into one line and exit code 2), capturing stdout, stderr and the exit
code. Much faster than a subprocess per call; an exception that escapes `main` (a traceback
the user would see) propagates to the test. `main` runs as is; only the app it calls is the
click command typer builds from it, built once (`typer.Typer.__call__` builds it on every call)."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import os
import sys

import typer

from vsfl import cli


@functools.cache
def _command():
    """The click command typer builds from `cli.app` (building it takes ~60 ms, so once)."""
    return typer.main.get_command(cli.app)


@dataclasses.dataclass
class Result:
    code: int
    stdout: str
    stderr: str


def run(*args: object) -> Result:
    argv, flags, app = sys.argv, os.environ.get("XLA_FLAGS"), cli.app
    out, err = io.StringIO(), io.StringIO()
    code = 0
    try:
        sys.argv = ["vsfl", *map(str, args)]
        cli.app = _command()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                cli.main()
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        sys.argv, cli.app = argv, app
        # main() may switch XLA:CPU's scheduler for a simulation-only command; keep this
        # process's setting (it only matters to subprocesses started later).
        if flags is None:
            os.environ.pop("XLA_FLAGS", None)
        else:
            os.environ["XLA_FLAGS"] = flags
    return Result(code, out.getvalue(), err.getvalue())
