"""The pymunk backend reproduces the iphyre package exactly on all 40 of its games."""

import random

import numpy as np
import pytest

iphyre_sim = pytest.importorskip("iphyre.simulator", reason="the iphyre test dependency is not installed")
from iphyre.games import GAMES, PARAS

from vsfl.physics.pymunk_backend import PymunkGame


@pytest.mark.parametrize("fps", [pytest.param(60, marks=pytest.mark.slow), 10])
def test_same_trajectories_as_iphyre_on_all_40_games(fps):
    assert len(GAMES) == 40
    for name in GAMES:
        cfg = PARAS[name]
        actions = iphyre_sim.IPHYRE(name, fps).get_action_space()
        reference = iphyre_sim.IPHYRE(name, fps)
        reference.reset()
        ours = PymunkGame(cfg["block"], cfg["ball"], cfg["eli"], cfg["dynamic"], cfg.get("joint", []),
                          cfg.get("spring", []), fps)
        assert ours.action_points() == actions, name
        rng = random.Random(name)
        for _ in range(15 * fps):
            click = actions[rng.randrange(7)] if rng.random() < 0.05 else [0.0, 0.0]
            rows, _, done = reference.step(click)
            ours.step(click)
            np.testing.assert_array_equal(ours.object_rows(), rows, err_msg=name)
            assert ours.solved() == done, name
            if done:
                break


def test_clicks_follow_iphyres_rule():
    cfg = PARAS["hole"]
    game = PymunkGame(cfg["block"], cfg["ball"], cfg["eli"], cfg["dynamic"])
    # A fixed block's centre removes nothing; an eliminable block's centre removes it.
    assert game.click((175.0, 400.0)) == -1
    assert game.click((450.0, 340.0)) == 2
    # Its action row stays, so clicking it again removes nothing.
    assert game.click((450.0, 340.0)) == -1
    # The end caps are not clickable: just past the end of block 3 (x=500, y 300..380).
    assert game.click((500.0, 385.0)) == -1
