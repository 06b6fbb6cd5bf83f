"""cdp_tools.results: exact bootstrap, permutation test, bands and the verdict rule."""
import glob
import itertools
import math
import os

import numpy as np
import pytest

from cdp_core.training import read_csv
from cdp_tools import results

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def run(reach_epoch, epochs=10, jitter=0.0):
    return [{"epoch": e, "env_steps": 1000 * (e + 1),
             "test_success_rate": min(1.0, (1.0 if e >= reach_epoch else 0.1 * e / reach_epoch)
                                      + jitter)}
            for e in range(epochs)]


def test_resample_multisets_are_every_resample_with_its_probability():
    for n in (1, 2, 3, 4, 5):
        counts, probability = results.resample_multisets(n)
        assert len(counts) == math.comb(2 * n - 1, n)
        assert (counts.sum(axis=1) == n).all()
        assert probability.sum() == pytest.approx(1.0)
        # Against the n^n ordered resamples, counted one by one.
        tally = {}
        for draw in itertools.product(range(n), repeat=n):
            key = tuple(np.bincount(draw, minlength=n))
            tally[key] = tally.get(key, 0) + 1
        assert {tuple(c): p for c, p in zip(counts, probability)} == pytest.approx(
            {k: v / n ** n for k, v in tally.items()})


def test_weighted_quantile_is_the_inverse_cdf():
    values, probability = [3.0, 1.0, 2.0], [0.5, 0.25, 0.25]
    assert results.weighted_quantile(values, probability, 0.25) == 1.0
    assert results.weighted_quantile(values, probability, 0.26) == 2.0
    assert results.weighted_quantile(values, probability, 0.5) == 2.0
    assert results.weighted_quantile(values, probability, 0.975) == 3.0


def brute_force_bootstrap(her, cdp, level):
    """Every ordered resample of each side, as np.percentile(method='inverted_cdf') sees them."""
    ratios = []
    for h in itertools.product(her, repeat=len(her)):
        for c in itertools.product(cdp, repeat=len(cdp)):
            r = results.first_reach(list(h), level) / results.first_reach(list(c), level)
            if math.isfinite(r):
                ratios.append(r)
    return np.percentile(ratios, [2.5, 97.5], method="inverted_cdf")


def test_exact_bootstrap_equals_enumerating_every_ordered_resample():
    her = [run(7), run(8), run(6, jitter=0.05)]
    cdp = [run(3), run(5), run(4, jitter=0.02)]
    for level in (0.5, 0.9):
        point, low, high, missed = results.bootstrap_ratio(her, cdp, level)
        assert (low, high) == pytest.approx(tuple(brute_force_bootstrap(her, cdp, level)))
        assert low <= point <= high and missed == 0


def test_exact_bootstrap_does_not_depend_on_seed_order_and_matches_many_random_resamples():
    her = [run(7), run(8), run(6), run(9)]
    cdp = [run(3), run(5), run(4), run(8)]
    exact = results.bootstrap_ratio(her, cdp, 0.5)
    assert results.bootstrap_ratio(her[::-1], cdp[1:] + cdp[:1], 0.5) == exact
    p_exact = results.probability_ratio_at_most(her, cdp, 0.5, 1.0)
    for seed in (0, 1, 2):  # Monte Carlo converges on the enumerated distribution
        rng = np.random.default_rng(seed)
        ratios = np.array([results.first_reach([her[i] for i in rng.integers(0, 4, 4)], 0.5)
                           / results.first_reach([cdp[i] for i in rng.integers(0, 4, 4)], 0.5)
                           for _ in range(4000)])
        assert np.mean(ratios <= 1.0) == pytest.approx(p_exact, abs=0.025)


def test_resamples_that_never_reach_the_level_are_counted_and_left_out():
    her = [run(7), run(20, epochs=10)]  # the second seed never reaches 90% in 10 epochs
    cdp = [run(3), run(4)]
    point, low, high, missed = results.bootstrap_ratio(her, cdp, 0.9)
    # Only HER's resample of the first seed twice (probability 1/4) reaches 90%: with the
    # second seed in it the mean curve tops out at (1 + 0.45) / 2.
    assert missed == pytest.approx(0.75)
    assert math.isnan(point)
    assert math.isfinite(low) and low <= high


def test_fetchpush_archive_interval_is_the_corrected_one():
    """The committed FetchPush 5-seed runs: the 2.5th percentile of HER's steps over CDP's
    to 50% is 1.00 (P(ratio <= 1) = 2.9%), not the 1.09 a 2000-resample draw once gave."""
    base = os.path.join(ROOT, "docs", "results", "push-5seeds", "runs", "FetchPush-v4")
    her = [read_csv(p) for p in sorted(glob.glob(os.path.join(base, "her", "*", "progress.csv")))]
    cdp = [read_csv(p) for p in sorted(glob.glob(os.path.join(base, "cdp", "*", "progress.csv")))]
    assert len(her) == len(cdp) == 5
    point, low, high, missed = results.bootstrap_ratio(her, cdp, 0.5)
    assert (round(point, 2), round(low, 2), round(high, 2), missed) == (1.33, 1.0, 1.44, 0.0)
    assert results.probability_ratio_at_most(her, cdp, 0.5, 1.0) == pytest.approx(0.0294, abs=1e-4)
    verdict = results.comparison(her, cdp)
    assert verdict["p_perm"] == pytest.approx(8 / 252) and not verdict["established"]


