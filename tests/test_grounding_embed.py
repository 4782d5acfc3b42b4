"""Scene embedders and the t-SNE: the offline pixel-pyramid embedder (identity, monotone decay
under shifts, class masks), the open_clip plumbing with an untrained ViT-B-32 built offline
(skipped where open_clip is not installed), names that never call a non-CLIP number CLIP."""

from __future__ import annotations

import numpy as np
import pytest

from vsfl import constants as C
from vsfl.errors import UserError
from vsfl.game.builtin import template
from vsfl.game.level import Level
from vsfl.generators import sample_levels
from vsfl.grounding import embed as EM
from vsfl.grounding.tsne import sample_per_group, tsne_2d


def shifted(level: Level, dx: float, dy: float = 0.0) -> Level:
    return level.replace(
        blocks=tuple(((a[0] + dx, a[1] + dy), (b[0] + dx, b[1] + dy)) for a, b in level.blocks),
        balls=tuple((x + dx, y + dy, r) for x, y, r in level.balls),
    ).check()


def test_identical_scenes_have_similarity_one():
    embedder = EM.PixelPyramidEmbedder()
    e = embedder.embed([template(), template()])
    assert e.shape == (2, embedder.dim) and e.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, rtol=1e-6)
    assert EM.cosine_to(e[1:], e[0])[0] == pytest.approx(1.0, abs=1e-6)
    assert np.all(e >= 0)


@pytest.mark.parametrize("axis", ["x", "y"])
def test_similarity_decreases_as_the_level_is_shifted_further(axis):
    embedder = EM.PixelPyramidEmbedder()
    offsets = [0, 5, 10, 20, 40, 80]
    levels = [shifted(template(), d, 0) if axis == "x" else shifted(template(), 0, d) for d in offsets]
    similarity = EM.cosine_to(embedder.embed(levels), embedder.embed([template()])[0])
    assert similarity[0] == pytest.approx(1.0, abs=1e-6)
    assert np.all(np.diff(similarity) < 0), similarity
    assert similarity[-1] < 0.7


def test_embedding_is_deterministic_and_sees_each_class():
    embedder = EM.PixelPyramidEmbedder()
    level = sample_levels("random", 3, 1)[0]
    np.testing.assert_array_equal(embedder.embed([level]), embedder.embed([level]))
    # Flipping a block from eliminable to fixed moves its mass between class channels.
    flipped = template().replace(eli=(0,) + template().eli[1:]).check()
    similarity = EM.cosine_to(embedder.embed([flipped]), embedder.embed([template()])[0])[0]
    assert 0.3 < similarity < 0.99


def test_class_masks_by_palette():
    image = np.full((4, 4, 3), 255, np.uint8)
    image[0, 0] = C.BALL_COLOUR
    image[0, 1] = C.BALL_ANGLE_LINE_COLOUR
    image[1, 0] = C.ELIMINABLE_COLOUR
    image[2, 0] = (160, 166, 162)  # nearest: eliminable gray
    image[3, 3] = C.FIXED_COLOUR
    image[3, 0] = C.DYNAMIC_COLOUR
    image[3, 1] = C.CONSTRAINT_COLOUR
    masks = EM.class_masks(image)
    names = list(EM.CLASS_COLOURS)
    assert masks.shape == (len(names), 4, 4)
    assert masks[names.index("ball")].sum() == 2
    assert masks[names.index("eliminable")][[1, 2], 0].tolist() == [1, 1]
    assert masks[names.index("fixed")][3, 3] == 1
    assert masks[names.index("dynamic")][3, 0] == 1 and masks[names.index("constraint")][3, 1] == 1
    assert masks.sum() == 7  # the rest is background


def test_semantic_summary_by_hand():
    embedder = EM.PixelPyramidEmbedder()
    reference = np.array([1.0, 0.0], np.float32)
    rows = np.array([[1.0, 0.0], [0.5, np.sqrt(3) / 2], [0.0, 1.0]], np.float32)  # cosines 1, 0.5, 0
    summary = EM.semantic_groundedness(rows, reference, embedder).summary()
    assert summary["embedder"] == "pixel-pyramid (not CLIP)" and summary["is_clip"] is False
    assert summary["mean"] == pytest.approx(0.5, abs=1e-6)
    assert summary["std"] == pytest.approx(np.std([1.0, 0.5, 0.0]), abs=1e-6)
    assert summary["min"] == pytest.approx(0.0, abs=1e-6) and summary["max"] == pytest.approx(1.0, abs=1e-6)


