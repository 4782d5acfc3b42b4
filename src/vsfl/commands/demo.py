"""`vsfl demo`: the README's main job, offline, end to end.

    vsfl demo [-o out/demo] [--preset cpu] [--steps N] [--seeds 1] [--template-steps N] [--no-train]

1. Renders the thesis template, finds a solving click plan by search with the batched simulator
   and writes its PNG, the GIF of the solved rollout and the plan (`vsfl solve`).
2. Learning works: plain PPO at Table C.1 sizes on that one template level from scratch
   (`vsfl finetune --from scratch --preset paper`, into `OUT/ppo-template`), evaluated every two
   iterations with 20 stochastic episodes; `OUT/plots/template_learning.png` draws the rising
   curve against the random policy's success on the template (500 rollouts) and the solvable
   line (the search of step 1 found a plan).
3. Trains V-SFL on the shipped default pool (made by the embedded VLM) with the cpu preset,
   evaluating zero-shot on every test suite present during and at the end of training
   (`vsfl train --method v-sfl`, into `OUT/v-sfl`).
4. Writes the figures and the summary table of that run (`vsfl plot`, into `OUT/plots`), each
   success next to the random policy's and the solvable share, then one plain sentence on what
   this budget can and cannot show, and the command of the paper-scale experiment.

Running it again resumes: a finished search is redone (seconds), a started training run
continues from its last checkpoint and a finished one is only re-plotted. Stdout is one JSON
object: {"solve": the plan report, "template": {"run", "finished", "steps", "success",
"random_policy"}, "train": {"run": folder, "finished": bool}, "plots": [files],
"summary": {set: mean success over seeds at the final evaluation}, "verdict": the sentence}.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Annotated

import typer

from vsfl.checks import AT_LEAST_ONE, number_range
from vsfl.errors import UserError

DEMO_METHOD = "v-sfl"
"""The method the demo trains (the thesis' own)."""
TEMPLATE_STEPS = 20 * 64 * 256
"""Agent-steps of the template stage: 20 Table C.1 iterations (PPO reached 90% on the template
in 15 of them when this was written: docs/ppo.md, "Learning works")."""
TEMPLATE_EVAL_EVERY = 2
TEMPLATE_EVAL_EPISODES = 20
RANDOM_ROLLOUTS = 500
PAPER_COMMAND = ("vsfl train --method v-sfl --preset paper --seeds 3 --out runs/v-sfl  "
                 "# 30 M steps per seed, on a GPU (docs/experiments.md)")
LEARNED = 0.2
"""Template success at least this far above the random policy's counts as learned."""
NEAR_RANDOM = 0.05
"""A zero-shot success within this of the random policy's counts as "at the random line"."""
SEPARATES = 0.10
"""Below this gain over the random policy on every suite, the budget cannot compare curricula
(issue's learning criterion: DR at least 10 points above the random policy)."""


def _final_success(plots_dir: Path) -> dict[str, float | None]:
    summary = json.loads((plots_dir / "summary.json").read_text())
    row = summary["runs"][0]["sets"]
    return {name: cell.get("mean") for name, cell in row.items()}


def _headroom_rows(plots_dir: Path) -> dict[str, dict | None]:
    return json.loads((plots_dir / "summary.json").read_text()).get("headroom", {})


DEMO_EVAL_EVERY = 10
"""Iterations between the demo's zero-shot evaluations at the cpu preset (its own 50 would give
a 200k-step demo two points on its curves)."""


def _learn_template(out: Path, preset: str, steps: int, solvable: bool, quiet: bool, console) -> dict:
    """Stage 2: PPO from scratch on the template; its learning curve against the random policy."""
    from vsfl.experiments import finetune as ft
    from vsfl.experiments.plots import plot_learning_curve, read_run
    from vsfl.game.builtin import TEMPLATE_NAME, template
    from vsfl.grounding.sample_complexity import random_policy_success
    from vsfl.ppo import checkpoint

    level_dir = out / "template-level"
    level_dir.mkdir(parents=True, exist_ok=True)
    (level_dir / f"{TEMPLATE_NAME}.json").write_text(json.dumps(template().to_dict()) + "\n")
    run_dir = out / "ppo-template"
    started = (run_dir / "run.json").is_file()
    resume = started and bool(checkpoint.iterations(run_dir))
    # Table C.1 sizes (the cpu preset's 4 epochs learn the template several times slower); the
    # tests' tiny preset stays tiny.
    sizes = "tiny" if preset == "tiny" else "paper"
    if resume:
        spec, levels = ft.load_run(run_dir)
    else:
        if started:  # killed before its first checkpoint: start again
            import shutil

            shutil.rmtree(run_dir)
        spec, levels = ft.resolve_spec(ft.SCRATCH, str(level_dir), steps if sizes == "paper" else None, preset=sizes,
                                       eval_every=TEMPLATE_EVAL_EVERY if sizes == "paper" else None,
                                       eval_episodes=TEMPLATE_EVAL_EPISODES if sizes == "paper" else None)
        if sizes == "paper":  # evaluations fall on chunk ends: chunks of TEMPLATE_EVAL_EVERY iterations
            spec = dataclasses.replace(spec, ppo=spec.ppo.replace(iterations_per_chunk=TEMPLATE_EVAL_EVERY))
    console.print(f"{'resuming' if resume else 'learning'} the template: PPO from scratch ({sizes} sizes), "
                  f"{spec.ppo.total_timesteps:,} steps -> {run_dir}")
    _, finished = ft.finetune(spec, levels, run_dir, resume=resume, progress=not quiet, console=console)
    rollouts = RANDOM_ROLLOUTS if sizes == "paper" else 20
    random = float(random_policy_success([template()], rollouts=rollouts, seed=0).successes[0]) / rollouts
    run = read_run(run_dir)
    (out / "plots").mkdir(parents=True, exist_ok=True)
    curve = plot_learning_curve(dataclasses.replace(run, label="PPO from scratch"), "finetune",
                                out / "plots" / "template_learning.png",
                                f"PPO on the thesis template ({spec.ppo.num_envs} x {spec.ppo.num_steps}, "
                                f"{spec.ppo.update_epochs} epochs)",
                                {"random_policy": random, "solvable": 1.0 if solvable else 0.0})
    last = run.evals[-1]
    success = float(last["eval/finetune/success"])
    console.print(f"template: {success:.0%} success after {int(last['train_steps']):,} steps "
                  f"(random policy {random:.0%}); wrote {curve}")
    return {"run": str(run_dir), "finished": finished, "steps": int(last["train_steps"]), "success": success,
            "random_policy": random, "plot": str(curve)}


LONGER_RUNS = ("On this 2-core CPU, DR's zero-shot success on fresh DR levels first left the random policy's "
               "by 10 points at about 1.5 M steps per seed (5 M-step comparison, benchmarks/RESULTS.md).")
"""What the longer cpu-preset runs showed, for the demo's closing sentence (a pointer to the
measured figures, which are in RESULTS.md)."""


def verdict(template: dict | None, summary: dict[str, float | None], headroom: dict[str, dict | None],
            steps: int) -> str:
    """One plain sentence on what the demo's budget showed, and the paper-scale command."""
    parts = []
    if template is not None:
        figures = (f"template: {template['success']:.0%} after {template['steps']:,} steps, random policy "
                   f"{template['random_policy']:.0%}")
        learned = template["success"] - template["random_policy"] >= LEARNED
        parts.append(f"PPO learns the one level it trains on ({figures})" if learned
                     else f"PPO has not yet learned the one level it trains on ({figures})")
    near, above, largest = [], [], 0.0
    for name, value in summary.items():
        reference = (headroom.get(name) or {}).get("random_policy")
        if value is None or reference is None:
            continue
        largest = max(largest, value - reference)
        if abs(value - reference) <= NEAR_RANDOM:
            near.append(name)
        else:
            gap = (value - reference) * 100
            above.append(f"{abs(gap):.0f} points {'above' if gap > 0 else 'below'} it on {name}")
    budget = f"{steps:,} steps ({steps / 30e6:.1%} of the thesis' 30 M per seed)"
    if near or above:
        clause = f"after {budget} V-SFL's zero-shot success is"
        if near:
            clause += f" within {NEAR_RANDOM * 100:.0f} points of the random policy's on {', '.join(near)}"
        elif above:
            clause += " compared with the random policy's"
        if above:
            clause += (" and" if near else "") + f" {', '.join(above)}"
        if largest < SEPARATES:
            clause += ", too close to the random line for this budget to compare curricula"
        parts.append(clause)
    sentence = "; ".join(parts) if parts else "nothing was trained"
    return f"{sentence[0].upper()}{sentence[1:]}. {LONGER_RUNS} The paper-scale experiment: {PAPER_COMMAND}"


def demo(
    out: Annotated[Path, typer.Option("-o", "--out", help="Folder for the outputs.")] = Path("out/demo"),
    preset: Annotated[str, typer.Option(help="Training preset: cpu (minutes here), paper (a GPU) or tiny.")] = "cpu",
    steps: Annotated[int | None, typer.Option(help="Training agent-steps per seed (default: the preset's).",
                                              callback=number_range(**AT_LEAST_ONE))] = None,
    seeds: Annotated[int, typer.Option(help="Training seeds, vmapped in one process.",
                                       callback=number_range(**AT_LEAST_ONE))] = 1,
    template_steps: Annotated[int, typer.Option(help="Agent-steps of PPO on the template (0: skip that stage).",
                                                callback=number_range(minimum=0))] = TEMPLATE_STEPS,
    train: Annotated[bool, typer.Option("--train/--no-train", help="Train, evaluate and plot after the search.")] = True,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bars.")] = False,
) -> None:
    """The main job offline: solve the thesis template by search (PNG, GIF, plan), learn it with
    PPO (a rising curve), then train V-SFL on the default pool, evaluate it zero-shot on the test
    suites against the random policy and write the plots."""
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
    if train and template_steps > 0:
        result["template"] = _learn_template(out, preset, template_steps, result["solve"]["plan"] is not None,
                                             quiet, console)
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
            spec, pool = train_run.resolve_spec(DEMO_METHOD, preset=preset, steps=steps, seeds=seeds,
                                                eval_every=DEMO_EVAL_EVERY if preset == "cpu" else None)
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
        result["verdict"] = verdict(result.get("template"), result["summary"], _headroom_rows(out / "plots"),
                                    spec.ppo.total_timesteps)
        console.print(result["verdict"], soft_wrap=True)
    print(json.dumps(result))


def register(app: typer.Typer) -> None:
    app.command("demo")(demo)
