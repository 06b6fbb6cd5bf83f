"""Tests for cdp_core.sumtree: SumTree and the PER transition sampler."""
from __future__ import annotations

import numpy as np
import pytest

from cdp_core.sumtree import PrioritizedTransitionSampler, SumTree


def _assert_tree_consistent(tree: SumTree) -> None:
    t = tree._tree
    internal = np.arange(1, tree._leaf0)
    np.testing.assert_array_equal(t[internal], t[2 * internal] + t[2 * internal + 1])


def _reference(capacity: int, batches: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Sequential, item-by-item application: the semantics the tree must reproduce."""
    ref = np.zeros(capacity)
    for idx, pri in batches:
        for i, p in zip(idx, pri):
            ref[i] = p
    return ref


@pytest.mark.parametrize("capacity", [1, 2, 7, 1000, 1024])
def test_updates_match_reference_including_repeats(capacity: int) -> None:
    rng = np.random.default_rng(capacity)
    tree = SumTree(capacity)
    batches = []
    for _ in range(6):
        idx = rng.integers(0, capacity, size=3 * capacity + 5)  # many repeated indices
        pri = rng.integers(0, 50, size=idx.size).astype(float)  # integers: exact sums
        tree.update(idx, pri)
        batches.append((idx, pri))
    ref = _reference(capacity, batches)
    np.testing.assert_array_equal(tree.get(np.arange(capacity)), ref)
    assert tree.total == ref.sum()
    _assert_tree_consistent(tree)


def test_prefix_search_matches_cumsum_searchsorted() -> None:
    rng = np.random.default_rng(0)
    capacity = 1000
    ref = rng.integers(0, 20, size=capacity).astype(float)
    ref[rng.choice(capacity, 200, replace=False)] = 0.0  # zero-width bins must be skipped
    tree = SumTree(capacity)
    tree.update(np.arange(capacity), ref)
    cum = np.cumsum(ref)
    values = np.concatenate([
        rng.random(5000) * cum[-1],
        np.arange(0.0, cum[-1]),  # every integer boundary: exact ties go right
    ])
    np.testing.assert_array_equal(
        tree.find_prefix_sum(values), np.searchsorted(cum, values, side="right")
    )
    # a value rounded up to the total still lands on a leaf with positive priority
    assert ref[tree.find_prefix_sum(np.array([cum[-1]]))[0]] > 0


def test_stratified_sampling_is_one_draw_per_segment() -> None:
    rng_a, rng_b = np.random.default_rng(5), np.random.default_rng(5)
    capacity, n = 300, 64
    pri = np.random.default_rng(1).random(capacity)
    tree = SumTree(capacity)
    tree.update(np.arange(capacity), pri)
    got = tree.sample(n, rng_a)
    values = (np.arange(n) + rng_b.random(n)) * (tree.total / n)
    cum = np.cumsum(pri)
    ok = np.abs(values[:, None] - cum[None, :]).min(axis=1) > 1e-9 * cum[-1]  # off float ties
    assert ok.sum() > n - 2
    np.testing.assert_array_equal(got[ok], np.searchsorted(cum, values, side="right")[ok])
    assert (np.diff(got) >= 0).all()  # stratified values increase, so leaves do too


def test_sampling_frequencies_follow_priorities() -> None:
    rng = np.random.default_rng(2)
    capacity = 50
    pri = rng.random(capacity) ** 2
    pri[::7] = 0.0
    tree = SumTree(capacity)
    tree.update(np.arange(capacity), pri)
    counts = np.zeros(capacity)
    for _ in range(200):
        counts += np.bincount(tree.sample(1000, rng), minlength=capacity)
    freq = counts / counts.sum()
    assert counts[pri == 0].sum() == 0
    # stratification makes this far tighter than a multinomial; 0.002 is ~4 sigma of one
    assert np.abs(freq - pri / pri.sum()).max() < 0.002


def test_sumtree_rejects_bad_input_and_changes_nothing() -> None:
    tree = SumTree(10)
    tree.update(np.arange(10), np.arange(10.0))
    before = tree._tree.copy()
    bad_calls = [
        (np.array([0, 1]), np.array([1.0])),
        (np.array([0, 10]), np.array([1.0, 1.0])),
        (np.array([-1]), np.array([1.0])),
        (np.array([0, 1]), np.array([1.0, np.nan])),
        (np.array([0, 1]), np.array([1.0, -1.0])),
        (np.array([0.5]), np.array([1.0])),
    ]
    for idx, pri in bad_calls:
        with pytest.raises(ValueError):
            tree.update(idx, pri)
    np.testing.assert_array_equal(tree._tree, before)
    with pytest.raises(ValueError):
        SumTree(3).sample(4, np.random.default_rng(0))  # total 0


def test_per_weights_match_brute_force() -> None:
    rng = np.random.default_rng(3)
    capacity, size = 500, 400
    sampler = PrioritizedTransitionSampler(capacity, alpha=0.6, beta0=0.4, beta_steps=1000)
    sampler.add(np.arange(size))
    td = rng.normal(0.0, 2.0, size)  # negative TD errors: their magnitude counts
    sampler.update_priorities(np.arange(size), td)
    pri = (np.abs(td) + sampler.eps) ** 0.6
    np.testing.assert_allclose(sampler.tree.get(np.arange(size)), pri, rtol=1e-12)
    assert sampler.max_priority == pytest.approx(max(1.0, pri.max()))
    for _ in range(3):
        beta = sampler.beta
        idx, w = sampler.sample(256, size, rng)
        p = pri[idx] / pri.sum()
        expected = (size * p) ** -beta
        np.testing.assert_allclose(w, expected / expected.max(), rtol=1e-9)
        assert idx.max() < size and w.max() == 1.0


def test_beta_anneals_linearly_per_sample_call() -> None:
    rng = np.random.default_rng(4)
    sampler = PrioritizedTransitionSampler(100, beta0=0.4, beta_steps=10)
    sampler.add(np.arange(100))
    seen = []
    for _ in range(14):
        seen.append(sampler.beta)
        sampler.sample(8, 100, rng)
    np.testing.assert_allclose(seen[:11], 0.4 + 0.6 * np.arange(11) / 10)
    np.testing.assert_allclose(seen[11:], 1.0)


def test_new_items_get_max_priority() -> None:
    sampler = PrioritizedTransitionSampler(10, alpha=0.5)
    sampler.add(np.arange(3))
    np.testing.assert_array_equal(sampler.tree.get(np.arange(3)), 1.0)
    sampler.update_priorities(np.array([0, 1]), np.array([3.0, 0.0]))
    sampler.add(np.array([5]))
    assert sampler.tree.get(np.array([5]))[0] == pytest.approx((3.0 + 1e-6) ** 0.5)


def test_update_priorities_rejects_bad_input_and_changes_nothing() -> None:
    sampler = PrioritizedTransitionSampler(20)
    sampler.add(np.arange(10))
    sampler.update_priorities(np.arange(10), np.linspace(0.1, 1.0, 10))
    tree_before, max_before = sampler.tree._tree.copy(), sampler.max_priority
    bad_calls = [
        (np.array([0, 1]), np.array([1.0])),  # mismatched lengths
        (np.array([0, 1]), np.array([1.0, np.nan])),
        (np.array([0, 1]), np.array([np.inf, 1.0])),
        (np.array([0, 20]), np.array([1.0, 5.0])),  # outside capacity
        (np.array([0, 12]), np.array([9.0, 1.0])),  # inside capacity, never added
        (np.array([[0, 1]]), np.array([[1.0, 1.0]])),
    ]
    for idx, td in bad_calls:
        with pytest.raises(ValueError):
            sampler.update_priorities(idx, td)
    np.testing.assert_array_equal(sampler.tree._tree, tree_before)
    assert sampler.max_priority == max_before
    with pytest.raises(ValueError):
        sampler.sample(4, 0, np.random.default_rng(0))
