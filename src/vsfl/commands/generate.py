"""`vsfl generate`: fill a level pool with a VLM or a non-VLM generator (resumable)."""

from __future__ import annotations

import signal
import time
from pathlib import Path
from typing import Any, Self

import typer

from vsfl.checks import AT_LEAST_ONE, PRICE, TEMPERATURE, TIMEOUT, number_range
from vsfl.errors import UserError

GENERATORS = ("vlm", "random", "procedural-shift", "procedural-rotate")

EMBEDDED_DEFAULTS = {"variant": "variation-think", "max_tokens": 400, "max_text_chars": 60, "radius": (5, 60),
                     "min_blocks": 4}  # fmt: skip
"""Settings for the embedded Gemma 3 270M: short free-text fields, a completion cap, a ball
radius kept in 5..60 px (the base model otherwise writes radii like 200) and at least 4 blocks
(left free it mostly writes the example's first two blocks and nothing below them)."""
REMOTE_DEFAULTS = {"variant": "variation-visual-think", "max_tokens": None, "max_text_chars": None, "radius": None,
                   "min_blocks": 1}  # fmt: skip


def terminate_as_interrupt() -> None:
    """Turn SIGTERM into KeyboardInterrupt so that `kill PID` stops the embedded server and
    closes the pool files like Ctrl-C does."""

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    try:
        signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread (e.g. under a test runner)
        pass


# Options shared with `vsfl score`.
def model_spec_from_options(
    *,
    base_url: str | None,
    model: str | None,
    api_key_env: str,
    vision: bool | None,
    structured: str,
    concurrency: int | None,
    timeout: float | None,
    max_retries: int,
    price_input: float | None,
    price_output: float | None,
    threads: int,
    servers: int = 1,
):
    from vsfl.generators.vlm.session import ModelSpec

    return ModelSpec(
        base_url=base_url,
        model=model,
        api_key_env=api_key_env or None,
        vision=vision,
        structured=structured,
        concurrency=concurrency,
        timeout_s=timeout,
        max_retries=max_retries,
        price_input=price_input,
        price_output=price_output,
        embedded_threads=threads,
        embedded_servers=servers,
    )


BASE_URL_OPTION = typer.Option(
    None, "--base-url", help="OpenAI-compatible endpoint, e.g. https://api.openai.com/v1 or http://127.0.0.1:8000/v1; "
    "default: vsfl's embedded Gemma 3 270M (needs the vlm-local extra)")  # fmt: skip
MODEL_OPTION = typer.Option(
    None, "--model", help="model name on that server (required with --base-url), e.g. gpt-4.1-2025-04-14"
)
API_KEY_ENV_OPTION = typer.Option("OPENAI_API_KEY", "--api-key-env", help="environment variable that holds the API key")
VISION_OPTION = typer.Option(None, "--vision/--no-vision", help="declare whether the model can see images "
                             "(default: yes for gpt-4.1/gpt-4o/gpt-5/o3/o4, no otherwise; never for the embedded model)")  # fmt: skip
STRUCTURED_OPTION = typer.Option("auto", "--structured", help="structured output: auto | openai | llama-cpp | gbnf | none "
                                 "(auto: gbnf for the embedded model, none = the thesis' tags elsewhere)")  # fmt: skip
CONCURRENCY_OPTION = typer.Option(
    None, "--concurrency", help="requests in flight (default 4; 1 for the embedded model)",
    callback=number_range(**AT_LEAST_ONE),
)
TIMEOUT_OPTION = typer.Option(None, "--timeout", help="per-request timeout in seconds, > 0 (default 120; 600 embedded)",
                              callback=number_range(**TIMEOUT))
MAX_RETRIES_OPTION = typer.Option(6, "--max-retries", help="retries per request on 429, 5xx, timeouts (0-100)",
                                  callback=number_range(minimum=0, maximum=100))
PRICE_INPUT_OPTION = typer.Option(
    None, "--price-input", help="US$ per 1M input tokens (default: known list price, else unknown)",
    callback=number_range(**PRICE),
)
PRICE_OUTPUT_OPTION = typer.Option(None, "--price-output", help="US$ per 1M output tokens",
                                   callback=number_range(**PRICE))
SERVERS_OPTION = typer.Option(
    1, "--servers", help="embedded llama servers run side by side (requests spread over them)",
    callback=number_range(**AT_LEAST_ONE),
)
THREADS_OPTION = typer.Option(
    1,
    "--threads",
    help="CPU threads of the embedded llama server (1: on a shared 2-core machine more threads spin and run ~10x slower)",
    callback=number_range(**AT_LEAST_ONE),
)
MAX_TOKENS_CHECK = number_range(**AT_LEAST_ONE)
"""--max-tokens and --max-text-chars: at least 1 (of generate and score)."""


