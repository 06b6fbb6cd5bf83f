"""Statistics of learning curves over seeds, as the experiment reports use them (no ROS).

A run is its progress.csv rows (dicts with `epoch`, `env_steps`, `test_success_rate`, ...).
With the handful of seeds a run on this machine affords (2-5 a method), every bootstrap here
is exact: the resamples of n seeds with replacement are enumerated as multisets of seed
counts (C(2n-1, n) of them: 126 for n = 5) with their multinomial probabilities, so an
interval does not depend on an RNG seed or a resample count. Percentiles of such a discrete
distribution are inverse-CDF ones: the q-quantile is the smallest value whose cumulative
probability reaches q.
"""
from __future__ import annotations

import itertools
import math
import os
import warnings
from functools import lru_cache

import numpy as np

LEVELS = (0.5, 0.9, 0.99)

LEVEL_TOLERANCE = 1e-9
"""A mean success counts as reaching a level within this: test success rates are counts over
test episodes, and their means over (resampled) seeds come out of float sums a few ulps off
the exact fraction, e.g. (0.97 + 1 + 1) / 3 = 0.98999999999999999 < 0.99. Far below any
difference a count of test episodes can make (1 / 100 episodes / 5 seeds = 2e-3)."""


# ---- seeds resampled exactly ------------------------------------------------------------

