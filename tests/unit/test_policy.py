"""PolicySnapshot validation, NumpyActor forward pass, HER exploration noise."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cdp_core.policy import NumpyActor, PolicySnapshot, exploration_actions, flat_weight_count

OBS, GOAL, ACT = 5, 3, 2
SIZES = [OBS + GOAL, 6, 4, ACT]


def make_snapshot(rng: np.random.Generator | None = None, **overrides) -> PolicySnapshot:
    rng = rng or np.random.default_rng(0)
    snap = PolicySnapshot(
        version=3,
        env_id="FetchReach-v4",
        layer_sizes=list(SIZES),
        weights=rng.normal(size=flat_weight_count(SIZES)).astype(np.float32),
        obs_mean=rng.normal(size=OBS).astype(np.float32),
        obs_std=rng.uniform(0.5, 2.0, OBS).astype(np.float32),
        goal_mean=rng.normal(size=GOAL).astype(np.float32),
        goal_std=rng.uniform(0.5, 2.0, GOAL).astype(np.float32),
        clip_obs=5.0,
        max_action=2.0,
    )
    return dataclasses.replace(snap, **overrides)


def test_flat_weight_count() -> None:
    assert flat_weight_count([8, 6, 4, 2]) == 8 * 6 + 6 + 6 * 4 + 4 + 4 * 2 + 2
    assert flat_weight_count([28, 256, 256, 256, 4]) == 28 * 256 + 256 + 2 * (256 * 256 + 256) + 256 * 4 + 4


def test_valid_snapshot_passes() -> None:
    make_snapshot().validate()


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"layer_sizes": [8]}, "at least"),
        ({"layer_sizes": [8, 0, 4, 2]}, "positive"),
        ({"weights": np.zeros(10, np.float32)}, "weights has 10"),
        ({"obs_std": np.ones(OBS + 1, np.float32)}, "obs_std"),
        ({"goal_std": np.ones(GOAL - 1, np.float32)}, "goal_std"),
        ({"obs_mean": np.zeros(OBS + 1, np.float32), "obs_std": np.ones(OBS + 1, np.float32)}, "input size"),
        ({"obs_std": np.array([1, 1, 0, 1, 1], np.float32)}, "std"),
        ({"goal_std": np.array([1, -1, 1], np.float32)}, "std"),
        ({"goal_mean": np.array([0, np.nan, 0], np.float32)}, "non-finite"),
        ({"max_action": 0.0}, "max_action"),
        ({"max_action": -1.0}, "max_action"),
    ],
)
def test_validation_errors(overrides: dict, message: str) -> None:
    snap = make_snapshot(**overrides)
    with pytest.raises(ValueError, match=message):
        snap.validate()
    with pytest.raises(ValueError):
        NumpyActor(snap)


def test_nonfinite_weight_rejected() -> None:
    snap = make_snapshot()
    snap.weights[7] = np.inf
    with pytest.raises(ValueError, match="weights contains non-finite"):
        snap.validate()


def reference_forward(snap: PolicySnapshot, o: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Straightforward float64 forward pass to check NumpyActor against."""
    on = np.clip((o - snap.obs_mean) / snap.obs_std, -snap.clip_obs, snap.clip_obs)
    gn = np.clip((g - snap.goal_mean) / snap.goal_std, -snap.clip_obs, snap.clip_obs)
    x = np.concatenate([on, gn], -1).astype(np.float64)
    pos = 0
    sizes = snap.layer_sizes
    for i in range(len(sizes) - 1):
        n_in, n_out = sizes[i], sizes[i + 1]
        w = snap.weights[pos : pos + n_in * n_out].reshape(n_out, n_in)
        pos += n_in * n_out
        b = snap.weights[pos : pos + n_out]
        pos += n_out
        x = x @ w.T + b
        if i < len(sizes) - 2:
            x = np.maximum(x, 0)
    return np.tanh(x) * snap.max_action


