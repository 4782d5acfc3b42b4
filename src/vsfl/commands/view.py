"""`vsfl view`: the researcher's workbench, a local web app (docs/view.md).

    vsfl view [POOL|SUITE|RUN|SWEEP ...] [--port 0] [--ground DIR ...] [--open] [--verbose]

Serves http://127.0.0.1:PORT/ (PORT 0, the default: a free port, printed) until Ctrl-C. With
no argument: the shipped default pool and every present suite. A missing path, or a file or
folder that is no pool, suite, level file, run or sweep, is one line on stderr and exit code 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def view(
    items: Annotated[list[str] | None, typer.Argument(metavar="[POOL|SUITE|RUN|SWEEP]...", help="Pool .jsonl, suite name or file, level .json, run folder or sweep folder (default: the shipped pool and every suite).")] = None,
    port: Annotated[int, typer.Option(help="Port on 127.0.0.1 (0: a free one).", min=0, max=65535)] = 0,
    ground: Annotated[list[Path] | None, typer.Option("--ground", metavar="DIR", help="A `vsfl ground` output folder: random-policy success of pool levels.")] = None,
    open_browser: Annotated[bool, typer.Option("--open", help="Open the page in the default browser.")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", help="Log every request.")] = False,
) -> None:
    """Browse pools, suites, levels (with replays), runs and sweeps in a local web page on
    127.0.0.1; everything it shows ships in the package (no network)."""
    from vsfl.view.app import App
    from vsfl.view.server import make_server, url_of

    app = App(items or [], ground=ground or [])
    server = make_server(app, port, verbose)
    url = url_of(server)
    shown = (f"{len(app.collections)} pool(s)/suite(s), {len(app.runs)} run(s), {len(app.sweeps)} sweep(s)")
    print(f"vsfl view: {url}  ({shown}; Ctrl-C stops)", flush=True)  # flushed: a script may read it from a pipe
    if open_browser:
        import webbrowser

        webbrowser.open(url)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()


def register(app: typer.Typer) -> None:
    app.command("view")(view)
