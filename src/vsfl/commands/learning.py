"""`vsfl train`, `vsfl eval`, `vsfl finetune` and `vsfl plot` (docs/experiments.md).

    vsfl train --method dr|plr|accel|sfl|v-uniform|v-plr|v-accel|v-sfl [--pool POOL] --steps N
               --seeds S --out RUN_DIR [--preset cpu|paper|tiny] [--resume] [--eval-every K]
               [--eval-suites S,S|none] [--eval-levels PATH] [--eval-episodes E] [--lr LR]
    vsfl train --method M,M,... --seeds S --out GRID_DIR ...   (a grid: GRID_DIR/<method>/ per method)
    vsfl train --method v-sfl --online [--base-url URL --model NAME] [--online-setting KEY=VALUE] ...
               (online re-grounding: the VLM keeps adding levels the current policy finds learnable)
    vsfl eval RUN_DIR|CKPT|SWEEP_DIR [--suite S ...] [--levels PATH ...] [--episodes 20] [--greedy] [--out DIR]
    vsfl finetune --from RUN_DIR|CKPT|scratch --levels SUITE[,SUITE]|PATH --steps N --out DIR
               [--mode multi|single] [--critic-from RUN_DIR] [--preset cpu] [--resume]
    vsfl plot RUN_DIR|SWEEP_DIR [...] --out DIR [--label NAME ...]
    vsfl report RUN_DIR|SWEEP_DIR ... -o report.html [--label NAME ...] [--ground DIR ...] [--title T]
    vsfl tensorboard RUN_DIR [RUN_DIR ...]   (also: --tensorboard on train and finetune)

Bad arguments (unknown method or preset, a missing pool or checkpoint, --resume on a folder
without a run, a number out of its range: `vsfl.checks`) and damaged checkpoints are one line on
stderr and exit code 2. `vsfl train` run again with the same command continues its run (from the
newest intact checkpoint, as --resume does); another command on that folder is refused with the
command to use.
"""

from __future__ import annotations

import contextlib
import shlex
from pathlib import Path
from typing import Annotated

import typer

from vsfl.checks import AT_LEAST_ONE, AT_LEAST_ZERO, LEARNING_RATE, number_range
from vsfl.errors import UserError

POSITIVE = number_range(**AT_LEAST_ONE)
NON_NEGATIVE = number_range(**AT_LEAST_ZERO)
LR = number_range(**LEARNING_RATE)


def _console():
    from rich.console import Console

    return Console(stderr=True)


def suites_option(value: str | None) -> list[str] | None:
    """"a,b" -> [a, b]; "none" -> []; None -> None (every present suite)."""
    if value is None:
        return None
    if value.strip().lower() == "none":
        return []
    return [s.strip() for s in value.split(",") if s.strip()]


def _check_same(stored, given, option: str, run_dir: Path) -> None:
    if given is not None and given != stored:
        raise UserError(f"cannot resume {run_dir}: it was started with {option} {stored}, not {given}")


