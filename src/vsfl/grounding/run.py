"""`vsfl ground`: both grounding metrics for one or more pools, written to a folder.

For each pool: the random policy's success rate per level (`sample_complexity`) and each
level's similarity to the in-context example (`embed`). Files written to ``out``:

* ``summary.json`` -- settings, and per pool both metrics' summaries and its file names;
* ``<pool>.levels.json`` -- per level: index, hash, successes, success rate, backend,
  similarity (and the skip reason of a level the JAX backend refused);
* ``<pool>.histogram.png`` -- Figure 5.1 (left) for that pool;
* ``<pool>.rollouts.npz`` -- the per-episode outcomes, also the checkpoint a rerun resumes from;
* with several pools: ``comparison.json`` / ``comparison.md`` (the §5.1 table) and
  ``histogram.png`` (all pools side by side);
* with ``tsne``: ``tsne.png`` / ``tsne.json`` (Figure 4.3: the pools against the test suites).

Each file is written whole, once its numbers are final; a killed run leaves the checkpoints, and
the same command resumes.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vsfl.errors import UserError
from vsfl.game.level import Level
from vsfl.grounding import plots
from vsfl.grounding.embed import DEFAULT_CLIP_MODEL, SemanticGroundedness, make_embedder, semantic_groundedness
from vsfl.grounding.pools import Pool, unique_names
from vsfl.grounding.sample_complexity import DEFAULT_ROLLOUTS, SampleComplexity, random_policy_success
from vsfl.grounding.tsne import sample_per_group, tsne_2d

ProgressFactory = Callable[[str, int, str], Callable[[int], None]]
"""(description, total, unit) -> advance(n): how the caller shows progress."""

TSNE_CAP_PER_SET = 1000
"""At most this many levels of each set enter the t-SNE (a seeded subset)."""

SUMMARY_VERSION = 1


@dataclasses.dataclass
class PoolReport:
    name: str
    pool: Pool
    sample_complexity: SampleComplexity
    semantic: SemanticGroundedness

    def row(self) -> dict[str, Any]:
        """The pool's row of the §5.1 comparison table."""
        sc, sem = self.sample_complexity.summary(), self.semantic.summary()
        return {
            "pool": self.name,
            "levels": sc["levels"],
            "levels_played": sc["levels_played"],
            "random_share_zero": sc["share_zero"],
            "random_share_full": sc["share_full"],
            "random_mean_success": sc["mean_success"],
            "similarity_mean": sem["mean"],
            "similarity_std": sem["std"],
            "similarity_min": sem["min"],
            "similarity_max": sem["max"],
            "embedder": sem["embedder"],
        }


def _file_stem(name: str) -> str:
    return re.sub(r"[^\w.-]+", "_", name) or "pool"


