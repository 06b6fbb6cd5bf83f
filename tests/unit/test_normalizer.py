"""RunningNormalizer: statistics, clipping, eps floor, input checks, state round-trip."""
from __future__ import annotations

import numpy as np
import pytest

from cdp_core.normalizer import RunningNormalizer


def test_defaults_before_update() -> None:
    norm = RunningNormalizer(3)
    np.testing.assert_array_equal(norm.mean, np.zeros(3, np.float32))
    np.testing.assert_array_equal(norm.std, np.ones(3, np.float32))
    assert norm.mean.dtype == np.float32 and norm.std.dtype == np.float32
    x = np.array([[1.0, -2.0, 3.0]])
    np.testing.assert_allclose(norm.normalize(x), x)


def test_matches_numpy_over_several_updates() -> None:
    rng = np.random.default_rng(0)
    scale = np.array([0.5, 2.0, 10.0, 1.0])
    shift = np.array([3.0, -1.0, 100.0, 0.0])
    chunks = [rng.normal(size=(n, 4)) * scale + shift for n in (7, 50, 1, 200)]
    norm = RunningNormalizer(4, eps=1e-2)
    for c in chunks:
        norm.update(c)
    all_x = np.concatenate(chunks)
    assert norm.count == len(all_x)
    np.testing.assert_allclose(norm.mean, all_x.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(norm.std, all_x.std(0), rtol=1e-4)


def test_update_flattens_leading_dims() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(size=(4, 6, 2)) + 5.0
    norm = RunningNormalizer(2)
    norm.update(x)
    assert norm.count == 24
    np.testing.assert_allclose(norm.mean, x.reshape(-1, 2).mean(0), rtol=1e-5)


def test_normalize_and_clip() -> None:
    norm = RunningNormalizer(1, eps=1e-3, clip_range=2.0)
    norm.update(np.array([[0.0], [2.0]]))  # mean 1, std 1
    out = norm.normalize(np.array([[1.5], [10.0], [-10.0], [0.0]]))
    assert out.dtype == np.float32
    np.testing.assert_allclose(out[:, 0], [0.5, 2.0, -2.0, -1.0], atol=1e-6)


def test_eps_floor_for_constant_feature() -> None:
    norm = RunningNormalizer(2, eps=0.05)
    norm.update(np.tile([[3.0, 1.0]], (10, 1)) + np.array([[0.0, 0.0]] * 5 + [[0.0, 2.0]] * 5))
    std = norm.std
    assert std[0] == pytest.approx(0.05)  # constant: floored to eps, not 0
    assert std[1] == pytest.approx(1.0, rel=1e-6)


@pytest.mark.parametrize(
    "bad",
    [
        np.ones((5, 2)),  # wrong last dimension
        np.ones(4),
        np.array([[1.0, np.nan, 2.0]]),
        np.array([[1.0, 2.0, np.inf]]),
    ],
)
def test_bad_input_rejected_stats_unchanged(bad: np.ndarray) -> None:
    norm = RunningNormalizer(3)
    norm.update(np.array([[1.0, 2.0, 3.0], [3.0, 2.0, 1.0]]))
    before = norm.state_dict()
    with pytest.raises(ValueError):
        norm.update(bad)
    after = norm.state_dict()
    np.testing.assert_array_equal(after["sum"], before["sum"])
    np.testing.assert_array_equal(after["sumsq"], before["sumsq"])
    assert after["count"] == before["count"] == 2


def test_normalize_rejects_wrong_dim() -> None:
    with pytest.raises(ValueError):
        RunningNormalizer(3).normalize(np.ones((2, 4)))


def test_state_round_trip() -> None:
    rng = np.random.default_rng(2)
    norm = RunningNormalizer(3, eps=0.1, clip_range=3.0)
    norm.update(rng.normal(size=(30, 3)) * 4 + 1)
    other = RunningNormalizer(3)
    other.load_state_dict(norm.state_dict())
    np.testing.assert_array_equal(other.mean, norm.mean)
    np.testing.assert_array_equal(other.std, norm.std)
    assert other.clip_range == 3.0 and other.eps == 0.1
    x = rng.normal(size=(5, 3)) * 10
    np.testing.assert_array_equal(other.normalize(x), norm.normalize(x))
    # state is a copy: later updates to the source do not leak into it
    state = norm.state_dict()
    norm.update(np.ones((1, 3)))
    assert state["count"] == 30
    with pytest.raises(ValueError):
        RunningNormalizer(4).load_state_dict(state)
