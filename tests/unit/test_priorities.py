"""Tests for cdp_core.priorities: rank probabilities and the RankPrioritizer."""
from __future__ import annotations


import numpy as np
import pytest
from scipy.stats import chi2

from cdp_core.density import complementary_density
from cdp_core.priorities import RankPrioritizer, rank_probabilities


def test_rank_probabilities_hand_example() -> None:
    # ranks [0, 2, 1] -> p = rank / (0 + 2 + 1)
    p = rank_probabilities(np.array([0.3, 0.9, 0.5]))
    np.testing.assert_allclose(p, [0.0, 2 / 3, 1 / 3])


def test_rank_probabilities_ties_and_tiebreak() -> None:
    # stable: the earlier of two equal values gets the lower rank -> ranks [1, 2, 0]
    np.testing.assert_allclose(rank_probabilities(np.array([0.5, 0.5, 0.1])), [1 / 3, 2 / 3, 0])
    # tiebreak orders the tied entries: ranks [3, 1, 2, 0]
    p = rank_probabilities(np.ones(4) - [0, 0, 0, 1], tiebreak=np.array([3.0, 1.0, 2.0, 0.0]))
    np.testing.assert_allclose(p, np.array([3, 1, 2, 0]) / 6)


def test_rank_probabilities_edge_cases_and_exponent() -> None:
    np.testing.assert_array_equal(rank_probabilities(np.array([0.7])), [1.0])
    np.testing.assert_allclose(rank_probabilities(np.array([0.2, 0.1, 0.3]), exponent=0.0), 1 / 3)
    np.testing.assert_allclose(
        rank_probabilities(np.array([0.2, 0.1, 0.3]), exponent=2.0), np.array([1, 0, 4]) / 5
    )
    for bad in (np.array([]), np.array([0.1, np.nan]), np.zeros((2, 2))):
        with pytest.raises(ValueError):
            rank_probabilities(bad)
    with pytest.raises(ValueError):
        rank_probabilities(np.array([0.1, 0.2]), exponent=-1.0)


def test_rare_cluster_gets_higher_probability_with_exact_order() -> None:
    rng = np.random.default_rng(0)
    # log densities as a 707-dim model gives them: rare ones thousands of nats lower,
    # so 1 - rho saturates to 1.0 for nearly all of them and only log density orders them
    ld = np.concatenate([rng.normal(900.0, 20.0, 400), rng.normal(-2000.0, 300.0, 20)])
    comp = complementary_density(ld)
    assert np.unique(comp).size < ld.size  # saturation really happens here
    prio = RankPrioritizer(ld.size)
    prio.refresh(np.arange(ld.size), comp, log_density=ld)
    p = prio.probabilities()
    assert p[400:].min() > p[:400].max()
    np.testing.assert_array_equal(np.argsort(p), np.argsort(-ld))  # ranks by true rarity
    assert p.sum() == pytest.approx(1.0)


def test_empirical_frequencies_match_probabilities() -> None:
    rng = np.random.default_rng(123)
    n_slots, n_draws = 40, 200_000
    prio = RankPrioritizer(64)
    prio.refresh(np.arange(n_slots), rng.random(n_slots))
    p = prio.probabilities()[:n_slots]
    all_counts = np.bincount(prio.sample(n_draws, rng), minlength=64)
    assert all_counts[n_slots:].sum() == 0  # never an unfilled slot
    counts = all_counts[:n_slots]
    assert counts[p == 0].sum() == 0  # rank 0 (probability 0) never drawn
    pos = p > 0
    expected = n_draws * p[pos]
    stat = ((counts[pos] - expected) ** 2 / expected).sum()
    # chi-square goodness of fit at the 0.1% level (fixed seed, so deterministic)
    assert stat < chi2.ppf(0.999, df=pos.sum() - 1)
    assert np.abs(counts / n_draws - p).max() < 0.003


