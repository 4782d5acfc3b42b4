"""`vsfl score POOL`: the VLM evaluator of thesis §5.4 (a 1-100 score per level) and its histogram."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from vsfl.checks import AT_LEAST_ONE, TEMPERATURE, number_range
from vsfl.commands.generate import (
    API_KEY_ENV_OPTION,
    BASE_URL_OPTION,
    CONCURRENCY_OPTION,
    MAX_RETRIES_OPTION,
    MAX_TOKENS_CHECK,
    MODEL_OPTION,
    PRICE_INPUT_OPTION,
    PRICE_OUTPUT_OPTION,
    STRUCTURED_OPTION,
    THREADS_OPTION,
    TIMEOUT_OPTION,
    VISION_OPTION,
    model_spec_from_options,
    terminate_as_interrupt,
)


def register(app: typer.Typer) -> None:
    @app.command("score")
    def score(
        pool: Path = typer.Argument(..., help="pool (or log) file whose accepted levels are scored"),
        output: Path | None = typer.Option(None, "-o", "--output", help="scores file (JSONL; default NAME.scores.jsonl beside the pool); resumable"),
        histogram: Path | None = typer.Option(None, "--histogram", help="histogram PNG (default NAME.scores.png)"),
        limit: int | None = typer.Option(None, "--limit", help="score only the first K levels of the pool", callback=number_range(**AT_LEAST_ONE)),
        temperature: float = typer.Option(0.4, "--temperature", help="sampling temperature in [0, 2] (the thesis: 0.4)", callback=number_range(**TEMPERATURE)),
        max_tokens: int | None = typer.Option(None, "--max-tokens", help="completion token cap (default none; 200 for the embedded model)", callback=MAX_TOKENS_CHECK),
        max_text_chars: int | None = typer.Option(None, "--max-text-chars", help="schema bound on think/evaluation length (default 60 for the embedded model)", callback=MAX_TOKENS_CHECK),
        tries: int = typer.Option(3, "--tries", help="tries per level when replies do not parse", callback=number_range(**AT_LEAST_ONE)),
        seed: int = typer.Option(0, "--seed"),
        base_url: str | None = BASE_URL_OPTION,
        model: str | None = MODEL_OPTION,
        api_key_env: str = API_KEY_ENV_OPTION,
        vision: bool | None = VISION_OPTION,
        structured: str = STRUCTURED_OPTION,
        concurrency: int | None = CONCURRENCY_OPTION,
        timeout: float | None = TIMEOUT_OPTION,
        max_retries: int = MAX_RETRIES_OPTION,
        price_input: float | None = PRICE_INPUT_OPTION,
        price_output: float | None = PRICE_OUTPUT_OPTION,
        threads: int = THREADS_OPTION,
    ) -> None:  # fmt: skip
        """Score every level of POOL from 1 to 100 with a VLM (temperature 0.4) and plot the
        histogram (thesis Figure 5.9). Run again to resume."""
        from rich.console import Console

        from vsfl.generators.vlm.evaluate import default_scores_path, plot_score_histogram, score_levels, score_summary
        from vsfl.generators.vlm.pool import load_pool
        from vsfl.generators.vlm.session import open_model
        from vsfl.progress import progress_bar

        terminate_as_interrupt()
        levels = load_pool(pool)
        if limit is not None:
            levels = levels[:limit]
        if not levels:
            from vsfl.errors import UserError

            raise UserError(f"{pool}: no accepted level to score")
        scores_path = output or default_scores_path(pool)
        spec = model_spec_from_options(
            base_url=base_url, model=model, api_key_env=api_key_env, vision=vision, structured=structured,
            concurrency=concurrency, timeout=timeout, max_retries=max_retries, price_input=price_input,
            price_output=price_output, threads=threads,
        )  # fmt: skip
        if spec.embedded:
            max_tokens = max_tokens if max_tokens is not None else 200
            max_text_chars = max_text_chars if max_text_chars is not None else 60
        console = Console(stderr=True)
        started = time.monotonic()
        totals = {"records": 0, "rejected": 0, "prompt": 0, "completion": 0, "cost": 0.0, "unknown_cost": 0}
        with open_model(spec, seed=seed) as session:
            progress = progress_bar("[bold]score", field="info", console=console, enabled=console.is_terminal)
            with progress:
                task = progress.add_task("score", total=len(levels), info="")

                def on_record(record: dict) -> None:
                    totals["records"] += 1
                    totals["rejected"] += record["status"] != "scored"
                    totals["prompt"] += record.get("prompt_tokens") or 0
                    totals["completion"] += record.get("completion_tokens") or 0
                    if record.get("cost_usd") is None:
                        totals["unknown_cost"] += 1
                    else:
                        totals["cost"] += record["cost_usd"]
                    progress.update(task, advance=record["status"] == "scored",
                                    info=f"replies {totals['records']} · unparsed {totals['rejected']}")  # fmt: skip

                scores = score_levels(
                    levels, session, scores_path, temperature=temperature, max_tokens=max_tokens,
                    max_text_chars=max_text_chars, seed=seed, max_tries_per_level=tries, on_record=on_record,
                )  # fmt: skip
            model_name = session.endpoint.model
        wanted = {level.stable_hash() for level in levels}
        values = [value for digest, value in scores.items() if digest in wanted]
        summary = score_summary(values)
        typer.echo(f"scores: {scores_path}  ({summary['count']} of {len(levels)} levels scored, "
                   f"{totals['records']} replies this run, {totals['rejected']} unparsed, {time.monotonic() - started:.0f} s)")  # fmt: skip
        if values:
            typer.echo(f"score mean {summary['mean']:.1f}, std {summary['std']:.1f}, min {summary['min']}, "
                       f"max {summary['max']}, share in [80, 90] {summary['share_80_90']:.0%}")  # fmt: skip
            figure = plot_score_histogram(values, histogram or scores_path.with_suffix(".png"), model=model_name)
            typer.echo(f"histogram: {figure}")
        if totals["prompt"] or totals["completion"]:
            cost = f"${totals['cost']:.4f}" + (
                f" + unknown for {totals['unknown_cost']}" if totals["unknown_cost"] else ""
            )
            typer.echo(f"tokens this run: {totals['prompt']} in, {totals['completion']} out; cost {cost}")
