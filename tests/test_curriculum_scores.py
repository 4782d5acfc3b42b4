"""Level scores on hand-computed rollouts; learnability, the V-SFL weight and SFL's top-K."""

import jax.numpy as jnp
import numpy as np
import pytest

from vsfl.curriculum import scores as S

# Two envs, five steps. Env 0: episodes [t0, t1] and [t2, t3, t4] both finished.
# Env 1: one finished episode [t0..t2], then an unfinished one [t3, t4].
DONES = np.array([[0, 0], [1, 0], [0, 1], [0, 0], [1, 0]], bool)
ADVANTAGES = np.array([[1.0, -1.0], [-3.0, 2.0], [2.0, 3.0], [0.0, 10.0], [4.0, -10.0]], np.float32)


def test_positive_value_loss_averages_over_steps_then_episodes():
    # env 0: episode means of max(A,0): (1+0)/2 = 0.5 and (2+0+4)/3 = 2 -> 1.25
    # env 1: only the finished episode counts: (0+2+3)/3 = 5/3
    np.testing.assert_allclose(S.positive_value_loss(ADVANTAGES, DONES), [1.25, 5 / 3], rtol=1e-6)


def test_l1_value_loss():
    # env 0: (1+3)/2 = 2 and (2+0+4)/3 = 2 -> 2; env 1: (1+2+3)/3 = 2
    np.testing.assert_allclose(S.l1_value_loss(ADVANTAGES, DONES), [2.0, 2.0], rtol=1e-6)


def test_episode_stats_falls_back_to_all_steps_without_a_finished_episode():
    dones = np.zeros((3, 1), bool)
    mean, finished = S.episode_stats(np.array([[1.0], [2.0], [6.0]]), dones)
    assert float(mean[0]) == pytest.approx(3.0) and int(finished[0]) == 0
    total, _ = S.episode_stats(np.array([[1.0], [2.0], [6.0]]), dones, time_average=False)
    assert float(total[0]) == pytest.approx(9.0)


def test_max_mc():
    values = np.array([[0.5], [1.0], [0.0]], np.float32)
    dones = np.array([[0], [0], [1]], bool)
    # mean(R_max - V) with R_max = 2: (1.5 + 1 + 2) / 3
    np.testing.assert_allclose(S.max_mc(values, dones, jnp.array([2.0])), [1.5], rtol=1e-6)


def test_best_discounted_return():
    rewards = np.array([[1.0], [0.0], [2.0], [5.0], [0.0]], np.float32)
    dones = np.array([[0], [0], [1], [0], [0]], bool)
    # finished episode: 1 + 0.5*0 + 0.25*2 = 1.5; the unfinished one does not count
    np.testing.assert_allclose(S.best_discounted_return(rewards, dones, 0.5), [1.5], rtol=1e-6)
    assert np.isneginf(S.best_discounted_return(rewards, np.zeros_like(dones), 0.5)[0])


def test_success_from_outcomes():
    solved = np.array([[0, 0], [1, 0], [0, 0], [0, 1], [0, 0]], bool)  # solved only counts on a done step
    dones = np.array([[0, 0], [1, 0], [0, 0], [1, 0], [0, 0]], bool)
    rate, finished = S.success_from_outcomes(solved, dones)
    np.testing.assert_allclose(rate, [0.5, 0.0])
    np.testing.assert_array_equal(finished, [2, 0])


def test_level_scores_bundle():
    rewards = np.array([[-0.1, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 0.0], [-0.1, 0.0]], np.float32)
    solved = DONES & (rewards > 0.5)
    values = np.zeros_like(ADVANTAGES)
    scores = S.level_scores(ADVANTAGES, values, rewards, DONES, solved, gamma=1.0)
    np.testing.assert_allclose(scores.positive_value_loss, [1.25, 5 / 3], rtol=1e-6)
    np.testing.assert_allclose(scores.success_rate, [0.5, 0.0])
    np.testing.assert_array_equal(scores.episodes_finished, [2, 1])
    np.testing.assert_allclose(scores.mean_return, [(0.9 - 0.1) / 2, 0.0], rtol=1e-6)
    # R_max from the finished episodes: env 0 best is 0.9; values are 0 so MaxMC = R_max
    np.testing.assert_allclose(scores.max_mc, [0.9, 0.0], rtol=1e-6, atol=1e-7)
    assert S.select_score(scores, "l1_value_loss") is scores.l1_value_loss
    with pytest.raises(ValueError, match="unknown score function"):
        S.select_score(scores, "regret")


def test_learnability_peaks_at_one_half():
    p = jnp.linspace(0, 1, 101)
    assert float(p[jnp.argmax(S.learnability(p))]) == pytest.approx(0.5)
    np.testing.assert_allclose(S.learnability(jnp.array([0.0, 0.2, 1.0])), [0.0, 0.16, 0.0], atol=1e-7)


@pytest.mark.parametrize("alpha", [0.1, 0.3, 0.5, 0.7])
def test_vsfl_weight_peaks_at_alpha(alpha):
    p = jnp.linspace(0, 1, 1001)
    w = S.vsfl_weight(p, alpha)
    assert float(p[jnp.argmax(w)]) == pytest.approx(alpha, abs=1e-3)
    assert float(w[0]) == 0.0 and float(w[-1]) == 0.0
    # the peak value is alpha^alpha (1 - alpha)^(1 - alpha)
    assert float(w.max()) == pytest.approx(alpha**alpha * (1 - alpha) ** (1 - alpha), rel=1e-4)


def test_vsfl_weight_at_one_half_is_the_root_of_learnability():
    p = jnp.array([0.1, 0.4, 0.9])
    np.testing.assert_allclose(S.vsfl_weight(p, 0.5), np.sqrt(S.learnability(p)), rtol=1e-6)


def test_sfl_top_k_excludes_levels_without_a_finished_episode():
    # level 0 and 3 never finished: their success field (0.5 = the best learnability, or NaN) must not count
    success = jnp.array([0.5, 0.2, 0.4, jnp.nan, 0.9, 1.0])
    finished = jnp.array([0, 4, 4, 0, 4, 4])
    indices, top_learnability, valid = S.sfl_top_k(success, finished, 3)
    np.testing.assert_array_equal(indices, [2, 1, 4])  # 0.24, 0.16, 0.09
    np.testing.assert_allclose(top_learnability, [0.24, 0.16, 0.09], rtol=1e-5)
    assert bool(valid.all())
    # asking for more than the finished levels: the excluded ones come last and are marked invalid
    indices, top_learnability, valid = S.sfl_top_k(success, finished, 6)
    assert set(np.asarray(indices)[:4]) == {1, 2, 4, 5}
    assert set(np.asarray(indices)[4:]) == {0, 3}
    np.testing.assert_array_equal(valid, [True] * 4 + [False] * 2)
    assert np.isfinite(np.asarray(top_learnability)).all()


def test_sfl_top_k_breaks_ties_by_lower_index():
    indices, _, _ = S.sfl_top_k(jnp.array([0.0, 0.3, 0.3, 0.3]), jnp.array([1, 1, 1, 1]), 2)
    np.testing.assert_array_equal(indices, [1, 2])


def test_sfl_top_k_with_nothing_finished_marks_everything_invalid():
    _indices, _, valid = S.sfl_top_k(jnp.full(4, 0.5), jnp.zeros(4, jnp.int32), 2)
    assert not bool(valid.any())
