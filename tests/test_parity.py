"""Outcome parity of the JAX backend with pymunk on a fixed subset (the full table is
`vsfl bench parity`)."""

import pytest

from vsfl.bench.parity import compare, compare_cases
from vsfl.experiments.solve import candidate_plans
from vsfl.game.builtin import iphyre_fast_games, template
from vsfl.generators import sample_levels


def test_template_outcomes_and_trajectories_agree():
    # Every 7th two-click plan on the decision grid: a mix of solved and failed episodes, with
    # clicks at every phase of the ball's roll.
    plans = list(candidate_plans(template(), 2))[::7]
    row = compare_cases("template", [(template(), p) for p in plans])
    assert row.cases == len(plans) > 150
    assert row.agreement >= 0.98
    assert row.solved_reference > 5 and row.cases - row.solved_reference > 5  # both outcomes occur
    assert max(row.deviations_px) < 1.0


def test_iphyre_games_agree():
    pytest.importorskip("iphyre")
    games = list(iphyre_fast_games().values())[::3]
    row = compare("iphyre", games, plans_per_level=6, seed=2)
    assert row.agreement >= 0.98


def test_random_variations_agree():
    row = compare("random", sample_levels("random", 7, 12), plans_per_level=5, seed=3)
    assert row.cases == 60
    assert row.agreement >= 0.98
    assert sorted(row.deviations_px)[len(row.deviations_px) // 2] < 0.1