def _summary_lines(stats: Any, *, target: int, accepted: int, before_attempts: int, before_accepted: int,
                   elapsed_s: float, pool: Path, log: Path) -> list[str]:  # fmt: skip
    rejected = sum(stats.rejected.values())
    reasons = ", ".join(f"{reason} {count}" for reason, count in stats.rejected.most_common()) or "none"
    lines = [
        f"pool: {pool}  (log: {log})",
        f"accepted: {accepted} / {target} wanted  (+{accepted - before_accepted} this run)",
        f"attempts: {stats.attempts}  (+{stats.attempts - before_attempts} this run, {elapsed_s:.0f} s)",
        f"rejected: {rejected}  ({reasons})",
    ]
    if stats.prompt_tokens or stats.completion_tokens:
        lines.append(f"tokens: {stats.prompt_tokens} in, {stats.completion_tokens} out")
        cost = f"cost: ${stats.cost_usd:.4f}"
        if stats.cost_unknown:
            cost += f" + unknown for {stats.cost_unknown} attempts (pass --price-input/--price-output)"
        lines.append(cost)
    return lines


class _Progress:
    """A rich progress bar on stderr (accepted / wanted, rate, ETA), or a line every
    `every` records when stderr is not a terminal (background jobs)."""

    def __init__(self, target: int, already: int, every: int = 10):
        from rich.console import Console

        from vsfl.progress import progress_bar

        self.console = Console(stderr=True)
        self.every = every
        self.count = 0
        self.started = time.monotonic()
        self.already = already
        self.live = self.console.is_terminal
        self.progress = progress_bar("[bold]generate", field="info", console=self.console, enabled=self.live)
        self.task = self.progress.add_task("generate", total=target, completed=already, info="")

    def __enter__(self) -> Self:
        self.progress.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.progress.__exit__(*exc)

    def update(self, record: dict[str, Any], writer: Any) -> None:
        self.count += 1
        stats = writer.stats
        minutes = max(time.monotonic() - self.started, 1e-9) / 60.0
        rate = (writer.accepted - self.already) / minutes
        info = f"attempts {stats.attempts} · rejected {sum(stats.rejected.values())} · {rate:.2f}/min"
        self.progress.update(self.task, completed=writer.accepted, info=info)
        if not self.live and self.count % self.every == 0:
            self.console.print(f"generate: {writer.accepted} accepted, {info}", highlight=False)


def register(app: typer.Typer) -> None:
    @app.command("generate")
    def generate(
        output: Path = typer.Option(..., "-o", "--output", help="pool file (JSONL, accepted levels); the log of every attempt goes beside it as NAME.log.jsonl"),
        num: int = typer.Option(100, "-n", "--num", help="accepted (distinct, valid) levels wanted in the pool", callback=number_range(**AT_LEAST_ONE)),
        generator: str = typer.Option("vlm", "--generator", "-g", help="vlm | random | procedural-shift | procedural-rotate"),
        seed: int = typer.Option(0, "--seed", help="run seed (VLM: each attempt's seed derives from it and the attempt index)"),
        log: Path | None = typer.Option(None, "--log", help="log file (default NAME.log.jsonl beside the pool)"),
        template: str | None = typer.Option(None, "--template", "--variant", help="prompt variant: naive | variation | variation-think | variation-visual | variation-visual-think | shift | rotate (default variation-visual-think; variation-think for the embedded model)"),
        example: Path | None = typer.Option(None, "--example", help="in-context example level (JSON); default the thesis template hole_hard"),
        example_name: str | None = typer.Option(None, "--example-name", help="the example's name in the prompt (default: the file's stem)"),
        temperature: float = typer.Option(1.0, "--temperature", help="sampling temperature in [0, 2] (the thesis: 1.0)", callback=number_range(**TEMPERATURE)),
        max_tokens: int | None = typer.Option(None, "--max-tokens", help="completion token cap (default: none; 400 for the embedded model)", callback=MAX_TOKENS_CHECK),
        max_text_chars: int | None = typer.Option(None, "--max-text-chars", help="schema bound on think/description length (structured output only; default 60 for the embedded model)", callback=MAX_TOKENS_CHECK),
        radius_min: int | None = typer.Option(None, "--radius-min", help="schema bound on the ball radius (structured output only; embedded default 5)", callback=number_range(**AT_LEAST_ONE)),
        radius_max: int | None = typer.Option(None, "--radius-max", help="schema bound on the ball radius (structured output only; embedded default 60)", callback=number_range(**AT_LEAST_ONE)),
        min_blocks: int | None = typer.Option(None, "--min-blocks", help="schema bound: at least this many blocks, 1-11 (structured output only; embedded default 4)", callback=number_range(minimum=1, maximum=11)),
        max_attempts: int | None = typer.Option(None, "--max-attempts", help="stop after this many attempts in the log (default 5 N + 20)", callback=number_range(**AT_LEAST_ONE)),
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
        servers: int = SERVERS_OPTION,
    ) -> None:  # fmt: skip
        """Fill POOL with N distinct valid levels; run it again on the same POOL to resume.

        Every attempt becomes a record in the log (accepted, or rejected with a reason); the
        pool holds the accepted ones. Ends with a summary: accepted, rejected by reason, tokens
        and cost.
        """
        from vsfl.generators.vlm.pool import PoolWriter

        if generator not in GENERATORS:
            raise UserError(f"unknown generator {generator!r}; choose one of: {', '.join(GENERATORS)}")
        if num < 1:
            raise UserError(f"-n must be >= 1, got {num}")
        terminate_as_interrupt()
        started = time.monotonic()
        with PoolWriter(output, log, durable=generator == "vlm") as writer:
            before_attempts, before_accepted = writer.stats.attempts, writer.accepted
            if writer.recovered:
                typer.echo(f"recovered {writer.recovered} accepted record(s) from the log into {output}", err=True)
            with _Progress(num, writer.accepted) as progress:
                if generator == "vlm":
                    _run_vlm(writer, progress, num=num, seed=seed, template=template, example=example,
                             example_name=example_name, temperature=temperature, max_tokens=max_tokens,
                             max_text_chars=max_text_chars, radius_min=radius_min, radius_max=radius_max,
                             min_blocks=min_blocks, max_attempts=max_attempts if max_attempts is not None else 5 * num + 20,
                             spec=model_spec_from_options(
                                 base_url=base_url, model=model, api_key_env=api_key_env, vision=vision,
                                 structured=structured, concurrency=concurrency, timeout=timeout,
                                 max_retries=max_retries, price_input=price_input, price_output=price_output,
                                 threads=threads, servers=servers))  # fmt: skip
                else:
                    from vsfl.generators.vlm.run import generate_sampled_pool

                    generate_sampled_pool(writer, generator, seed=seed, target=num, on_record=progress.update)
            lines = _summary_lines(writer.stats, target=num, accepted=writer.accepted, before_attempts=before_attempts,
                                   before_accepted=before_accepted, elapsed_s=time.monotonic() - started,
                                   pool=writer.pool_path, log=writer.log_path)  # fmt: skip
            short = writer.accepted < num
        for line in lines:
            typer.echo(line)
        if short:
            typer.echo(f"vsfl: the pool holds fewer than {num} levels: the attempt budget is spent "
                       "(raise --max-attempts and run again to continue)", err=True)  # fmt: skip
            raise typer.Exit(1)


