"""Grounding metrics of level pools (thesis §4.1, §5.1, Figure 4.3).

* sample-complexity groundedness: the uniform random policy's success rate per level
  (`random_policy_success`; the batched work queue is `random_policy.play_random_policy`,
  its early stopping `early_stop`);
* semantic groundedness: cosine similarity of initial-scene embeddings to the in-context
  example (`embed`: the offline ``pixel-pyramid (not CLIP)`` embedder, or CLIP via open_clip);
* the t-SNE of pools against the test suites (`tsne`), pictures (`plots`);
* `run.ground_pools`: all of it for `vsfl ground`; `bench`: the speed benchmark.
"""

from vsfl.grounding.embed import ClipEmbedder, PixelPyramidEmbedder, make_embedder, semantic_groundedness
from vsfl.grounding.random_policy import OUTCOMES, QueueSettings, play_random_policy
from vsfl.grounding.sample_complexity import SampleComplexity, random_policy_success

__all__ = [
    "OUTCOMES",
    "ClipEmbedder",
    "PixelPyramidEmbedder",
    "QueueSettings",
    "SampleComplexity",
    "make_embedder",
    "play_random_policy",
    "random_policy_success",
    "semantic_groundedness",
]
