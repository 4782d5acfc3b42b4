"""The t-SNE of the training pool against the test suites (thesis Figure 4.3): scene embeddings
of every level, mapped to 2-D by scikit-learn's TSNE with a fixed seed, coloured by set.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from vsfl.errors import UserError

DEFAULT_PERPLEXITY = 30.0


def tsne_2d(embeddings: np.ndarray, seed: int = 0, perplexity: float = DEFAULT_PERPLEXITY) -> np.ndarray:
    """(n, 2) t-SNE coordinates of `embeddings` (n, d): cosine metric, PCA initialisation,
    `random_state=seed` (deterministic for the same input). The perplexity is capped below n.
    Raises `UserError` for fewer than 3 points."""
    from sklearn.manifold import TSNE

    n = embeddings.shape[0]
    if n < 3:
        raise UserError(f"t-SNE needs at least 3 levels, got {n}")
    perplexity = min(perplexity, (n - 1) / 3.0)
    model = TSNE(n_components=2, perplexity=perplexity, metric="cosine", init="pca", random_state=seed)
    return model.fit_transform(np.asarray(embeddings, np.float64)).astype(np.float32)


def sample_per_group(groups: Sequence[str], cap: int, seed: int = 0) -> np.ndarray:
    """Indices keeping at most `cap` points of each group (a seeded random subset, sorted), so a
    10,000-level pool does not drown the suites (and t-SNE stays fast)."""
    rng = np.random.default_rng(seed)
    groups = np.asarray(groups)
    keep = []
    for name in dict.fromkeys(groups.tolist()):
        members = np.flatnonzero(groups == name)
        if members.size > cap:
            members = np.sort(rng.choice(members, cap, replace=False))
        keep.append(members)
    return np.concatenate(keep)
