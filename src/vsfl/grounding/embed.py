"""Scene embeddings of a level's rendered initial scene, and semantic groundedness (thesis §4.1,
Table 5.1): the cosine similarity between a level's embedding and the in-context example's.

Two embedders, each carrying a `name` that every output prints beside its numbers:

* `PixelPyramidEmbedder` -- the offline default, named ``pixel-pyramid (not CLIP)``. A
  deterministic, training-free image feature: the scene rendered at 128 x 128
  (`vsfl.game.render.render_level`, I-PHYRE's picture) is split into one mask per object
  class by colour (ball, eliminable block, fixed block, dynamic block, joint/spring); each
  mask is average-pooled onto a spatial pyramid of 2 x 2, 4 x 4, 8 x 8, 16 x 16 and 32 x 32
  cells; each (class, scale) block is L2-normalised (an empty class stays zero) and the
  concatenation is L2-normalised. Identical scenes give similarity 1; moving objects moves
  mass between cells, so similarity falls smoothly with displacement, first at the fine
  scales, then at the coarse ones. All entries are >= 0, so similarities lie in [0, 1].
  It is not CLIP: its numbers are not comparable with the thesis' Table 5.1.
* `ClipEmbedder` -- CLIP image embeddings through open_clip (the ``clip`` extra), from weights
  the user has: a local checkpoint file, or a pretrained tag where a hub is reachable
  (``--clip-weights``). Named ``CLIP <model> (<weights>)``. Built without weights it is an
  untrained network (plumbing tests only) and is named so.

Embeddings are float32 (n, d) with unit rows.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from vsfl import constants as C
from vsfl.errors import UserError
from vsfl.game.level import Level
from vsfl.game.render import render_level

PIXEL_EMBEDDER_NAME = "pixel-pyramid (not CLIP)"
CLIP_INSTALL_HINT = (
    "CLIP embeddings need the 'clip' extra: pip install 'vsfl[clip]' "
    "(open_clip_torch==3.3.0, torch==2.13.0, torchvision==0.28.0, timm==1.0.31)"
)
DEFAULT_CLIP_MODEL = "ViT-B-32"

CLASS_COLOURS: dict[str, tuple[tuple[int, int, int], ...]] = {
    "ball": (C.BALL_COLOUR, C.BALL_ANGLE_LINE_COLOUR),
    "eliminable": (C.ELIMINABLE_COLOUR,),
    "fixed": (C.FIXED_COLOUR,),
    "dynamic": (C.DYNAMIC_COLOUR,),
    "constraint": (C.CONSTRAINT_COLOUR,),
}
"""Object class -> the render colours that belong to it (the rest is background)."""


def class_masks(image: np.ndarray) -> np.ndarray:
    """(classes, H, W) float32 masks of an RGB picture (H, W, 3) uint8, in `CLASS_COLOURS`
    order: each pixel goes to the class of its nearest palette colour, background included."""
    palette = [C.BACKGROUND_COLOUR]
    owner = [-1]
    for k, colours in enumerate(CLASS_COLOURS.values()):
        palette.extend(colours)
        owner.extend([k] * len(colours))
    pixels = image.reshape(-1, 3).astype(np.int32)
    dist = ((pixels[:, None, :] - np.asarray(palette, np.int32)[None, :, :]) ** 2).sum(-1)
    cls = np.asarray(owner)[np.argmin(dist, axis=1)]
    masks = np.stack([(cls == k) for k in range(len(CLASS_COLOURS))]).astype(np.float32)
    return masks.reshape(len(CLASS_COLOURS), *image.shape[:2])


@dataclasses.dataclass(frozen=True)
class PixelPyramidEmbedder:
    """The offline default (see the module docstring). Deterministic and training-free."""

    image_size: int = 128
    grids: tuple[int, ...] = (2, 4, 8, 16, 32)
    name: str = PIXEL_EMBEDDER_NAME
    is_clip: bool = False

    def __post_init__(self):
        if any(self.image_size % g for g in self.grids):
            raise ValueError(f"image_size {self.image_size} must be divisible by every grid size {self.grids}")

    @property
    def dim(self) -> int:
        return len(CLASS_COLOURS) * sum(g * g for g in self.grids)

    def embed_image(self, image: np.ndarray) -> np.ndarray:
        """(dim,) float32 unit embedding of an RGB picture of `image_size` pixels."""
        masks = class_masks(image)
        blocks = []
        for mask in masks:
            for g in self.grids:
                cell = self.image_size // g
                pooled = mask.reshape(g, cell, g, cell).mean(axis=(1, 3)).reshape(-1)
                norm = np.linalg.norm(pooled)
                blocks.append(pooled / norm if norm > 0 else pooled)
        vector = np.concatenate(blocks)
        return (vector / np.linalg.norm(vector)).astype(np.float32)

    def embed(self, levels: Sequence[Level], progress: Callable[[int], None] | None = None) -> np.ndarray:
        """(n, dim) float32 unit embeddings of the levels' initial scenes."""
        out = np.zeros((len(levels), self.dim), np.float32)
        for i, level in enumerate(levels):
            out[i] = self.embed_image(np.asarray(render_level(level, size=self.image_size)))
            if progress is not None:
                progress(1)
        return out