def train(
    method: Annotated[str | None, typer.Option(help="dr, plr, accel, sfl, v-uniform, v-plr, v-accel or v-sfl; several, "
                                                    "comma-separated: a grid, one run folder per method under --out, all in one program.")] = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Run folder, or grid folder (created; a folder holding the same run is resumed).")] = None,
    steps: Annotated[int | None, typer.Option(help="Training agent-steps per seed (default: the preset's).", callback=POSITIVE)] = None,
    seeds: Annotated[int | None, typer.Option(help="Seeds 0..S-1, vmapped in one process [default: 1].", callback=POSITIVE)] = None,
    pool: Annotated[str | None, typer.Option(help="Level pool of a v- method (default: the shipped pool).")] = None,
    preset: Annotated[str | None, typer.Option(help="tiny, cpu or paper [default: cpu].")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue the run in --out from its newest intact checkpoint.")] = False,
    eval_every: Annotated[int | None, typer.Option(help="Iterations between zero-shot evaluations (0: start and end only).", callback=NON_NEGATIVE)] = None,
    eval_suites: Annotated[str | None, typer.Option(help="Test suites, comma-separated, or 'none' (with no --eval-levels: no zero-shot evaluation) [default: all present].")] = None,
    eval_levels: Annotated[list[str] | None, typer.Option(help="More test levels: a folder or pool file (repeatable).")] = None,
    eval_episodes: Annotated[int | None, typer.Option(help="Episodes per test level (default: the preset's).", callback=POSITIVE)] = None,
    lr: Annotated[float | None, typer.Option(help="Adam learning rate, in (0, 1] (default 2.5e-4, see docs/ppo.md).", callback=LR)] = None,
    lanes: Annotated[str | None, typer.Option(help="Seeds on one device: vmap (batched) or map (one after another; "
                                                   "PLR/ACCEL branch for real) [default: vmap].")] = None,
    curriculum: Annotated[list[str] | None, typer.Option(help="KEY=VALUE: change a field of the method's curriculum config (repeatable), e.g. alpha=0.1 for V-SFL (docs/curricula.md).")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar.")] = False,
    tensorboard: Annotated[bool, typer.Option("--tensorboard", help="Also write TensorBoard event files to RUN_DIR/tensorboard (extra: tensorboard).")] = False,
    online: Annotated[bool, typer.Option("--online", help="v-sfl: keep generating levels while training, prompted with the current policy's most learnable ones (docs/vlm.md, 'Online re-grounding').")] = False,
    base_url: Annotated[str | None, typer.Option("--base-url", help="--online: an OpenAI-compatible server (default: the embedded model).")] = None,
    model: Annotated[str | None, typer.Option("--model", help="--online: the model name the server knows (with --base-url).")] = None,
    api_key_env: Annotated[str, typer.Option("--api-key-env", help="--online: environment variable holding the API key ('' for none).")] = "OPENAI_API_KEY",
    online_setting: Annotated[list[str] | None, typer.Option(help="--online: KEY=VALUE (repeatable): examples, rollouts, band (LOW,HIGH), capacity, variant, seed, temperature, max_tokens, ...")] = None,
    stop_after_chunks: Annotated[int | None, typer.Option(hidden=True, help="Stop after N chunks (split a run).", callback=POSITIVE)] = None,
) -> None:
    """Train a policy with a curriculum method until the training-step budget is spent.

    Several seeds run vmapped in one process; several methods (--method dr,sfl,...) make a
    grid: one run folder per method under --out, every method's chunk in one jitted program; zero-shot success on the test suites is written to
    RUN_DIR/eval.jsonl every --eval-every iterations, metrics to RUN_DIR/metrics.jsonl,
    checkpoints to RUN_DIR/checkpoints/. Steps spent only on scoring levels (PLR's new levels,
    SFL's success estimates) are counted apart from the training steps.
    """
    from vsfl.experiments import grid, train_run

    if out is None:
        raise UserError("--out RUN_DIR is required")
    train_run.check_run_folder(out)
    console = _console()
    given = dict(method=method, preset=preset, steps=steps, seeds=seeds, pool=pool, lr=lr, eval_every=eval_every,
                 eval_suites=eval_suites, eval_levels=eval_levels, eval_episodes=eval_episodes, lanes=lanes,
                 curriculum=curriculum, online=_online_options(online, base_url, model, api_key_env, online_setting))
    if given["online"] is not None and ((method is not None and "," in method) or grid.is_grid(out)):
        raise UserError("--online is for one v-sfl run, not a grid")
    if (method is not None and "," in method) or grid.is_grid(out):
        requests = _grid_requests(out, resume, given, console)
    else:
        requests = [_run_request(out, resume, given, console)]
    for request in requests:
        spec, level_pool, config = request.spec, request.pool, request.spec.ppo
        pool_note = "" if level_pool is None else f", pool {spec.pool['path']} ({level_pool.size} levels, hash {spec.pool['hash']})"
        console.print(f"{'resuming' if request.resume else 'training'} {spec.method} ({spec.preset} preset): "
                      f"{config.total_timesteps:,} training steps x {len(spec.seeds)} seed(s), "
                      f"{config.num_envs} envs x {config.num_steps} steps per iteration{pool_note}")
    results = train_run.train_all(requests, progress=not quiet, stop_after_chunks=stop_after_chunks,
                                  console=console, tensorboard=tensorboard)
    for request, (_, finished) in zip(requests, results, strict=True):
        console.print(f"{'finished' if finished else 'stopped (resume with --resume)'}: {request.run_dir}")


def _online_options(online: bool, base_url: str | None, model: str | None, api_key_env: str,
                    settings: list[str] | None) -> dict | None:
    """`train_run.online_settings`' arguments of the --online options (None without --online)."""
    if not online:
        if base_url is not None or model is not None or settings:
            raise UserError("--base-url, --model and --online-setting go with --online")
        return None
    return dict(base_url=base_url, model=model, api_key_env=api_key_env or None, settings=settings)


def _online_base_url(spec, given: dict | None, out: Path) -> str | None:
    """The model server of a resumed online run: --base-url as given again, else the recorded
    one when it holds no redacted credentials; None for the embedded model."""
    if spec.online is None or spec.online.get("base_url") is None:
        return None
    if given is not None and given.get("base_url"):
        return given["base_url"]
    stored = spec.online["base_url"]
    if "***" in stored:
        raise UserError(f"cannot resume {out}: its model server {stored} needs its credentials; give --base-url again")
    return stored


def _run_request(out: Path, resume: bool, given: dict, console):
    """The run `vsfl train` makes of its options in `out`: a fresh run, the same command again
    (its run.json matches: resumed, or restarted before its first checkpoint) or `--resume`
    (the stored settings; options given again must agree)."""
    from vsfl.experiments import train_run

    def resolve():
        seeds = given["seeds"]
        return train_run.resolve_spec(
            given["method"], preset=given["preset"] or "cpu", steps=given["steps"], seeds=1 if seeds is None else seeds,
            pool=given["pool"], lr=given["lr"], eval_every=given["eval_every"],
            eval_suites=suites_option(given["eval_suites"]), eval_levels=given["eval_levels"],
            eval_episodes=given["eval_episodes"], lane_mode=given["lanes"] or "vmap", curriculum=given["curriculum"],
            online=given.get("online"))

    restart = False
    fresh = None
    if not resume and (out / train_run.RUN_FILE).is_file():
        # The same command run again (after a kill): continue the run when its run.json matches.
        fresh = resolve()
        try:
            mode = train_run.continuation(out, fresh[0], note=lambda m: console.print(
                f"note: {m}", soft_wrap=True, highlight=False, markup=False))
        except train_run.OtherRun as exc:
            raise UserError(f"{exc}: continue that run with `vsfl train --out {shlex.quote(str(out))} --resume`, "
                            "or give another --out") from None
        if mode == "resume":
            resume = True
            console.print(f"{out} holds this run (its run.json matches the command): resuming it",
                          soft_wrap=True, highlight=False, markup=False)
        else:
            restart = True
            console.print(f"{out} holds this run but no checkpoint yet: starting it again",
                          soft_wrap=True, highlight=False, markup=False)
    if resume:
        spec, level_pool = train_run.load_run(out)
        _check_same(spec.method, given["method"], "--method", out)
        _check_same(spec.preset, given["preset"], "--preset", out)
        _check_same(len(spec.seeds), given["seeds"], "--seeds", out)
        if given["steps"] is not None:
            from vsfl.experiments.presets import budget_config

            _check_same(spec.ppo.total_timesteps, budget_config(spec.ppo, given["steps"]).total_timesteps, "--steps",
                        out)
        _check_same(spec.ppo.learning_rate, given["lr"], "--lr", out)
        _check_same(spec.lane_mode, given["lanes"], "--lanes", out)
        if given.get("online") is not None and spec.online is None:
            raise UserError(f"cannot resume {out} with --online: it trains on a static pool")
        if given["pool"] is not None and spec.pool is not None:
            _check_same(spec.pool["path"], given["pool"], "--pool", out)
    elif fresh is not None:
        spec, level_pool = fresh
    else:
        spec, level_pool = resolve()
    return train_run.RunRequest(spec, level_pool, out, resume, restart,
                                online_base_url=_online_base_url(spec, given.get("online"), out))


def _grid_requests(out: Path, resume: bool, given: dict, console):
    """The runs of a grid (`--method a,b,...`, or `--out` a grid folder): one `_run_request` per
    method in `out/<method>`; --pool goes to the pool methods and each --curriculum KEY=VALUE to
    the methods whose config has KEY."""
    import dataclasses

    from vsfl.curriculum.registry import CONFIG_TYPES, POOL_METHODS
    from vsfl.experiments import grid

    if given["method"] is not None:
        methods = grid.parse_methods(given["method"])
    elif grid.is_grid(out):
        methods = grid.read_methods(out)
    else:
        raise UserError(f"--method is required: one or more (comma-separated) of {', '.join(CONFIG_TYPES)}")
    grid.check_grid_folder(out, methods)
    if resume and not grid.is_grid(out):
        raise UserError(f"nothing to resume in {out}: it holds no {grid.GRID_FILE} (not a grid folder)")
    if given["pool"] is not None and not set(methods) & set(POOL_METHODS):
        raise UserError(f"--pool is for the pool methods ({', '.join(POOL_METHODS)}), none of which is in the grid")
    options = given["curriculum"] or []
    for option in options:
        key = option.partition("=")[0].strip()
        if not any(key in {f.name for f in dataclasses.fields(CONFIG_TYPES[m])} for m in methods):
            raise UserError(f"--curriculum {key}: not a field of any method's config in the grid "
                            f"({', '.join(methods)})")
    requests = []
    for method in methods:
        fields = {f.name for f in dataclasses.fields(CONFIG_TYPES[method])}
        mine = dict(given, method=method, pool=given["pool"] if method in POOL_METHODS else None,
                    curriculum=[o for o in options if o.partition("=")[0].strip() in fields] or None)
        run_dir = grid.run_dir_of(out, method)
        if resume and not (run_dir / "run.json").is_file():
            raise UserError(f"cannot resume {run_dir}: it holds no run yet; run the grid's command again "
                            "(without --resume) to start it")
        requests.append(_run_request(run_dir, resume, mine, console))
    grid.write_grid_file(out, methods)
    return requests


def evaluate(
    path: Annotated[Path, typer.Argument(metavar="RUN_DIR|CKPT|SWEEP_DIR", help="A run folder (its latest checkpoint), one checkpoint folder or a sweep folder (each run's latest).")],
    suite: Annotated[list[str] | None, typer.Option("--suite", help="Test suite (repeatable) [default: all present but "
                                                                    "the on-request iphyre, unless --levels].")] = None,
    levels: Annotated[list[str] | None, typer.Option(help="Test levels: a folder of level files, a pool or suite file (repeatable).")] = None,
    episodes: Annotated[int, typer.Option(help="Episodes per level (stochastic policy).", callback=POSITIVE)] = 20,
    greedy: Annotated[bool, typer.Option("--greedy", help="Argmax actions (one episode per level: the game is deterministic).")] = False,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Folder for eval.json and eval.csv [default: RUN_DIR/eval-<iteration>].")] = None,
    seed: Annotated[int, typer.Option(help="Seed of the episodes' random draws.")] = 0,
    cvar: Annotated[bool, typer.Option("--cvar", help="Instead: CVaR on fresh generated levels (the SFL paper's protocol).")] = False,
    cvar_levels: Annotated[int, typer.Option(help="--cvar: fresh levels to generate.", callback=POSITIVE)] = 10_000,
    cvar_generator: Annotated[str, typer.Option(help="--cvar: generator of the fresh levels.")] = "random",
    alpha: Annotated[list[float] | None, typer.Option(help="--cvar: worst fraction(s) of levels, in (0, 1] (repeatable) [default: 0.01 0.05 0.1 0.2 0.5 1].")] = None,
) -> None:
    """Zero-shot success of a checkpoint, per level and per set (and per split: --suite iphyre),
    for every seed of the run; with --cvar, its success on fresh generated levels and the mean
    over the worst alpha of them."""
    from vsfl.experiments import evaluate as ev
    from vsfl.experiments.sweep import is_sweep
    from vsfl.experiments.testsets import evaluation_sets
    from vsfl.ppo import checkpoint

    if is_sweep(path):
        _evaluate_sweep(path, suite, levels, episodes, greedy, out, seed, cvar, cvar_levels, cvar_generator, alpha)
        return
    root, iteration = checkpoint.locate(path)
    checkpoint.load_config(root / str(iteration))  # a damaged checkpoint fails here, before any work
    if out is not None and out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is a file; a folder for eval.json and eval.csv is expected there")
    if cvar:
        _evaluate_cvar(root, iteration, out, episodes, seed, cvar_levels, cvar_generator, alpha)
        return
    suites = suite if suite else (None if not levels else [])
    sets, notes = evaluation_sets(suites, levels)
    console = _console()
    for note in notes:
        console.print(f"note: {note}")
    notes += _pymunk_notes(sets, console)
    lanes = ev.checkpoint_lanes(checkpoint.load_config(root / str(iteration))[1])
    with _pymunk_progress(ev.pymunk_steps(sets, lanes, episodes, greedy), console) as advance:
        result = ev.evaluate_checkpoint(root / str(iteration), sets, episodes=episodes, greedy=greedy, seed=seed,
                                        notes=notes, pymunk_progress=advance)
    target = out if out is not None else root.parent / f"eval-{iteration}"
    written = ev.write_result(target, result)
    from rich.console import Console

    Console().print(ev.result_table(result))
    console.print("wrote " + ", ".join(str(p) for p in written))


def _evaluate_sweep(path: Path, suite, levels, episodes: int, greedy: bool, out: Path | None, seed: int, cvar: bool,
                    cvar_levels: int, cvar_generator: str, alpha) -> None:
    """`vsfl eval SWEEP_DIR`: every run of the sweep (its latest checkpoint), written to
    OUT/METHOD/seed-S/ (OUT: --out, else SWEEP_DIR/eval), and per method the seeds together
    (`merge_results`) in OUT/METHOD/, one table each; with --cvar, each run's CVaR."""
    from rich.console import Console

    from vsfl.experiments import evaluate as ev
    from vsfl.experiments.sweep import sweep_runs
    from vsfl.experiments.testsets import evaluation_sets
    from vsfl.ppo import checkpoint

    target = out if out is not None else path / "eval"
    if target.exists() and not target.is_dir():
        raise UserError(f"--out {target} is a file; a folder for the sweep's evaluations is expected there")
    located = []
    for method, run_seed, folder in sweep_runs(path):
        try:
            root, iteration = checkpoint.locate(folder)
        except UserError:
            raise UserError(f"sweep {path}: {method}/seed-{run_seed} has no checkpoint yet (rerun its `vsfl sweep` "
                            "command)") from None
        checkpoint.load_config(root / str(iteration))  # a damaged checkpoint fails here, before any work
        located.append((method, run_seed, root, iteration))
    if cvar:
        for method, run_seed, root, iteration in located:
            _evaluate_cvar(root, iteration, target / method / f"seed-{run_seed}", episodes, seed, cvar_levels,
                           cvar_generator, alpha)
        return
    sets, notes = evaluation_sets(suite if suite else (None if not levels else []), levels)
    console = _console()
    for note in notes:
        console.print(f"note: {note}")
    notes += _pymunk_notes(sets, console, runs=len(located))
    steps = sum(ev.pymunk_steps(sets, ev.checkpoint_lanes(checkpoint.load_config(root / str(iteration))[1]),
                                episodes, greedy) for _, _, root, iteration in located)
    by_method: dict[str, list[dict]] = {}
    written = []
    with _pymunk_progress(steps, console) as advance:
        for method, run_seed, root, iteration in located:
            result = ev.evaluate_checkpoint(root / str(iteration), sets, episodes=episodes, greedy=greedy, seed=seed,
                                            notes=notes, pymunk_progress=advance)
            written += ev.write_result(target / method / f"seed-{run_seed}", result)
            by_method.setdefault(method, []).append(result)
    for method, results in by_method.items():
        merged = ev.merge_results(results)
        written += ev.write_result(target / method, merged)
        Console().print(ev.result_table(merged))
    console.print(f"wrote {len(written)} files in {target} (per run: METHOD/seed-S/; per method: METHOD/)")


def _pymunk_notes(sets, console, runs: int = 1) -> list[str]:
    """One note per set with levels the batched simulator refuses (how many, and that they are
    played on pymunk), printed; returned for the result's notes."""
    notes = []
    for s in sets:
        if s.pymunk:
            notes.append(f"{s.name}: {len(s.pymunk)} of {s.size} levels played on the pymunk reference (dynamic "
                         "blocks, joints, springs or several balls: the batched simulator cannot run them; one env "
                         "at a time, slow" + (f"; for each of the {runs} runs" if runs > 1 else "") + ")")
            console.print(f"note: {notes[-1]}", soft_wrap=True)  # one line, whatever the width
    return notes


@contextlib.contextmanager
def _pymunk_progress(steps: int, console):
    """Yields the `pymunk_progress` callback of an evaluation whose pymunk part plays `steps` env
    decisions: a progress bar with the rate and the ETA (None when `steps` is 0: no bar)."""
    if not steps:
        yield None
        return
    from vsfl.progress import progress_bar, rate_advance

    with progress_bar(unit="env decisions", field="rate", console=console) as bar:
        task = bar.add_task("episodes on pymunk", total=steps, rate="")
        yield rate_advance(bar, task, "decisions")


def _evaluate_cvar(root: Path, iteration: int, out: Path | None, episodes: int, seed: int, levels: int,
                   generator: str, alphas: list[float] | None) -> None:
    from vsfl.experiments import cvar as cv

    chosen = tuple(alphas) if alphas else cv.DEFAULT_ALPHAS
    for a in chosen:
        cv.cvar([0.0], a)  # a bad --alpha fails before any work
    from vsfl.progress import progress_bar, rate_advance

    console = _console()
    console.print(f"CVaR: {levels:,} fresh {generator} levels x {episodes} episodes, checkpoint {iteration} (the "
                  "policy's episodes in chunks of the batched env, every seed at once, then the random policy's)",
                  soft_wrap=True)
    with progress_bar(unit="episodes", field="rate", console=console) as bar:
        # the policy's clock starts after its first chunk, which compiles the play
        policy = bar.add_task("policy", total=levels * episodes, rate="", start=False)
        task = bar.add_task("random policy", total=levels * episodes, rate="", start=False)
        policy_advance = rate_advance(bar, policy, "episodes", start_on_first=True)
        advance = rate_advance(bar, task, "episodes")

        def started(n: int) -> None:  # the clock starts with the random policy's first episodes
            if bar.tasks[task].start_time is None:
                bar.start_task(task)
            advance(n)

        result = cv.evaluate_cvar(root / str(iteration), generator=generator, levels=levels, episodes=episodes,
                                  alphas=chosen, seed=seed, progress=started, policy_progress=policy_advance)
    written = cv.write_cvar(out if out is not None else root.parent / f"cvar-{iteration}", result)
    print("\n".join(cv.cvar_lines(result)))  # the result, on stdout
    console.print("wrote " + ", ".join(str(p) for p in written))


def finetune(
    source: Annotated[str | None, typer.Option("--from", help="A run folder, a checkpoint folder or 'scratch'.")] = None,
    levels: Annotated[str | None, typer.Option(help="SUITE[,SUITE] or a folder / pool / suite file to fine-tune on.")] = None,
    steps: Annotated[int | None, typer.Option(help="Fine-tuning agent-steps per lane (default: the preset's).", callback=POSITIVE)] = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Run folder (created; must be new unless --resume).")] = None,
    mode: Annotated[str, typer.Option(help="multi: all levels together; single: each level alone.")] = "multi",
    critic_from: Annotated[str | None, typer.Option(help="Take the critic from this run's checkpoint (critic swap).")] = None,
    preset: Annotated[str | None, typer.Option(help="tiny, cpu or paper [default: cpu].")] = None,
    seeds: Annotated[int | None, typer.Option(help="Seeds of a --from scratch run [default: 1].", callback=POSITIVE)] = None,
    lr: Annotated[float | None, typer.Option(help="Adam learning rate, in (0, 1] (default 2.5e-4).", callback=LR)] = None,
    eval_every: Annotated[int | None, typer.Option(help="Iterations between evaluations on the fine-tuning levels.", callback=NON_NEGATIVE)] = None,
    eval_episodes: Annotated[int | None, typer.Option(help="Episodes per level (default: the preset's).", callback=POSITIVE)] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue the run in --out from its last checkpoint.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar.")] = False,
    tensorboard: Annotated[bool, typer.Option("--tensorboard", help="Also write TensorBoard event files to RUN_DIR/tensorboard (extra: tensorboard).")] = False,
    stop_after_chunks: Annotated[int | None, typer.Option(hidden=True, callback=POSITIVE)] = None,
) -> None:
    """Fine-tune a trained policy (or a fresh one) on given levels (thesis §5.3)."""
    from vsfl.experiments import finetune as ft

    if out is None:
        raise UserError("--out DIR is required")
    from vsfl.experiments.loop import check_run_folder

    check_run_folder(out)
    console = _console()
    if resume:
        spec, level_set = ft.load_run(out)
    else:
        spec, level_set = ft.resolve_spec(source, levels, steps, preset=preset or "cpu", mode=mode,
                                          critic_from=critic_from, seeds=seeds, lr=lr, eval_every=eval_every,
                                          eval_episodes=eval_episodes)
    critic = f", critic from {spec.critic_from}" if spec.critic_from else ""
    console.print(f"{'resuming' if resume else 'fine-tuning'} {spec.source}{critic} on {level_set.name} "
                  f"({level_set.size} levels, {spec.mode}-task): {spec.ppo.total_timesteps:,} steps per lane")
    _, finished = ft.finetune(spec, level_set, out, resume=resume, progress=not quiet,
                              stop_after_chunks=stop_after_chunks, console=console, tensorboard=tensorboard)
    console.print(f"{'finished' if finished else 'stopped (resume with --resume)'}: {out}")


def plot(
    runs: Annotated[list[Path], typer.Argument(metavar="RUN_DIR...", help="Training and fine-tuning run folders (a grid folder: its runs), and sweep folders (one run per method).")],
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Folder for the PNGs and summary.md.")] = None,
    label: Annotated[list[str] | None, typer.Option(help="Legend label per run, in order (repeatable).")] = None,
) -> None:
    """Zero-shot curves and box plots (Figures 5.3, 5.4), fine-tuning curves (5.6, 5.7, 5.8)."""
    from vsfl.experiments.grid import expand_runs
    from vsfl.experiments.plots import make_plots

    if out is None:
        raise UserError("--out DIR is required")
    written = make_plots(expand_runs(runs), out, label)
    print((out / "summary.md").read_text(), end="")
    _console().print("wrote " + ", ".join(str(p) for p in written))


def report(
    runs: Annotated[list[Path], typer.Argument(metavar="RUN_DIR|SWEEP_DIR...", help="Run folders, and sweep folders "
                                               "(a sweep.json listing runs, or run folders beneath).")],
    out: Annotated[Path | None, typer.Option("--out", "-o", help="The HTML file to write.")] = None,
    label: Annotated[list[str] | None, typer.Option(help="Legend label per run, in order (repeatable).")] = None,
    ground: Annotated[list[Path] | None, typer.Option(help="A `vsfl ground` output folder to include (repeatable).")] = None,
    title: Annotated[str | None, typer.Option(help="The report's title.")] = None,
) -> None:
    """One self-contained HTML file: every figure and table the runs support (Figures 5.3, 5.4,
    5.6-5.8, summary and bootstrap tables with the random-policy and solvable lines), the budget,
    the model and prompt that made each V- run's pool, stored evaluations, grounding figures."""
    import sys

    from vsfl.experiments.report import skipped_lines, write_report

    if out is None:
        raise UserError("-o REPORT.html is required")
    command = "vsfl " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["report"] else None
    skipped: list = []
    path = write_report(runs, out, label, ground or (), title, command, skipped)
    console = _console()
    if skipped:
        console.print(f"note: {len(skipped)} run(s) have no evaluation yet; the report names them and its figures "
                      "and tables skip them:", soft_wrap=True)
        for line in skipped_lines(skipped):
            console.print(f"  {line}", soft_wrap=True)
    console.print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")


def tensorboard_export(
    runs: Annotated[list[Path], typer.Argument(metavar="RUN_DIR...", help="Training and fine-tuning run folders.")],
) -> None:
    """Write TensorBoard event files of finished or running runs from their JSONL logs
    (RUN_DIR/tensorboard; view with `tensorboard --logdir RUN_DIR/tensorboard`)."""
    from vsfl.experiments.tensorboard import export_run

    for run_dir in runs:
        folder, count = export_run(run_dir)
        _console().print(f"{run_dir}: {count} log lines -> {folder}")


def register(app: typer.Typer) -> None:
    app.command("train")(train)
    app.command("eval")(evaluate)
    app.command("finetune")(finetune)
    app.command("plot")(plot)
    app.command("report")(report)
    app.command("tensorboard")(tensorboard_export)
