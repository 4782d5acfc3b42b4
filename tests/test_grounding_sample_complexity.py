"""`random_policy_success`: per-level counts, levels the JAX backend refuses (skipped with the
reason, or played on pymunk), summary figures computed by hand, and checkpoint/resume."""

from __future__ import annotations

import numpy as np
import pytest

from vsfl.errors import UserError
from vsfl.game.builtin import template
from vsfl.game.level import Level
from vsfl.game.level_arrays import stack
from vsfl.generators import sample_levels
from vsfl.grounding import sample_complexity as SC
from vsfl.grounding.reference import full_length_solved

ROLLOUTS = 24
LANES = 128


def two_ball_level() -> Level:
    base = template()
    return base.replace(
        balls=(*base.balls, (400.0, 100.0, 15.0)), eli=(*base.eli, 0), dynamic=(*base.dynamic, 1)
    ).check()


def made_up(successes, rollouts=10, skipped=None) -> SC.SampleComplexity:
    successes = np.asarray(successes)
    return SC.SampleComplexity(
        rollouts=rollouts,
        seed=0,
        successes=successes,
        backend=["jax" if s >= 0 else None for s in successes],
        skipped=skipped or {},
        outcomes={},
        mean_decisions=0.0,
        seconds=0.0,
    )


def test_summary_figures_by_hand():
    # rates: 0, 0, 0.05, 0.1, 0.5, 0.95, 1, 1, skipped
    result = made_up([0, 0, 1, 2, 10, 19, 20, 20, -1], rollouts=20, skipped={8: "why"})
    summary = result.summary()
    assert summary["levels"] == 9 and summary["levels_played"] == 8 and summary["levels_skipped"] == 1
    assert summary["share_zero"] == pytest.approx(2 / 8)
    assert summary["share_full"] == pytest.approx(2 / 8)
    assert summary["mean_success"] == pytest.approx((0 + 0 + 0.05 + 0.1 + 0.5 + 0.95 + 1 + 1) / 8)
    assert summary["median_success"] == pytest.approx((0.1 + 0.5) / 2)
    hist = result.histogram()
    assert hist["labels"][0] == "0%" and hist["labels"][-1] == "100%" and hist["labels"][1] == "0-10%"
    assert hist["labels"][6] == "50-60%"
    #            0%  0-10 10-20 ... 50-60 ... 90-100 100%
    expected = [2, 1, 1, 0, 0, 0, 1, 0, 0, 0, 1, 2]
    assert hist["counts"] == expected
    assert summary["skipped"] == {"8": "why"}
    assert np.isnan(result.success_rates[8])


@pytest.mark.slow
def test_counts_equal_full_length_rollouts_and_skip_refused_levels():
    levels = [template(), two_ball_level(), *sample_levels("random", 9, 3)]
    result = SC.random_policy_success(levels, rollouts=ROLLOUTS, seed=5, lanes_per_device=LANES)
    assert result.skipped.keys() == {1}
    assert "2 balls" in result.skipped[1] and result.backend[1] is None and result.successes[1] == -1
    played = [0, 2, 3, 4]
    reference = full_length_solved(stack([levels[i] for i in played]), ROLLOUTS, 5, level_ids=np.array(played))
    np.testing.assert_array_equal(result.successes[played], reference.sum(axis=1))
    assert sum(result.outcomes.values()) == len(played) * ROLLOUTS
    assert result.summary()["levels_played"] == 4


@pytest.mark.slow
def test_actions_keyed_by_pool_position_not_by_what_was_skipped():
    """A level's counts do not change when a refused level before it is dropped from the pool,
    provided it keeps its index: here the same level at index 2 in both pools."""
    random_levels = sample_levels("random", 9, 2)
    with_skip = SC.random_policy_success(
        [template(), two_ball_level(), random_levels[0]], rollouts=ROLLOUTS, lanes_per_device=LANES
    )
    without = SC.random_policy_success(
        [template(), template(), random_levels[0]], rollouts=ROLLOUTS, lanes_per_device=LANES
    )
    assert with_skip.successes[2] == without.successes[2]
    assert with_skip.successes[0] == without.successes[0]


def test_pymunk_fallback_plays_refused_levels():
    levels = [two_ball_level()]
    progress = []
    result = SC.random_policy_success(levels, rollouts=4, pymunk_fallback=True, progress=progress.append)
    assert result.backend == ["pymunk"] and not result.skipped
    assert 0 <= result.successes[0] <= 4
    assert sum(progress) == 4
    assert result.successes[0] == SC.pymunk_successes(levels[0], 0, 4, 0)


def test_rollouts_must_be_positive():
    with pytest.raises(UserError, match="rollouts"):
        SC.random_policy_success([template()], rollouts=0)


def test_checkpoint_resume_gives_the_uninterrupted_result(tmp_path, monkeypatch):
    levels = [template(), *sample_levels("random", 2, 5)]
    monkeypatch.setattr(SC, "BLOCK_EPISODES", 2 * ROLLOUTS)  # blocks of two levels
    whole = SC.random_policy_success(levels, rollouts=ROLLOUTS, lanes_per_device=LANES)

    checkpoint = tmp_path / "pool.rollouts.npz"
    seen = []

    def interrupt_in_second_block(n):
        seen.append(n)
        if sum(seen) > 2 * ROLLOUTS:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        SC.random_policy_success(
            levels, rollouts=ROLLOUTS, lanes_per_device=LANES, checkpoint=checkpoint, progress=interrupt_in_second_block
        )
    with np.load(checkpoint) as data:  # the first block (two levels) was saved
        assert int(data["levels_done"]) == 2
    resumed_progress = []
    resumed = SC.random_policy_success(
        levels, rollouts=ROLLOUTS, lanes_per_device=LANES, checkpoint=checkpoint, progress=resumed_progress.append
    )
    np.testing.assert_array_equal(resumed.successes, whole.successes)
    assert resumed_progress[0] == 2 * ROLLOUTS  # reported as done at once
    assert sum(resumed_progress) == len(levels) * ROLLOUTS
    with np.load(checkpoint) as data:
        assert int(data["levels_done"]) == len(levels)

    # A run that can reuse the finished checkpoint plays nothing.
    again_progress = []
    again = SC.random_policy_success(
        levels, rollouts=ROLLOUTS, lanes_per_device=LANES, checkpoint=checkpoint, progress=again_progress.append
    )
    np.testing.assert_array_equal(again.successes, whole.successes)
    assert again_progress == [len(levels) * ROLLOUTS]


def test_checkpoint_of_another_run_is_refused(tmp_path):
    checkpoint = tmp_path / "pool.rollouts.npz"
    SC.random_policy_success([template()], rollouts=8, lanes_per_device=LANES, checkpoint=checkpoint)
    with pytest.raises(UserError, match="another run"):
        SC.random_policy_success([template()], rollouts=8, seed=1, lanes_per_device=LANES, checkpoint=checkpoint)
    checkpoint.write_bytes(b"not an npz")
    with pytest.raises(UserError, match="unreadable checkpoint"):
        SC.random_policy_success([template()], rollouts=8, lanes_per_device=LANES, checkpoint=checkpoint)


def test_stack_levels_equals_stacking_from_level():
    import jax

    from vsfl.generators import suite_levels

    levels = [template(), *sample_levels("random", 0, 20), *suite_levels("handmade")]
    expected, got = stack(levels), SC.stack_levels(levels)
    for a, b in zip(jax.tree.leaves(expected), jax.tree.leaves(got), strict=True):
        assert np.asarray(a).dtype == b.dtype
        np.testing.assert_array_equal(np.asarray(a), b)
