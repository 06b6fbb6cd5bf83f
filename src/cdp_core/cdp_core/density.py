"""Trajectory density model for Curiosity-Driven Prioritization (CDP).

A variational Gaussian mixture (sklearn's BayesianGaussianMixture with a Dirichlet
weight prior, as in the paper) is fitted on trajectory features: a trajectory's achieved
goals flattened over all T+1 steps. Its log densities are turned into the paper's
complementary density  rho_bar_i = 1 - rho_i / sum_n rho_n  (eqs. normalize, density_bar),
computed in log space because 153- and 707-dimensional densities under- or overflow exp.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

from typing import TYPE_CHECKING

import numpy as np

from .config import DensityConfig

if TYPE_CHECKING:
    from sklearn.mixture import BayesianGaussianMixture

__all__ = [
    "DensityConfig",
    "FitReport",
    "TrajectoryDensityModel",
    "complementary_density",
    "log_sum_density",
]


@dataclass
class FitReport:
    """Outcome of one fit.

    Attributes:
        fit_time_s: Wall time of the sklearn fit (subsampling included).
        iterations: EM iterations of the best initialisation (sklearn n_iter_).
        converged: False when EM stopped at max_iter (the ConvergenceWarning is recorded
            in `warnings` instead of being printed).
        effective_components: Components with weight > component_weight_threshold.
        fit_samples: Trajectories the model was fitted on (<= N when subsampling).
        lower_bound: Final variational lower bound (per sample, sklearn lower_bound_).
        warnings: Messages of warnings raised during the fit.
    """

    fit_time_s: float
    iterations: int
    converged: bool
    effective_components: int
    fit_samples: int
    lower_bound: float
    warnings: tuple[str, ...] = ()


def _as_features(features: np.ndarray, name: str = "features") -> np.ndarray:
    x = np.asarray(features, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"{name} must be 2-D (N, D), got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name} contain NaN or inf")
    return x


class TrajectoryDensityModel:
    """V-GMM over trajectory features; refitted once per epoch by the replay node.

    A fit builds a new sklearn model and swaps it in only when fitting succeeded, so
    `log_density` keeps using the previous model while (or if) a fit fails.
    """

    def __init__(self, config: DensityConfig | None = None) -> None:
        self.config = config if config is not None else DensityConfig()
        self._model: BayesianGaussianMixture | None = None
        self._dim: int | None = None
        # One generator for all fits: successive refits subsample different slots,
        # yet the sequence is reproducible from random_state.
        self._subsample_rng = np.random.default_rng(self.config.random_state)

    @property
    def is_fitted(self) -> bool:
        """True once a fit has succeeded."""
        return self._model is not None

    @property
    def feature_dim(self) -> int | None:
        """Feature dimension D of the fitted model (None before the first fit)."""
        return self._dim

    def fit(self, features: np.ndarray) -> FitReport:
        """Fit the mixture on trajectory features of shape (N, D).

        Raises:
            ValueError: features not 2-D, not finite, or fewer than n_components rows.
        """
        cfg = self.config
        x = _as_features(features)
        n = x.shape[0]
        if n < cfg.n_components:
            raise ValueError(
                f"need at least n_components={cfg.n_components} trajectories, got {n}"
            )
        # sklearn is imported at the first fit: it costs about a CPU-second, which every env
        # node, every uniform-replay node and every restart would otherwise pay for nothing.
        from sklearn.exceptions import ConvergenceWarning
        from sklearn.mixture import BayesianGaussianMixture

        start = time.perf_counter()
        if cfg.max_fit_samples and n > cfg.max_fit_samples:
            x = x[self._subsample_rng.choice(n, size=cfg.max_fit_samples, replace=False)]
        model = BayesianGaussianMixture(
            n_components=cfg.n_components,
            weight_concentration_prior_type=cfg.weight_concentration_prior_type,
            covariance_type=cfg.covariance_type,
            max_iter=cfg.max_iter,
            tol=cfg.tol,
            reg_covar=cfg.reg_covar,
            n_init=cfg.n_init,
            init_params=cfg.init_params,
            random_state=cfg.random_state,
        )
        # Non-convergence is routine when EM hits max_iter every epoch; record it in the
        # report instead of printing a warning per refit.
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ConvergenceWarning)
            model.fit(x)
        elapsed = time.perf_counter() - start
        self._model = model
        self._dim = x.shape[1]
        return FitReport(
            fit_time_s=elapsed,
            iterations=int(model.n_iter_),
            converged=bool(model.converged_),
            effective_components=int(
                np.count_nonzero(model.weights_ > cfg.component_weight_threshold)
            ),
            fit_samples=int(x.shape[0]),
            lower_bound=float(model.lower_bound_),
            warnings=tuple(str(w.message) for w in caught),
        )

    def log_density(self, features: np.ndarray) -> np.ndarray:
        """Log density log rho(x) of each row of features (N, D) -> (N,).

        Raises:
            RuntimeError: before the first successful fit.
            ValueError: wrong shape / dimension or non-finite features.
        """
        model = self._model  # one read: a concurrent refit swaps the whole model
        if model is None:
            raise RuntimeError("TrajectoryDensityModel.log_density called before fit")
        x = _as_features(features)
        if x.shape[1] != model.means_.shape[1]:
            raise ValueError(
                f"feature dim {x.shape[1]} does not match the fitted dim "
                f"{model.means_.shape[1]}"
            )
        return model.score_samples(x)


def _as_log_density(log_density: np.ndarray) -> np.ndarray:
    ld = np.asarray(log_density, dtype=np.float64)
    if ld.ndim != 1:
        raise ValueError(f"log_density must be 1-D, got shape {ld.shape}")
    if ld.size == 0:
        raise ValueError("log_density is empty")
    if not np.isfinite(ld).all():
        raise ValueError("log_density contains NaN or inf")
    return ld


def log_sum_density(log_density: np.ndarray) -> float:
    """log(sum_n rho_n) by log-sum-exp: the normaliser of eq. (normalize).

    Keep the value from a refit to score episodes that arrive before the next refit on
    the same scale (see `complementary_density`'s log_normalizer).
    """
    ld = _as_log_density(log_density)
    m = float(ld.max())
    return m + float(np.log(np.exp(ld - m).sum()))


def complementary_density(
    log_density: np.ndarray, log_normalizer: float | None = None
) -> np.ndarray:
    """Paper's complementary density 1 - rho_i / sum_n rho_n, from log densities.

    rho_i / sum rho = exp(log rho_i - LSE(log rho)) is evaluated in log space, so log
    densities like -5000 (or +3000) give no 0/0 or inf/inf; 1 - exp(.) is computed as
    -expm1(.) to keep precision for the dominant trajectory.

    Args:
        log_density: (N,) finite log densities.
        log_normalizer: log(sum rho) to normalise by; None = the LSE of `log_density`
            itself (the refit case, N = whole buffer). Pass the refit's value
            (`log_sum_density`) for episodes scored between refits; a value above the
            normaliser then clips to 0.

    Returns:
        (N,) values in [0, 1]; non-increasing in log density. Float64 resolves 1 - rho
        only for rho > ~1e-16: trajectories whose normalised density is smaller all
        map to exactly 1.0 and tie. With high-dimensional features that is most of the
        buffer, so rank with the log density as tie-breaker
        (RankPrioritizer(..., log_density=...)), which restores the exact order.

    Raises:
        ValueError: empty, not 1-D, or non-finite input.
    """
    ld = _as_log_density(log_density)
    lse = log_sum_density(ld) if log_normalizer is None else float(log_normalizer)
    if not np.isfinite(lse):
        raise ValueError(f"log_normalizer must be finite, got {log_normalizer}")
    log_rho = np.minimum(ld - lse, 0.0)  # rho <= 1; clips scores above an old normaliser
    return -np.expm1(log_rho)
