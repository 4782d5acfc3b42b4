"""CLI command modules; each defines `register(app)` and/or `register_bench(bench_app)`.

A command that never trains declares so in its own `register` with `simulation_only("name")`
(a bench subcommand: `simulation_only("bench name")`): `vsfl.cli.main` then lets XLA:CPU use
its faster concurrent scheduler for it (`vsfl.configure_xla`).
"""

SIMULATION_ONLY: set[str] = set()
"""Command paths ("simulate", "bench sim", ...) declared simulation-only by their modules."""


def simulation_only(*paths: str) -> None:
    """Declare the commands `paths` simulation-only (they never train)."""
    SIMULATION_ONLY.update(paths)
