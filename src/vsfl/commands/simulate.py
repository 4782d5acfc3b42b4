"""`vsfl simulate LEVEL.json --plan '[[time_s, block_index], ...]' [--backend jax|pymunk]`."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path

import typer

from vsfl.commands import simulation_only
from vsfl.errors import UserError


class Backend(str, Enum):
    jax = "jax"
    pymunk = "pymunk"


def simulate(
    level_path: Path = typer.Argument(..., metavar="LEVEL.json", help="Level file (I-PHYRE config JSON)."),
    plan: str = typer.Option(None, "--plan", help="JSON list of [time_s, block_index] clicks."),
    plans: Path = typer.Option(None, "--plans", help="JSON file holding a list of plans; prints a list of results."),
    backend: Backend = typer.Option(Backend.jax, "--backend", help="jax (fast, one ball and static blocks) or pymunk (reference)."),
) -> None:
    """Simulate click plans and print JSON: solved, solve time and the ball centre at 1, 2, 3, 5 s.

    A click at time_s is applied on physics frame round(time_s * 60), before that frame is
    stepped; block_index indexes the level's `block` list. A plan may have any number of clicks.
    A level whose ball starts overlapping a block is simulated with a warning on stderr (the
    backends may then disagree).
    """
    from vsfl.commands.levels import load_checked
    from vsfl.game import jsonfile
    from vsfl.game.plans import parse_plan, simulate_plan_pymunk, simulate_plans_jax

    if (plan is None) == (plans is None):
        raise UserError("give exactly one of --plan and --plans")
    level = load_checked(level_path)
    if plans is not None:
        plan_list = jsonfile.read_json(plans)
        if not isinstance(plan_list, list):
            raise UserError(f"{plans}: expected a JSON list of plans")
        for k, each in enumerate(plan_list):
            try:
                parse_plan(level, each)
            except UserError as exc:
                raise UserError(f"{plans}: plan {k}: {exc}") from None
    else:
        plan_list = [jsonfile.parse(plan, "--plan")]
    if backend is Backend.jax:
        results = simulate_plans_jax(level, plan_list)
    else:
        results = [simulate_plan_pymunk(level, p) for p in plan_list]
    out = [r.to_json() for r in results]
    print(json.dumps(out if plans is not None else out[0]))


def register(app: typer.Typer) -> None:
    app.command("simulate")(simulate)
    simulation_only("simulate")
