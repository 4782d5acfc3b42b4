"""`vsfl demo`: the README's main job, offline, end to end.

    vsfl demo [-o out/demo] [--preset cpu] [--steps N] [--seeds 1] [--no-train]

1. Renders the thesis template, finds a solving click plan by search with the batched simulator
   and writes its PNG, the GIF of the solved rollout and the plan (`vsfl solve`).
2. Trains V-SFL on the shipped default pool (made by the embedded VLM) with the cpu preset,
   evaluating zero-shot on every test suite present during and at the end of training
   (`vsfl train --method v-sfl`, into `OUT/v-sfl`).
3. Writes the figures and the summary table of that run (`vsfl plot`, into `OUT/plots`).

Running it again resumes: a finished search is redone (seconds), a started training run
continues from its last checkpoint and a finished one is only re-plotted. Stdout is one JSON
object: {"solve": the plan report, "train": {"run": folder, "finished": bool},
"plots": [files], "summary": {set: mean success over seeds at the final evaluation}}.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from vsfl.checks import AT_LEAST_ONE, number_range
from vsfl.errors import UserError

DEMO_METHOD = "v-sfl"
"""The method the demo trains (the thesis' own)."""


def _final_success(plots_dir: Path) -> dict[str, float | None]:
    summary = json.loads((plots_dir / "summary.json").read_text())
    row = summary["runs"][0]["sets"]
    return {name: cell.get("mean") for name, cell in row.items()}


def demo(
    out: Annotated[Path, typer.Option("-o", "--out", help="Folder for the outputs.")] = Path("out/demo"),
    preset: Annotated[str, typer.Option(help="Training preset: cpu (minutes here), paper (a GPU) or tiny.")] = "cpu",
    steps: Annotated[int | None, typer.Option(help="Training agent-steps per seed (default: the preset's).",
                                              callback=number_range(**AT_LEAST_ONE))] = None,
    seeds: Annotated[int, typer.Option(help="Training seeds, vmapped in one process.",
                                       callback=number_range(**AT_LEAST_ONE))] = 1,
    train: Annotated[bool, typer.Option("--train/--no-train", help="Train, evaluate and plot after the search.")] = True,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bars.")] = False,
) -> None:
    """The main job offline: solve the thesis template by search (PNG, GIF, plan), then train
    V-SFL on the default pool, evaluate it zero-shot on the test suites and write the plots."""
    from rich.console import Console

    from vsfl.commands.solve import _solve_and_report
    from vsfl.game.builtin import TEMPLATE_NAME, template

    if train:  # bad training options fail before the search, not after it
        from vsfl.experiments.presets import get_preset

        get_preset(preset)
        if seeds < 1:
            raise UserError(f"--seeds must be at least 1, got {seeds}")
    console = Console(stderr=True)
    result: dict = {"solve": _solve_and_report(template(), TEMPLATE_NAME, out, 2)}
    if train:
        from vsfl.experiments import train_run
        from vsfl.experiments.plots import make_plots
        from vsfl.ppo import checkpoint

        run_dir = out / DEMO_METHOD
        started = (run_dir / "run.json").is_file()
        resume = started and bool(checkpoint.iterations(run_dir))
        if started:
            spec, pool = train_run.load_run(run_dir)
            if spec.method != DEMO_METHOD or spec.preset != preset or len(spec.seeds) != seeds:
                raise UserError(f"{run_dir} holds a {spec.method} run ({spec.preset} preset, {len(spec.seeds)} "
                                f"seed(s)); remove it or pass the same --preset/--seeds")
        else:
            spec, pool = train_run.resolve_spec(DEMO_METHOD, preset=preset, steps=steps, seeds=seeds)
        console.print(f"{'resuming' if resume else 'training'} {DEMO_METHOD} ({spec.preset} preset) on "
                      f"{spec.pool['path']} ({pool.size} levels): {spec.ppo.total_timesteps:,} training steps "
                      f"x {len(spec.seeds)} seed(s) -> {run_dir}")
        _, finished = train_run.train(spec, pool, run_dir, resume=resume, progress=not quiet, console=console,
                                      restart=started and not resume)  # killed before its first checkpoint
        written = make_plots([run_dir], out / "plots")
        console.print((out / "plots" / "summary.md").read_text(), end="", soft_wrap=True)
        console.print("wrote " + ", ".join(str(p) for p in written))
        result["train"] = {"run": str(run_dir), "finished": finished}
        result["plots"] = [str(p) for p in written]
        result["summary"] = _final_success(out / "plots")
    print(json.dumps(result))


def register(app: typer.Typer) -> None:
    app.command("demo")(demo)
