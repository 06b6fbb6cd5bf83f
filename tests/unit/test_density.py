"""Tests for cdp_core.density: V-GMM fitting and the complementary density."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

from cdp_core.density import (
    DensityConfig,
    FitReport,
    TrajectoryDensityModel,
    complementary_density,
    log_sum_density,
)

T, GOAL_DIM = 10, 3  # short Fetch-like trajectories: 33-dim features
N_COMMON, N_RARE = 500, 100


def _trajectories(seed: int = 0) -> np.ndarray:
    """Big tight cluster (object left where it was) + small, spread-out rare cluster.

    The rare cluster has more members than feature dimensions on purpose: in-sample
    densities of a component with fewer members than dimensions are inflated (its
    covariance collapses onto the members' span), so e.g. 25 rare points in 153 dims
    score as *denser* than the common cluster under sklearn's default prior.
    """
    rng = np.random.default_rng(seed)
    common = rng.normal(0.0, 0.01, (N_COMMON, T + 1, GOAL_DIM))
    rare = 0.3 + rng.normal(0.0, 0.1, (N_RARE, T + 1, GOAL_DIM))
    return np.concatenate([common, rare]).reshape(N_COMMON + N_RARE, -1)


@pytest.fixture(scope="module")
def fitted() -> tuple[TrajectoryDensityModel, FitReport, np.ndarray]:
    x = _trajectories()
    model = TrajectoryDensityModel(DensityConfig())
    return model, model.fit(x), x


def test_rare_trajectories_get_higher_complementary_density(fitted) -> None:
    model, _, x = fitted
    ld = model.log_density(x)
    assert ld.shape == (N_COMMON + N_RARE,)
    assert ld[N_COMMON:].max() < ld[:N_COMMON].min()
    comp = complementary_density(ld)
    assert np.isfinite(comp).all() and (comp >= 0).all() and (comp <= 1).all()
    assert comp[N_COMMON:].min() >= comp[:N_COMMON].max()
    np.testing.assert_allclose((1.0 - comp).sum(), 1.0, atol=1e-9)  # rho normalised


def test_fit_report_is_sane(fitted) -> None:
    model, report, x = fitted
    assert model.is_fitted and model.feature_dim == x.shape[1]
    assert report.fit_samples == x.shape[0]
    assert report.fit_time_s > 0
    assert 1 <= report.iterations <= DensityConfig().max_iter
    assert isinstance(report.converged, bool)
    assert 1 <= report.effective_components <= DensityConfig().n_components
    assert np.isfinite(report.lower_bound)


def test_max_fit_samples_bounds_fit_samples() -> None:
    x = _trajectories(seed=1)
    model = TrajectoryDensityModel(DensityConfig(max_fit_samples=120))
    report = model.fit(x)
    assert report.fit_samples == 120
    assert model.log_density(x).shape == (x.shape[0],)  # still scores every trajectory


def test_convergence_warning_is_recorded_not_emitted() -> None:
    x = _trajectories(seed=2)
    model = TrajectoryDensityModel(DensityConfig(max_iter=1))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        report = model.fit(x)
    assert not report.converged and report.iterations == 1
    assert any("converge" in w.lower() for w in report.warnings)
    assert not [w for w in caught if "converge" in str(w.message).lower()]


def test_fit_and_score_validate_input() -> None:
    model = TrajectoryDensityModel(DensityConfig(n_components=3))
    with pytest.raises(RuntimeError):
        model.log_density(np.zeros((4, 6)))
    with pytest.raises(ValueError, match="at least"):
        model.fit(np.random.default_rng(0).normal(size=(2, 6)))
    bad = np.random.default_rng(0).normal(size=(10, 6))
    bad[3, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        model.fit(bad)
    with pytest.raises(ValueError, match="2-D"):
        model.fit(np.zeros(10))
    assert not model.is_fitted
    model.fit(np.random.default_rng(0).normal(size=(30, 6)))
    with pytest.raises(ValueError, match="dim"):
        model.log_density(np.zeros((3, 7)))
    with pytest.raises(ValueError):
        DensityConfig(max_fit_samples=2)  # fewer than n_components


def test_complementary_density_is_stable_for_extreme_log_densities() -> None:
    offsets = np.array([0.0, -1.0, -3.0, 0.5, -20.0])
    for base in (-5000.0, 3000.0):  # exp() under- / overflows at both
        ld = base + offsets
        comp = complementary_density(ld)
        rho = np.exp(offsets - offsets.max())
        expected = 1.0 - rho / rho.sum()  # same values, computed at a safe offset
        assert np.isfinite(comp).all()
        np.testing.assert_allclose(comp, expected, rtol=1e-12, atol=1e-15)
        # strict order preserved: higher density -> lower complementary density
        np.testing.assert_array_equal(np.argsort(comp), np.argsort(-ld))


def test_complementary_density_saturates_without_nan_on_wide_spreads() -> None:
    ld = np.array([-5000.0, -6000.0, -1e6, -5000.5])
    comp = complementary_density(ld)
    assert np.isfinite(comp).all() and (comp >= 0).all() and (comp <= 1).all()
    assert comp[0] < comp[3] < comp[1]
    assert comp[1] == comp[2] == 1.0  # rho below float64 resolution: ties (see docs)


def test_complementary_density_with_a_stored_normaliser() -> None:
    buffer_ld = np.array([-100.0, -101.0, -102.0])
    lse = log_sum_density(buffer_ld)
    np.testing.assert_allclose(lse, np.log(np.exp(buffer_ld).sum()), rtol=1e-12)
    # a new episode, scored between refits, on the refit's scale
    new = complementary_density(np.array([-101.0, -50.0]), log_normalizer=lse)
    np.testing.assert_allclose(new[0], complementary_density(buffer_ld)[1], rtol=1e-12)
    assert new[1] == 0.0  # denser than the whole old buffer: clipped, not negative


def test_complementary_density_rejects_bad_input() -> None:
    for bad in (np.array([0.0, np.nan]), np.array([np.inf]), np.array([]), np.zeros((2, 2))):
        with pytest.raises(ValueError):
            complementary_density(bad)