def _noop(*_args):
    return lambda n: None


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def comparison_markdown(rows: Sequence[dict[str, Any]], rollouts: int, example: str) -> str:
    """The §5.1 comparison as a markdown table; the similarity columns name the embedder."""
    embedders = sorted({row["embedder"] for row in rows})
    embedder = embedders[0] if len(embedders) == 1 else " / ".join(embedders)

    def pct(v):
        return "n/a" if v is None else f"{100 * v:.1f}%"

    def num(v):
        return "n/a" if v is None else f"{v:.4f}"

    lines = [
        (
            f"Random policy: uniform over the 7 actions every 0.4 s decision, {rollouts} rollouts per level. "
            f"Similarity: cosine of {embedder} embeddings of the initial scene to the example ({example})."
        ),
        "",
        "| pool | levels | random 0% | random 100% | random mean success | similarity mean | std | min | max |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        played = row["levels"] if row["levels_played"] == row["levels"] else f"{row['levels_played']}/{row['levels']}"
        lines.append(
            f"| {row['pool']} | {played} | {pct(row['random_share_zero'])} | {pct(row['random_share_full'])} | "
            f"{pct(row['random_mean_success'])} | {num(row['similarity_mean'])} | {num(row['similarity_std'])} | "
            f"{num(row['similarity_min'])} | {num(row['similarity_max'])} |"
        )
    return "\n".join(lines) + "\n"


def ground_pools(
    pools: Sequence[Pool],
    out: str | Path,
    example: tuple[str, Level],
    rollouts: int = DEFAULT_ROLLOUTS,
    seed: int = 0,
    embedder_kind: str = "pixel",
    clip_weights: str | None = None,
    clip_model: str = DEFAULT_CLIP_MODEL,
    tsne: bool = False,
    pymunk_fallback: bool = False,
    lanes_per_device: int = 2048,
    progress: ProgressFactory = _noop,
    log: Callable[[str], None] = lambda line: None,
) -> dict[str, Any]:
    """Ground every pool, write the files (module docstring) and return the summary dict."""
    if not pools:
        raise UserError("no pool given")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out: {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    embedder = make_embedder(embedder_kind, clip_weights, clip_model)
    example_name, example_level = example
    example_embedding = embedder.embed([example_level])[0]
    names = unique_names(list(pools))
    reports: list[PoolReport] = []
    summary: dict[str, Any] = {
        "version": SUMMARY_VERSION,
        "rollouts_per_level": rollouts,
        "seed": seed,
        "policy": "uniform random over the 7 actions at every policy decision (0.4 s = 24 frames at 60 fps), 15 s",
        "example": {"name": example_name, "hash": example_level.stable_hash()},
        "embedder": embedder.name,
        "embedder_is_clip": bool(embedder.is_clip),
        "pools": {},
    }
    embeddings: dict[str, np.ndarray] = {}
    for name, pool in zip(names, pools):
        stem = _file_stem(name)
        log(f"{name}: {len(pool.levels)} levels ({pool.source})")
        sc = random_policy_success(
            pool.levels,
            rollouts=rollouts,
            seed=seed,
            lanes_per_device=lanes_per_device,
            pymunk_fallback=pymunk_fallback,
            checkpoint=out / f"{stem}.rollouts.npz",
            progress=progress(f"{name}: random-policy rollouts", len(pool.levels) * rollouts, "episodes"),
        )
        level_embeddings = embedder.embed(
            pool.levels, progress=progress(f"{name}: embeddings", len(pool.levels), "levels")
        )
        embeddings[name] = level_embeddings
        sem = semantic_groundedness(level_embeddings, example_embedding, embedder)
        report = PoolReport(name, pool, sc, sem)
        reports.append(report)

        rates = sc.success_rates
        per_level = [
            {
                "index": i,
                "hash": level.stable_hash(),
                "successes": int(sc.successes[i]) if sc.successes[i] >= 0 else None,
                "success_rate": None if np.isnan(rates[i]) else float(rates[i]),
                "backend": sc.backend[i],
                "similarity": float(sem.similarities[i]),
                **({"skipped": sc.skipped[i]} if i in sc.skipped else {}),
            }
            for i, level in enumerate(pool.levels)
        ]
        _write_json(
            out / f"{stem}.levels.json",
            {
                "pool": name,
                "source": pool.source,
                "rollouts": rollouts,
                "seed": seed,
                "embedder": embedder.name,
                "levels": per_level,
            },
        )
        plots.success_histogram({name: sc.histogram()}, out / f"{stem}.histogram.png", rollouts)
        summary["pools"][name] = {
            "source": pool.source,
            "sample_complexity": sc.summary(),
            "semantic": sem.summary(),
            "files": {
                "levels": f"{stem}.levels.json",
                "histogram": f"{stem}.histogram.png",
                "rollouts": f"{stem}.rollouts.npz",
            },
        }
        _write_json(out / "summary.json", summary)

    rows = [r.row() for r in reports]
    summary["comparison"] = rows
    if len(reports) > 1:
        _write_json(
            out / "comparison.json",
            {"rollouts_per_level": rollouts, "example": example_name, "embedder": embedder.name, "rows": rows},
        )
        (out / "comparison.md").write_text(comparison_markdown(rows, rollouts, example_name), encoding="utf-8")
        plots.success_histogram(
            {r.name: r.sample_complexity.histogram() for r in reports}, out / "histogram.png", rollouts
        )
        summary["files"] = {"comparison": ["comparison.json", "comparison.md"], "histogram": "histogram.png"}
    if tsne:
        summary["tsne"] = _write_tsne(out, embeddings, embedder, seed, progress, log)
    _write_json(out / "summary.json", summary)
    return summary


def _write_tsne(
    out: Path,
    embeddings: dict[str, np.ndarray],
    embedder,
    seed: int,
    progress: ProgressFactory,
    log: Callable[[str], None],
) -> dict[str, Any]:
    """Embed the present test suites, run t-SNE on pools + suites, write tsne.png / tsne.json."""
    from vsfl.generators import list_suites, load_suite

    sets = dict(embeddings)
    for info in list_suites():
        if info.present and info.name not in sets:
            levels = [level for _, level in load_suite(info.name)]
            sets[f"test: {info.name}"] = embedder.embed(
                levels, progress=progress(f"suite {info.name}: embeddings", len(levels), "levels")
            )
    groups = [name for name, e in sets.items() for _ in range(e.shape[0])]
    stacked = np.concatenate(list(sets.values()))
    keep = sample_per_group(groups, TSNE_CAP_PER_SET, seed)
    log(f"t-SNE of {keep.size} levels ({', '.join(sets)})")
    points = tsne_2d(stacked[keep], seed=seed)
    kept_groups = [groups[i] for i in keep]
    plots.tsne_plot(points, kept_groups, out / "tsne.png", embedder.name, seed)
    _write_json(
        out / "tsne.json",
        {
            "embedder": embedder.name,
            "seed": seed,
            "points": [{"set": g, "x": float(p[0]), "y": float(p[1])} for g, p in zip(kept_groups, points)],
        },
    )
    return {
        "png": "tsne.png",
        "json": "tsne.json",
        "sets": {name: int(e.shape[0]) for name, e in sets.items()},
        "points": int(keep.size),
    }