def import_open_clip():
    """`open_clip` (and torch), or `UserError` naming the extra to install.

    A torchvision whose compiled ops cannot load (the CUDA build that PyPI serves, beside the
    CPU build of torch) fails at import while registering two ops' fake kernels. open_clip
    only uses torchvision's pure-Python image transforms, so in that case (and only then) the
    two op schemas are declared first and the import retried; torchvision.ops.nms stays
    unusable, which open_clip never calls."""
    import sys

    try:
        import open_clip
        import torch
    except ImportError as exc:
        raise UserError(f"{CLIP_INSTALL_HINT} ({exc})") from None
    except RuntimeError as exc:
        if "torchvision::" not in str(exc):
            raise
        import torch

        for name in [m for m in sys.modules if m.startswith(("torchvision", "open_clip"))]:
            del sys.modules[name]
        global _TORCHVISION_SCHEMAS
        if _TORCHVISION_SCHEMAS is None:
            _TORCHVISION_SCHEMAS = torch.library.Library("torchvision", "DEF")
            for op in ("nms", "qnms"):
                _TORCHVISION_SCHEMAS.define(f"{op}(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
        import open_clip
    return open_clip, torch


_TORCHVISION_SCHEMAS = None


class ClipEmbedder:
    """CLIP image embeddings through open_clip (see the module docstring).

    weights: a local checkpoint file, a pretrained tag (e.g. ``openai`` or
    ``laion2b_s34b_b79k``, downloaded by open_clip where a hub is reachable), or None for an
    untrained network (plumbing tests only). Raises `UserError` naming what to install when
    open_clip or torch is missing, and naming the weights when they cannot be loaded.
    """

    is_clip = True

    def __init__(
        self,
        model: str = DEFAULT_CLIP_MODEL,
        weights: str | Path | None = None,
        batch_size: int = 32,
        device: str = "cpu",
    ):
        open_clip, torch = import_open_clip()
        self._torch = torch
        self.batch_size = batch_size
        self.device = device
        if weights is not None:
            weights = str(weights)
            looks_like_path = any(sep in weights for sep in ("/", "\\")) or weights.endswith(
                (".pt", ".bin", ".safetensors")
            )
            if looks_like_path and not Path(weights).is_file():
                raise UserError(f"--clip-weights: no such file: {weights}")
        try:
            network, _, preprocess = open_clip.create_model_and_transforms(model, pretrained=weights, device=device)
        except RuntimeError as exc:
            raise UserError(
                f"could not load CLIP {model} weights {weights!r} (a local file, or a pretrained tag "
                f"with a reachable hub): {str(exc).splitlines()[0]}"
            ) from None
        except Exception as exc:  # noqa: BLE001 -- hub errors come as many types (OSError, HTTP errors)
            raise UserError(
                f"could not load CLIP {model} weights {weights!r}: {type(exc).__name__}: "
                f"{str(exc).splitlines()[0] if str(exc) else ''}"
            ) from None
        network.eval()
        self.network, self.preprocess = network, preprocess
        source = "untrained, plumbing only" if weights is None else Path(weights).name
        self.name = f"CLIP {model} ({source})"

    def embed(self, levels: Sequence[Level], progress: Callable[[int], None] | None = None) -> np.ndarray:
        """(n, d) float32 unit CLIP image embeddings of the levels' initial scenes (rendered at
        224 px, then open_clip's preprocessing)."""
        torch = self._torch
        chunks = []
        with torch.no_grad():
            for start in range(0, len(levels), self.batch_size):
                batch = levels[start : start + self.batch_size]
                images = torch.stack([self.preprocess(render_level(level, size=224)) for level in batch]).to(
                    self.device
                )
                features = self.network.encode_image(images).float()
                features = features / features.norm(dim=-1, keepdim=True)
                chunks.append(features.cpu().numpy())
                if progress is not None:
                    progress(len(batch))
        return np.concatenate(chunks).astype(np.float32) if chunks else np.zeros((0, 0), np.float32)


def make_embedder(kind: str = "pixel", clip_weights: str | Path | None = None, clip_model: str = DEFAULT_CLIP_MODEL):
    """The embedder named `kind` ("pixel" or "clip"). CLIP needs `clip_weights` (a file or a
    pretrained tag); raises `UserError` otherwise or for an unknown kind."""
    if kind == "pixel":
        return PixelPyramidEmbedder()
    if kind == "clip":
        if clip_weights is None:
            raise UserError(
                "--embedder clip needs --clip-weights (a local open_clip checkpoint file, or a pretrained "
                "tag such as 'openai' where a hub is reachable); vsfl ships no CLIP weights"
            )
        return ClipEmbedder(clip_model, clip_weights)
    raise UserError(f"--embedder: expected 'pixel' or 'clip', got {kind!r}")


@dataclasses.dataclass
class SemanticGroundedness:
    """Cosine similarity of each level's embedding to the example's (Table 5.1).

    embedder: the embedder's name (printed with every number); similarities: (n,) float."""

    embedder: str
    is_clip: bool
    similarities: np.ndarray

    def summary(self) -> dict:
        """mean, std (population, ddof 0), min and max of the similarities, with the embedder."""
        s = self.similarities
        stats = (
            {"mean": float(s.mean()), "std": float(s.std()), "min": float(s.min()), "max": float(s.max())}
            if s.size
            else {"mean": None, "std": None, "min": None, "max": None}
        )
        return {"embedder": self.embedder, "is_clip": self.is_clip, "levels": int(s.size), **stats}


def cosine_to(embeddings: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(n,) cosine similarity of each row of `embeddings` (n, d) to `reference` (d,)."""
    norms = np.linalg.norm(embeddings, axis=1) * np.linalg.norm(reference)
    return np.clip((embeddings @ reference) / np.where(norms > 0, norms, 1.0), -1.0, 1.0)


def semantic_groundedness(embeddings: np.ndarray, example_embedding: np.ndarray, embedder) -> SemanticGroundedness:
    """Similarities of precomputed level embeddings to the example's."""
    return SemanticGroundedness(
        embedder=embedder.name,
        is_clip=bool(embedder.is_clip),
        similarities=cosine_to(embeddings, example_embedding).astype(np.float64),
    )