def _run_vlm(writer: Any, progress: _Progress, *, num: int, seed: int, template: str | None, example: Path | None,
             example_name: str | None, temperature: float, max_tokens: int | None, max_text_chars: int | None,
             radius_min: int | None, radius_max: int | None, min_blocks: int | None, max_attempts: int,
             spec: Any) -> None:  # fmt: skip
    from vsfl.game.builtin import TEMPLATE_NAME
    from vsfl.game.builtin import template as builtin_template
    from vsfl.game.level import Level
    from vsfl.generators.vlm.prompts import get_variant
    from vsfl.generators.vlm.run import VlmGenerationSettings, generate_vlm_pool
    from vsfl.generators.vlm.schemas import FULL_RADIUS_RANGE
    from vsfl.generators.vlm.session import open_model

    defaults = EMBEDDED_DEFAULTS if spec.embedded else REMOTE_DEFAULTS
    variant = get_variant(template or defaults["variant"]).name
    if example is None:
        example_level, name = builtin_template(), example_name or TEMPLATE_NAME
    else:
        example_level, name = Level.load(example).check(str(example)), example_name or example.stem
    radius = defaults["radius"] or FULL_RADIUS_RANGE
    radius = (radius_min if radius_min is not None else radius[0], radius_max if radius_max is not None else radius[1])
    if min_blocks is not None and not 1 <= min_blocks <= 11:
        raise UserError(f"--min-blocks must be in [1, 11], got {min_blocks}")
    if not 1 <= radius[0] <= radius[1]:
        raise UserError(f"the radius bounds must satisfy 1 <= --radius-min <= --radius-max, got {radius}")
    settings = VlmGenerationSettings(
        variant=variant,
        example=example_level,
        example_name=name,
        temperature=temperature,
        max_tokens=max_tokens if max_tokens is not None else defaults["max_tokens"],
        max_text_chars=max_text_chars if max_text_chars is not None else defaults["max_text_chars"],
        radius_range=radius,
        min_blocks=min_blocks if min_blocks is not None else defaults["min_blocks"],
        seed=seed,
    )
    if writer.accepted >= num or writer.stats.attempts >= max_attempts:
        return  # nothing to do: no model to start
    with open_model(spec, seed=seed) as session:
        generate_vlm_pool(writer, session, settings, target=num, max_attempts=max_attempts, on_record=progress.update)
