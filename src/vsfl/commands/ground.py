"""`vsfl ground` and `vsfl bench ground`.

    vsfl ground POOL [POOL ...] --out DIR [--rollouts 500] [--example LEVEL.json]
                [--embedder pixel|clip] [--clip-weights PATH|TAG] [--tsne] [--pymunk]

POOL: a pool .jsonl, a .json list of levels or suite file, a folder of level .json files, a
suite name, or GENERATOR:N[:SEED] (see `vsfl.grounding.pools`). Writes DIR/summary.json, per
pool DIR/<pool>.levels.json and DIR/<pool>.histogram.png, with several pools the §5.1
comparison (DIR/comparison.json, .md, DIR/histogram.png), with --tsne DIR/tsne.png; prints the
comparison table. A rerun with the same arguments resumes from the per-pool checkpoints.
(`vsfl bench ground`, the grounding speed, is in `vsfl.commands.bench`.)
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from vsfl.commands import simulation_only


def _progress_factory(progress):
    def factory(description: str, total: int, unit: str):
        task = progress.add_task(description, total=total, rate="")

        def advance(n: int) -> None:
            progress.advance(task, n)
            t = progress.tasks[task]
            if t.elapsed:
                progress.update(task, rate=f"{t.completed / t.elapsed:,.0f} {unit}/s")

        return advance

    return factory


def _progress(console):
    from vsfl.progress import progress_bar

    return progress_bar(console=console)


def comparison_table(rows, rollouts: int, embedder: str):
    """The §5.1 comparison as a rich Table (similarity columns name the embedder)."""
    from rich.markup import escape
    from rich.table import Table

    def pct(v):
        return "n/a" if v is None else f"{100 * v:.1f}%"

    def num(v):
        return "n/a" if v is None else f"{v:.4f}"

    table = Table(
        title=escape(
            f"Grounding: random policy ({rollouts} rollouts/level) and similarity to the example [{embedder}]"
        ),
        caption=escape(f"sim.: cosine similarity of {embedder} embeddings of the initial scene"),
    )
    for col in (
        "pool",
        "levels",
        "random 0%",
        "random 100%",
        "random mean",
        "sim. mean",
        "sim. std",
        "sim. min",
        "sim. max",
    ):
        table.add_column(col, justify="left" if col == "pool" else "right", overflow="fold")
    for row in rows:
        played = (
            str(row["levels"]) if row["levels_played"] == row["levels"] else f"{row['levels_played']}/{row['levels']}"
        )
        table.add_row(
            row["pool"],
            played,
            pct(row["random_share_zero"]),
            pct(row["random_share_full"]),
            pct(row["random_mean_success"]),
            num(row["similarity_mean"]),
            num(row["similarity_std"]),
            num(row["similarity_min"]),
            num(row["similarity_max"]),
        )
    return table


def ground(
    pools: Annotated[
        list[str],
        typer.Argument(
            metavar="POOL...",
            help="Pool .jsonl, .json list, folder of level .json files, suite name, or GENERATOR:N[:SEED].",
        ),
    ],
    out: Annotated[Path, typer.Option("--out", "-o", metavar="DIR", help="Output folder (created).")],
    rollouts: Annotated[int, typer.Option(min=1, help="Random-policy episodes per level.")] = 500,
    example: Annotated[
        Path | None,
        typer.Option(
            metavar="LEVEL.json",
            help="In-context example the similarity is measured to (default: the template hole_hard).",
        ),
    ] = None,
    embedder: Annotated[
        str,
        typer.Option(
            help="Scene embedder: 'pixel' (offline, not CLIP) or 'clip' (needs --clip-weights and the 'clip' extra)."
        ),
    ] = "pixel",
    clip_weights: Annotated[
        str | None,
        typer.Option(
            metavar="PATH|TAG",
            help="open_clip weights for --clip-model: a "
            "local checkpoint file, or a pretrained tag where a hub is "
            "reachable.",
        ),
    ] = None,
    clip_model: Annotated[str, typer.Option(help="open_clip model name.")] = "ViT-B-32",
    tsne: Annotated[bool, typer.Option("--tsne", help="Also the t-SNE of the pools against the test suites.")] = False,
    pymunk: Annotated[
        bool,
        typer.Option("--pymunk", help="Play levels the JAX backend refuses on pymunk (slow) instead of skipping them."),
    ] = False,
    seed: Annotated[int, typer.Option(help="Seed of the random actions (and of the t-SNE).")] = 0,
    lanes: Annotated[int, typer.Option(min=1, help="Episodes in flight per device.")] = 2048,
) -> None:
    """Grounding metrics of level pools (thesis §4.1, §5.1): the uniform random policy's success
    rate per level, and the similarity of each level's initial scene to the example."""
    from rich.console import Console

    from vsfl.grounding.pools import load_example, load_levels
    from vsfl.grounding.run import ground_pools

    loaded = [load_levels(spec) for spec in pools]
    example_level = load_example(None if example is None else str(example))
    console = Console()
    with _progress(console) as progress:
        summary = ground_pools(
            loaded,
            out,
            example_level,
            rollouts=rollouts,
            seed=seed,
            embedder_kind=embedder,
            clip_weights=clip_weights,
            clip_model=clip_model,
            tsne=tsne,
            pymunk_fallback=pymunk,
            lanes_per_device=lanes,
            progress=_progress_factory(progress),
            log=progress.console.print,
        )
    for name, entry in summary["pools"].items():
        skipped = entry["sample_complexity"]["skipped"]
        if skipped:
            first = next(iter(skipped.values()))
            console.print(
                f"{name}: {len(skipped)} level(s) skipped by the JAX backend (e.g. {first}); "
                "--pymunk plays them on pymunk"
            )
    console.print(comparison_table(summary["comparison"], rollouts, summary["embedder"]))
    console.print(
        f"wrote {out}/summary.json"
        + (", comparison.json, comparison.md" if len(loaded) > 1 else "")
        + (", tsne.png" if tsne else "")
    )


def register(app: typer.Typer) -> None:
    app.command("ground")(ground)
    simulation_only("ground")