def test_actor_matches_reference_and_1d_input() -> None:
    rng = np.random.default_rng(1)
    snap = make_snapshot(rng)
    actor = NumpyActor(snap)
    o = rng.normal(size=(10, OBS)).astype(np.float32) * 3
    g = rng.normal(size=(10, GOAL)).astype(np.float32) * 3
    u = actor.act(o, g)
    assert u.shape == (10, ACT) and u.dtype == np.float32
    np.testing.assert_allclose(u, reference_forward(snap, o, g), atol=1e-5)
    assert np.abs(u).max() <= snap.max_action
    assert np.abs(u).max() > 0.5  # not trivially saturated at zero
    single = actor.act(o[3], g[3])
    assert single.shape == (ACT,)
    np.testing.assert_allclose(single, u[3], atol=1e-6)


def test_actor_rejects_wrong_shapes() -> None:
    actor = NumpyActor(make_snapshot())
    with pytest.raises(ValueError):
        actor.act(np.zeros((2, OBS + 1)), np.zeros((2, GOAL)))
    with pytest.raises(ValueError):
        actor.act(np.zeros((2, OBS)), np.zeros((3, GOAL)))


def test_no_noise_returns_deterministic() -> None:
    rng = np.random.default_rng(2)
    det = rng.uniform(-1, 1, size=(50, 4)).astype(np.float32)
    out = exploration_actions(det, rng, noise_eps=0.0, random_eps=0.0, max_action=1.0)
    np.testing.assert_array_equal(out, det)


def test_random_eps_one_gives_uniform_rows() -> None:
    rng = np.random.default_rng(3)
    det = np.full((20000, 4), 0.3, np.float32)
    out = exploration_actions(det, rng, noise_eps=0.2, random_eps=1.0, max_action=2.0)
    assert out.shape == det.shape
    assert np.all(np.abs(out) <= 2.0)
    # uniform on [-2, 2]: mean 0, variance 16/12, and no trace of the 0.3 deterministic action
    np.testing.assert_allclose(out.mean(0), 0.0, atol=0.05)
    np.testing.assert_allclose(out.var(0), 16 / 12, rtol=0.05)
    hist, _ = np.histogram(out[:, 0], bins=8, range=(-2, 2))
    np.testing.assert_allclose(hist / len(out), 1 / 8, atol=0.01)


def test_gaussian_noise_statistics_and_clip() -> None:
    rng = np.random.default_rng(4)
    det = np.zeros((40000, 3), np.float32)
    det[:, 2] = 0.95  # near the bound: clipping must keep it in range
    out = exploration_actions(det, rng, noise_eps=0.1, random_eps=0.0, max_action=2.0)
    np.testing.assert_allclose(out[:, :2].std(0), 0.2, rtol=0.03)
    np.testing.assert_allclose(out[:, :2].mean(0), 0.0, atol=0.01)
    big = exploration_actions(det, rng, noise_eps=1.0, random_eps=0.0, max_action=1.0)
    assert np.abs(big).max() <= 1.0
    assert np.mean(big == 1.0) > 0.1  # clipped mass sits exactly on the bound


def test_random_eps_fraction_replaces_whole_rows() -> None:
    rng = np.random.default_rng(5)
    det = np.full((20000, 4), 0.5, np.float32)
    out = exploration_actions(det, rng, noise_eps=0.0, random_eps=0.3, max_action=1.0)
    changed = np.any(out != det, axis=1)
    assert changed.mean() == pytest.approx(0.3, abs=0.015)
    # replaced rows differ in every coordinate (uniform draws, not a mix of old and new)
    assert np.all(out[changed] != 0.5)


def test_exploration_1d_and_bad_args() -> None:
    rng = np.random.default_rng(6)
    out = exploration_actions(np.zeros(4), rng, 0.2, 0.3, 1.0)
    assert out.shape == (4,) and out.dtype == np.float32
    with pytest.raises(ValueError):
        exploration_actions(np.zeros(4), rng, 0.2, 1.5, 1.0)


def test_policy_module_does_not_import_torch() -> None:
    # The env node runs without torch; a fresh interpreter shows what the module pulls in.
    import os
    import subprocess
    import sys

    import cdp_core

    root = os.path.dirname(os.path.dirname(os.path.abspath(cdp_core.__file__)))
    code = "import sys, cdp_core.policy; sys.exit('torch' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], env={**os.environ, "PYTHONPATH": root})
    assert result.returncode == 0