@lru_cache(maxsize=None)
def resample_multisets(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Every bootstrap resample of n items, as (counts (M, n), probability (M,)): each row
    says how often each item was drawn in n draws with replacement; the probabilities (the
    multinomial n! / prod(k_i!) / n^n) sum to 1."""
    if n < 1:
        raise ValueError("need at least one item to resample")
    rows = []
    for combo in itertools.combinations_with_replacement(range(n), n):
        rows.append(np.bincount(combo, minlength=n))
    counts = np.array(rows, dtype=np.int64)
    log_fact = np.array([math.lgamma(k + 1) for k in range(n + 1)])
    log_p = math.lgamma(n + 1) - log_fact[counts].sum(axis=1) - n * math.log(n)
    probability = np.exp(log_p)
    counts.setflags(write=False)
    probability.setflags(write=False)
    return counts, probability / probability.sum()


def weighted_quantile(values, probability, q: float) -> float:
    """Inverse-CDF quantile of a discrete distribution: the smallest value v with
    P(X <= v) >= q (ties merged; a tolerance absorbs the rounding of summed probabilities)."""
    values = np.asarray(values, float)
    probability = np.asarray(probability, float)
    order = np.argsort(values, kind="stable")
    cdf = np.cumsum(probability[order]) / probability.sum()
    return float(values[order][np.searchsorted(cdf, q - 1e-12)])


def curve_matrix(runs: list[list[dict]], key: str) -> np.ndarray:
    """(runs, epochs) of one column, over the epochs every run has."""
    n = min(len(r) for r in runs)
    return np.array([[row[key] for row in r[:n]] for r in runs], float)


def _weighted_nanmean(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Rows of weights (M, runs) against values (runs, epochs) -> (M, epochs), NaNs skipped."""
    finite = np.isfinite(values)
    total = weights @ np.where(finite, values, 0.0)
    mass = weights @ finite.astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(mass > 0, total / np.where(mass > 0, mass, 1.0), np.nan)


def first_reach_curves(success: np.ndarray, steps: np.ndarray, level: float) -> np.ndarray:
    """Per row of mean curves (M, epochs): the steps at which the row first reaches level
    (nan where it never does; a mean within LEVEL_TOLERANCE below it reaches it)."""
    hit = success >= level - LEVEL_TOLERANCE
    first = np.argmax(hit, axis=1)
    reached = hit[np.arange(hit.shape[0]), first]
    return np.where(reached, steps[np.arange(steps.shape[0]), first], np.nan)


def first_reach(runs: list[list[dict]], level: float) -> float:
    """Environment steps at which the mean test success over runs first reaches level."""
    success = np.nanmean(curve_matrix(runs, "test_success_rate"), axis=0)
    steps = curve_matrix(runs, "env_steps").mean(axis=0)
    return float(first_reach_curves(success[None], steps[None], level)[0])


def resampled_first_reach(runs: list[list[dict]], level: float) -> tuple[np.ndarray, np.ndarray]:
    """(steps to level of the mean curve, probability) over every bootstrap resample of the
    runs (nan: that resample's mean curve never reaches the level)."""
    counts, probability = resample_multisets(len(runs))
    weights = counts / counts.sum(axis=1, keepdims=True)
    success = _weighted_nanmean(curve_matrix(runs, "test_success_rate"), weights)
    steps = weights @ curve_matrix(runs, "env_steps")
    return first_reach_curves(success, steps, level), probability


def bootstrap_ratio(her: list[list[dict]], cdp: list[list[dict]], level: float,
                    confidence: float = 0.95) -> tuple[float, float, float, float]:
    """HER's steps over CDP's to first reach `level` on the mean curve, and its percentile
    bootstrap interval over seeds (seeds resampled within each method), computed exactly:
    (ratio, low, high, probability that a resample's mean curve never reached the level).
    The interval is over the resamples in which both mean curves reach it."""
    point = first_reach(her, level) / first_reach(cdp, level)
    h, ph = resampled_first_reach(her, level)
    c, pc = resampled_first_reach(cdp, level)
    ratio = (h[:, None] / c[None, :]).ravel()
    probability = (ph[:, None] * pc[None, :]).ravel()
    kept = np.isfinite(ratio)
    missed = float(probability[~kept].sum())
    if not kept.any():
        return point, math.nan, math.nan, 1.0
    tail = (1.0 - confidence) / 2
    low = weighted_quantile(ratio[kept], probability[kept], tail)
    high = weighted_quantile(ratio[kept], probability[kept], 1.0 - tail)
    return point, low, high, missed


def probability_ratio_at_most(her, cdp, level: float, bound: float) -> float:
    """P(resampled ratio <= bound), among the resamples in which both curves reach level."""
    h, ph = resampled_first_reach(her, level)
    c, pc = resampled_first_reach(cdp, level)
    ratio = (h[:, None] / c[None, :]).ravel()
    probability = (ph[:, None] * pc[None, :]).ravel()
    kept = np.isfinite(ratio)
    return float(probability[kept & (ratio <= bound + 1e-12)].sum() / probability[kept].sum())


def mean_curve_band(runs: list[list[dict]], x: str = "env_steps", confidence: float = 0.95):
    """(x, mean, band low, band high, min, max) of test success over runs, on the epochs all
    of them reached. The band is the exact pointwise percentile bootstrap of the mean over
    seeds; with one run it is the curve itself."""
    success = curve_matrix(runs, "test_success_rate")
    xs = curve_matrix(runs, x).mean(axis=0)
    counts, probability = resample_multisets(len(runs))
    resampled = _weighted_nanmean(success, counts / counts.sum(axis=1, keepdims=True))
    tail = (1.0 - confidence) / 2
    low = np.array([weighted_quantile(col, probability, tail) for col in resampled.T])
    high = np.array([weighted_quantile(col, probability, 1.0 - tail) for col in resampled.T])
    with warnings.catch_warnings():  # an epoch no run tested stays a gap (nan) in the plot
        warnings.simplefilter("ignore", RuntimeWarning)
        return (xs, np.nanmean(success, axis=0), low, high, np.nanmin(success, axis=0),
                np.nanmax(success, axis=0))


# ---- tests between methods --------------------------------------------------------------

def success_auc(run: list[dict], epochs: int) -> float:
    """Normalised area under test success against environment steps over the first `epochs`
    epochs (steps are even per epoch, so this is the mean success of those epochs)."""
    return float(np.nanmean([r["test_success_rate"] for r in run[:epochs]]))


def permutation_p(a, b) -> float:
    """Two-sided exact permutation p-value of the difference in means: the share of all
    C(n_a + n_b, n_a) splits of the pooled values whose |difference| is at least the
    observed one."""
    pooled = np.asarray(list(a) + list(b), float)
    n_a = len(a)
    splits = np.array(list(itertools.combinations(range(len(pooled)), n_a)))
    in_a = np.zeros((len(splits), len(pooled)), bool)
    in_a[np.arange(len(splits))[:, None], splits] = True
    sum_a = (in_a * pooled).sum(axis=1)
    diff = sum_a / n_a - (pooled.sum() - sum_a) / (len(pooled) - n_a)
    observed = abs(np.mean(a) - np.mean(b))
    return float(np.mean(np.abs(diff) >= observed - 1e-12))


def welch_p(a, b) -> float:
    """Two-sided p-value of Welch's t-test (nan with fewer than 2 values a side)."""
    from scipy import stats

    if len(a) < 2 or len(b) < 2:
        return math.nan
    return float(stats.ttest_ind(a, b, equal_var=False).pvalue)


# ---- figures in words ---------------------------------------------------------------------

def fmt_mean_sd(values, digits: int = 3, scale: float = 1.0, unit: str = "") -> str:
    """'m ± s (sample SD, n = k)'; one value alone; 'n/a' for none (NaNs dropped)."""
    values = np.asarray([v for v in values if math.isfinite(v)], float) / scale
    if values.size == 0:
        return "n/a"
    if values.size == 1:
        return f"{values[0]:.{digits}f}{unit} (n = 1)"
    return (f"{values.mean():.{digits}f}{unit} ± {values.std(ddof=1):.{digits}f}{unit} "
            f"(sample SD, n = {values.size})")


def fmt_steps(x: float) -> str:
    return "not reached" if math.isnan(x) else f"{x / 1e6:.2f}M"


def fmt_seed_steps(steps: list[float]) -> str:
    """Per-seed steps to a level: "0.42M ± 0.05M (sample SD, n = 4; 4 of 5 reached it)";
    seeds that never reached it are counted, not averaged in."""
    reached = [x for x in steps if math.isfinite(x)]
    if not reached:
        return f"not reached (0 of {len(steps)})"
    spread = (f" ± {np.std(reached, ddof=1) / 1e6:.2f}M (sample SD)" if len(reached) > 1
              else "")
    return f"{np.mean(reached) / 1e6:.2f}M{spread}, {len(reached)} of {len(steps)} reached it"


def fmt_ratio(her: float, cdp: float, labels: tuple[str, str] = ("HER", "CDP")) -> str:
    if math.isnan(cdp):
        return f"{labels[1]} did not reach it" + (f" (nor {labels[0]})" if math.isnan(her) else "")
    if math.isnan(her):
        return f"{labels[0]} did not reach it"
    return f"{her / cdp:.2f}"


def comparison(her: list[list[dict]], cdp: list[list[dict]],
               labels: tuple[str, str] = ("HER", "CDP")) -> dict:
    """The HER/CDP figures of one task and the verdict of the rule the reports set before
    their runs: CDP's advantage is established when its area under the success curve is the
    larger with exact permutation p < 0.05 and a steps-ratio 95% interval lies wholly above 1.
    Any two methods compare alike: `labels` names them in the verdict (first the baseline)."""
    base, new = labels
    epochs = min(len(r) for r in her + cdp)
    auc_h = [success_auc(r, epochs) for r in her]
    auc_c = [success_auc(r, epochs) for r in cdp]
    out = {"epochs": epochs, "auc_her": auc_h, "auc_cdp": auc_c,
           "p_perm": permutation_p(auc_c, auc_h), "p_welch": welch_p(auc_c, auc_h),
           "ratios": {}}
    for level in LEVELS:
        reach = first_reach(her, level), first_reach(cdp, level)
        entry = {"her": reach[0], "cdp": reach[1]}
        if all(math.isfinite(r) for r in reach) and min(len(her), len(cdp)) >= 2:
            point, low, high, missed = bootstrap_ratio(her, cdp, level)
            entry.update(point=point, low=low, high=high, missed=missed,
                         p_at_most_1=probability_ratio_at_most(her, cdp, level, 1.0))
        elif all(math.isfinite(r) for r in reach):
            entry.update(point=reach[0] / reach[1])
        out["ratios"][level] = entry
    ahead = np.mean(auc_c) > np.mean(auc_h)
    significant = out["p_perm"] < 0.05
    above_one = [lvl for lvl, e in out["ratios"].items()
                 if math.isfinite(e.get("low", math.nan)) and e["low"] > 1.0]
    out["established"] = bool(significant and ahead and above_one)
    if out["established"]:
        out["verdict"] = (f"{new}'s advantage is established at this scale: the area under its "
                          f"curve is larger (permutation p = {out['p_perm']:.3f}) and the "
                          f"steps-ratio interval to {above_one[0]:.0%} lies wholly above 1.")
    elif significant and not ahead:
        out["verdict"] = (f"{new}'s advantage is not established at this scale: {base}'s area under "
                          f"the curve is the larger (permutation p = {out['p_perm']:.3f}).")
    elif significant:
        out["verdict"] = (f"{new}'s advantage is not established at this scale by the rule set "
                          "before the runs: the area difference is significant (permutation "
                          f"p = {out['p_perm']:.3f}) but no steps-ratio interval lies wholly "
                          "above 1.")
    else:
        out["verdict"] = (f"{new}'s advantage is not established at this scale: the area "
                          f"difference has permutation p = {out['p_perm']:.3f}"
                          + (" and no steps-ratio interval lies wholly above 1." if not above_one
                             else ", though a steps-ratio interval lies wholly above 1."))
    return out


def comparison_lines(task: str, her: list[list[dict]], cdp: list[list[dict]],
                     labels: tuple[str, str] = ("HER", "CDP")) -> list[str]:
    """The HER/CDP statistics of one task (or of any two methods, named by `labels`), in
    words and figures (markdown list)."""
    c = comparison(her, cdp, labels)
    base, new = labels
    # Equal groups: every split has a mirror split with the same |difference|.
    smallest_p = (2 if len(her) == len(cdp) else 1) / math.comb(len(her) + len(cdp), len(her))
    lines = [f"**{task}** ({len(her)} {base} and {len(cdp)} {new} seeds, first {c['epochs']} epochs):",
             "",
             f"- Area under test success vs steps (normalised): {base} {fmt_mean_sd(c['auc_her'])}, "
             f"{new} {fmt_mean_sd(c['auc_cdp'])}; difference {new} - {base} "
             f"{np.mean(c['auc_cdp']) - np.mean(c['auc_her']):+.3f}, exact permutation "
             f"p = {c['p_perm']:.3f} (smallest possible with these seeds: "
             f"{min(1.0, smallest_p):.3f}), Welch p = "
             + (f"{c['p_welch']:.3f}" if math.isfinite(c["p_welch"]) else "n/a") + "."]
    for level, e in c["ratios"].items():
        if "point" not in e:
            lines.append(f"- Steps to {level:.0%}: {fmt_ratio(e['her'], e['cdp'], labels)}.")
        elif "low" not in e:
            lines.append(f"- {base}'s steps over {new}'s to {level:.0%}: {e['point']:.2f} (one seed "
                         "a side: no interval).")
        else:
            lines.append(
                f"- {base}'s steps over {new}'s to {level:.0%}: {e['point']:.2f}, 95% bootstrap "
                f"interval over seeds {e['low']:.2f}-{e['high']:.2f} (exact; P(ratio <= 1) = "
                f"{e['p_at_most_1']:.3f})"
                + (f"; {e['missed']:.1%} of resamples never reached {level:.0%}, left out"
                   if e["missed"] else "") + ".")
    return lines + ["", c["verdict"], ""]


def write_result(path: str, result: dict) -> None:
    """A bench's figures as JSON (its folder made if need be)."""
    import json

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(result, f, indent=2)
