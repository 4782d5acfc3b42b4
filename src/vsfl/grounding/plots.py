"""Pictures of the grounding metrics (matplotlib, Agg backend): the Figure 5.1 (left)
histogram of random-policy success rates, and the Figure 4.3 t-SNE of scene embeddings.

Every picture names the embedder or the policy it shows in its title or axis label.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def success_histogram(histograms: Mapping[str, dict], path: str | Path, rollouts: int) -> Path:
    """Grouped bars of the share of levels per success-rate bin (`SampleComplexity.histogram`),
    one colour per pool; bins "0%" and "100%" are exact. Returns the PNG path."""
    plt = _pyplot()
    names = list(histograms)
    labels = histograms[names[0]]["labels"]
    x = np.arange(len(labels))
    width = 0.8 / max(1, len(names))
    fig, ax = plt.subplots(figsize=(max(7.0, 0.55 * len(labels) * max(1, len(names)) ** 0.5), 4.2), dpi=120)
    for k, name in enumerate(names):
        counts = np.asarray(histograms[name]["counts"], float)
        share = 100 * counts / max(1.0, counts.sum())
        ax.bar(x + (k - (len(names) - 1) / 2) * width, share, width, label=f"{name} ({int(counts.sum())} levels)")
    ax.set_xticks(x, labels, rotation=45, ha="right")
    ax.set_xlabel(f"success rate of the uniform random policy ({rollouts} rollouts per level)")
    ax.set_ylabel("levels (%)")
    ax.set_title("Sample-complexity groundedness (cf. thesis Figure 5.1, left)")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def tsne_plot(points: np.ndarray, groups: Sequence[str], path: str | Path, embedder: str, seed: int) -> Path:
    """Scatter of 2-D t-SNE `points` (n, 2) coloured by `groups` (n names, first-seen order).
    Returns the PNG path."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.0, 6.0), dpi=120)
    order = list(dict.fromkeys(groups))
    groups = np.asarray(groups)
    markers = "osD^v<>ph*"
    for k, name in enumerate(order):
        mask = groups == name
        ax.scatter(
            points[mask, 0],
            points[mask, 1],
            s=12,
            alpha=0.75,
            marker=markers[k % len(markers)],
            label=f"{name} ({int(mask.sum())})",
        )
    ax.set_title(f"t-SNE of initial-scene embeddings: {embedder} (seed {seed})", fontsize=10)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(fontsize=8, markerscale=1.5)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path