def test_pixel_embedder_name_never_claims_clip():
    embedder = EM.make_embedder("pixel")
    assert "not CLIP" in embedder.name and not embedder.is_clip


def test_make_embedder_errors():
    with pytest.raises(UserError, match="--clip-weights"):
        EM.make_embedder("clip")
    with pytest.raises(UserError, match="pixel"):
        EM.make_embedder("resnet")


def test_pyramid_grids_must_divide_the_image():
    with pytest.raises(ValueError, match="divisible"):
        EM.PixelPyramidEmbedder(image_size=100, grids=(3,))


# ------------------------------------------------------------------------------------ open_clip
def _open_clip_or_skip():
    try:
        return EM.import_open_clip()
    except UserError as exc:
        pytest.skip(f"open_clip is not installed (the 'clip' extra): {exc}")


def test_clip_plumbing_with_an_untrained_vit_b_32():
    _open_clip_or_skip()
    embedder = EM.ClipEmbedder("ViT-B-32", weights=None)
    assert embedder.is_clip and "untrained" in embedder.name and embedder.name.startswith("CLIP ViT-B-32")
    levels = [template(), template(), shifted(template(), 60, 40)]
    e = embedder.embed(levels)
    assert e.shape == (3, 512) and e.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, rtol=1e-5)
    similarity = EM.cosine_to(e, e[0])
    assert similarity[1] == pytest.approx(1.0, abs=1e-5)
    assert similarity[2] < similarity[1]


def test_clip_weights_from_a_local_file(tmp_path):
    """The local-file path loads the given weights: embeddings equal the saved network's.
    (A small architecture in half precision keeps the file at ~90 MB.)"""
    open_clip, torch = _open_clip_or_skip()
    torch.manual_seed(0)
    network = open_clip.create_model("ViT-S-32-alt", pretrained=None)
    path = tmp_path / "weights.pt"
    torch.save({k: v.half() for k, v in network.state_dict().items()}, path)
    embedder = EM.ClipEmbedder("ViT-S-32-alt", weights=path)
    assert embedder.name == "CLIP ViT-S-32-alt (weights.pt)"
    network.load_state_dict({k: v.half().float() for k, v in network.state_dict().items()})
    network.eval()
    image = embedder.preprocess(EM.render_level(template(), size=224)).unsqueeze(0)
    with torch.no_grad():
        expected = network.encode_image(image)
    expected = (expected / expected.norm(dim=-1, keepdim=True)).numpy()[0]
    np.testing.assert_allclose(embedder.embed([template()])[0], expected, atol=1e-4)


def test_clip_missing_weights_file_is_a_user_error(tmp_path):
    _open_clip_or_skip()
    with pytest.raises(UserError, match="no such file"):
        EM.ClipEmbedder("ViT-B-32", weights=tmp_path / "missing.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(UserError, match="could not load CLIP"):
        EM.ClipEmbedder("ViT-B-32", weights=garbage)


# ------------------------------------------------------------------------------------ t-SNE
@pytest.mark.slow
def test_tsne_is_seeded_and_separates_distinct_sets():
    rng = np.random.default_rng(0)
    a = rng.normal(0, 0.05, (30, 8)) + np.eye(8)[0]
    b = rng.normal(0, 0.05, (30, 8)) + np.eye(8)[1]
    points = np.concatenate([a, b]).astype(np.float32)
    first = tsne_2d(points, seed=3)
    np.testing.assert_array_equal(first, tsne_2d(points, seed=3))
    assert first.shape == (60, 2)
    centre_a, centre_b = first[:30].mean(0), first[30:].mean(0)
    spread = max(first[:30].std(0).max(), first[30:].std(0).max())
    assert np.linalg.norm(centre_a - centre_b) > 3 * spread


def test_tsne_needs_three_points_and_caps_groups():
    with pytest.raises(UserError, match="at least 3"):
        tsne_2d(np.zeros((2, 4), np.float32))
    groups = ["pool"] * 50 + ["suite"] * 5
    keep = sample_per_group(groups, cap=10, seed=0)
    kept = [groups[i] for i in keep]
    assert kept.count("pool") == 10 and kept.count("suite") == 5
    np.testing.assert_array_equal(keep, sample_per_group(groups, cap=10, seed=0))