def test_permutation_p_is_exact_and_agrees_with_scipy():
    from scipy import stats

    low, high = [0.1, 0.2, 0.15, 0.12, 0.18], [0.6, 0.7, 0.65, 0.72, 0.68]
    # 5 vs 5 fully separated: only the observed split and its mirror are as extreme.
    assert results.permutation_p(high, low) == pytest.approx(2 / 252)
    assert results.permutation_p(low, low) == 1.0
    rng = np.random.default_rng(3)
    for _ in range(5):
        a, b = rng.normal(0, 1, 4), rng.normal(0.8, 1, 4)
        ref = stats.permutation_test((a, b), lambda x, y, axis: np.mean(x, axis) - np.mean(y, axis),
                                     permutation_type="independent", n_resamples=np.inf,
                                     alternative="two-sided", vectorized=True).pvalue
        assert results.permutation_p(a, b) == pytest.approx(ref)
    assert results.welch_p(high, low) < 1e-4
    assert math.isnan(results.welch_p(high, low[:1]))


def test_mean_curve_band_lies_between_min_and_max_and_holds_the_mean():
    runs = [run(3), run(6), run(4, jitter=0.1), run(8)]
    xs, mean, low, high, lowest, highest = results.mean_curve_band(runs)
    assert list(xs) == [1000 * (e + 1) for e in range(10)]
    assert (lowest <= low + 1e-12).all() and (low <= mean + 1e-12).all()
    assert (mean <= high + 1e-12).all() and (high <= highest + 1e-12).all()
    assert (high - low > 0).any()
    single = results.mean_curve_band([run(3)])
    assert np.array_equal(single[2], single[1]) and np.array_equal(single[3], single[1])


def test_mean_sd_says_it_is_a_sample_sd():
    assert results.fmt_mean_sd([0.9, 0.8]) == "0.850 ± 0.071 (sample SD, n = 2)"
    assert results.fmt_mean_sd([0.5]) == "0.500 (n = 1)"
    assert results.fmt_mean_sd([math.nan]) == "n/a"


def test_the_verdict_rule():
    her, cdp = [run(7), run(8), run(7)], [run(3), run(4), run(3)]
    point, low, high, missed = results.bootstrap_ratio(her, cdp, 0.9)
    # Mean curves reach 90% at epoch 8 (9000 steps) and epoch 4 (5000 steps).
    assert point == pytest.approx(9000 / 5000) and low <= point <= high and missed == 0
    assert low > 1.0
    text = "\n".join(results.comparison_lines("T", her, cdp))
    assert "permutation p = 0.100" in text  # 3 vs 3: the most extreme split has p = 2/20
    assert "smallest possible with these seeds: 0.100" in text
    assert "not established" in text        # 3 seeds cannot reach p < 0.05
    five_her = [run(7), run(8), run(7), run(8), run(9)]
    five_cdp = [run(3), run(4), run(3), run(4), run(2)]
    assert "is established" in "\n".join(results.comparison_lines("T", five_her, five_cdp))
    # The other way round: HER's curve is significantly ahead, whatever the ratios say.
    reversed_text = "\n".join(results.comparison_lines("T", five_cdp, five_her))
    assert "not established" in reversed_text and "HER's area under the curve is the larger" \
        in reversed_text


def test_a_mean_exactly_at_a_level_reaches_it_despite_float_rounding():
    # (0.97 + 1 + 1) / 3 is 0.99 exactly but 0.98999999999999999 in floats.
    runs = [[{"epoch": 0, "env_steps": 1000, "test_success_rate": s}] for s in (0.97, 1.0, 1.0)]
    assert sum(r[0]["test_success_rate"] for r in runs) / 3 < 0.99
    assert results.first_reach(runs, 0.99) == 1000
    assert math.isnan(results.first_reach(runs, 0.991))


def exact_first_reach(runs, level):
    """Steps to level of the mean curve of every ordered resample, in exact fractions
    (success rates are counts over 100 test episodes)."""
    from fractions import Fraction

    n, out = len(runs), []
    for draw in itertools.product(range(n), repeat=n):
        w = [Fraction(draw.count(i), n) for i in range(n)]
        for e in range(min(len(r) for r in runs)):
            mean = sum(w[i] * Fraction(round(runs[i][e]["test_success_rate"] * 100), 100)
                       for i in range(n))
            if mean >= level:
                out.append(sum(w[i] * runs[i][e]["env_steps"] for i in range(n)))
                break
        else:
            out.append(None)
    return out


def test_p_ratio_at_most_one_equals_the_enumeration_in_fractions():
    """Curves whose resampled means land exactly on 0.9 (as the archived push-mher runs,
    where 0.281 came out for 217/729): the float P(ratio <= 1) is the exact count's."""
    from fractions import Fraction

    def curve(values):
        return [{"epoch": e, "env_steps": 1000 * (e + 1), "test_success_rate": v}
                for e, v in enumerate(values)]

    rng = np.random.default_rng(4)
    for _ in range(6):
        her, cdp = ([curve(np.minimum(1.0, np.sort(rng.integers(80, 101, 6)) / 100.0))
                     for _ in range(3)] for _ in range(2))
        h, c = exact_first_reach(her, Fraction(9, 10)), exact_first_reach(cdp, Fraction(9, 10))
        pairs = [(a, b) for a in h for b in c if a is not None and b is not None]
        expected = Fraction(sum(a <= b for a, b in pairs), len(pairs))
        assert results.probability_ratio_at_most(her, cdp, 0.9, 1.0) == pytest.approx(
            float(expected), abs=1e-12)