def test_uniform_before_refresh_and_size_tracking() -> None:
    rng = np.random.default_rng(1)
    prio = RankPrioritizer(100)
    with pytest.raises(ValueError):
        prio.sample(1, rng)  # nothing stored yet
    prio.set_size(10)
    assert not prio.prioritized
    np.testing.assert_allclose(prio.probabilities()[:10], 0.1)
    draws = prio.sample(20_000, rng)
    assert draws.min() == 0 and draws.max() == 9
    with pytest.raises(RuntimeError):
        prio.assign(np.array([10]), np.array([0.5]))  # no model yet
    with pytest.raises(ValueError):
        prio.set_size(101)


def test_assign_between_refits_is_lazy_and_ranked() -> None:
    prio = RankPrioritizer(100)
    prio.refresh(np.arange(4), np.array([0.1, 0.2, 0.3, 0.4]))
    before = prio._snapshot
    prio.assign(np.array([4]), np.array([0.35]))
    assert prio._snapshot is before  # nothing rebuilt yet
    p = prio.probabilities()  # rebuilds once
    assert prio.size == 5
    np.testing.assert_allclose(p[:5], np.array([0, 1, 2, 4, 3]) / 10)
    # a filled slot with no value yet weighs as an average valued slot
    prio.set_size(6)
    p = prio.probabilities()
    w = np.array([0, 1, 2, 4, 3]) / 10 * 5
    np.testing.assert_allclose(p[:6], np.append(w, 1.0) / (w.sum() + 1.0))
    # refresh replaces everything: slot 5 now valued, and the others re-ranked
    prio.refresh(np.arange(6), np.array([0.6, 0.5, 0.4, 0.3, 0.2, 0.1]))
    np.testing.assert_allclose(prio.probabilities()[:6], np.arange(5, -1, -1) / 15)


def test_refresh_validates_and_snapshot_is_immutable() -> None:
    prio = RankPrioritizer(10)
    with pytest.raises(ValueError):
        prio.refresh(np.array([0, 0]), np.array([0.1, 0.2]))  # duplicate slot
    with pytest.raises(ValueError):
        prio.refresh(np.array([0, 10]), np.array([0.1, 0.2]))  # out of range
    with pytest.raises(ValueError):
        prio.refresh(np.array([0, 1]), np.array([0.1]))
    with pytest.raises(ValueError):
        prio.refresh(np.array([0, 1]), np.array([0.1, np.nan]))
    snap = prio.refresh(np.arange(3), np.array([0.1, 0.2, 0.3]))
    with pytest.raises(ValueError):
        snap.probs[0] = 1.0
    with pytest.raises(ValueError):
        snap.cdf[0] = 1.0


def test_a_snapshot_taken_earlier_stays_whole_while_the_prioritizer_changes() -> None:
    # The prioritizer keeps no lock (its owner, the replay memory, serialises calls); what
    # it promises is that a published snapshot is never changed by later writes.
    capacity = 4000
    prio = RankPrioritizer(capacity)
    prio.refresh(np.arange(10), np.linspace(0, 1, 10))
    rng = np.random.default_rng(7)
    for _ in range(50):
        snap = prio.snapshot
        probs, cdf, size = snap.probs.copy(), snap.cdf.copy(), snap.size
        new_size = int(rng.integers(2, capacity + 1))
        prio.set_size(new_size)  # may also shrink
        prio.refresh(np.arange(new_size), rng.random(new_size))
        if rng.random() < 0.5:
            prio.assign(rng.choice(new_size, 3, replace=False), rng.random(3))
        np.testing.assert_array_equal(snap.probs, probs)
        np.testing.assert_array_equal(snap.cdf, cdf)
        draws = snap.sample(256, rng)
        assert snap.size == size and draws.max() < size and (snap.probs[draws] > 0).all()
        fresh = prio.snapshot
        assert fresh.size == new_size and abs(fresh.probs.sum() - 1.0) < 1e-9
