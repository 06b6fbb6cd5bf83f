"""RunningNormalizer: plain statistics at trim 0, the trimmed episodes' bounded influence,
exact bookkeeping of the extremes, clipping, eps floor, input checks, state round-trips."""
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


def test_untrimmed_matches_numpy_over_episodes_of_any_length() -> None:
    rng = np.random.default_rng(0)
    scale = np.array([0.5, 2.0, 10.0, 1.0])
    shift = np.array([3.0, -1.0, 100.0, 0.0])
    chunks = [rng.normal(size=(n, 4)) * scale + shift for n in (7, 50, 1, 200)]
    norm = RunningNormalizer(4, eps=1e-2)
    for c in chunks:
        norm.update(c)  # one episode each
    blocks = rng.normal(size=(6, 30, 4)) * scale + shift
    norm.update(blocks)
    all_x = np.concatenate(chunks + list(blocks))
    assert norm.count == len(all_x) and norm.episodes == 10
    np.testing.assert_allclose(norm.mean, all_x.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(norm.std, all_x.std(0), rtol=1e-4)


def reference(blocks: np.ndarray, trim: int, eps: float = 1e-2):
    """The trimmed statistics written out over all episodes at once (equal lengths)."""
    mu, v = blocks.mean(1), blocks.var(1)
    t = min(trim, (len(blocks) - 1) // 2)
    kept_mu = np.sort(mu, 0)[t:len(mu) - t]
    kept_v = np.sort(v, 0)[t:len(v) - t]
    mean = kept_mu.mean(0)
    return mean, np.sqrt(np.maximum(eps**2, kept_v.mean(0) + kept_mu.var(0)))


@pytest.mark.parametrize("trim", [1, 3, 5])
def test_streamed_extremes_give_exactly_the_trimmed_statistics(trim) -> None:
    rng = np.random.default_rng(trim)
    blocks = rng.normal(size=(40, 20, 3)) * rng.uniform(0.1, 3, (40, 1, 3)) + \
        rng.normal(size=(40, 1, 3))
    norm = RunningNormalizer(3, trim=trim)
    start = 0
    for n in (1, 1, 2, 5, 3, 13, 15):  # B passes 2 * trim at different points
        norm.update(blocks[start:start + n])
        start += n
        mean, std = reference(blocks[:start], trim)
        np.testing.assert_allclose(norm.mean, mean, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(norm.std, std, rtol=1e-5)
    assert start == 40 and norm.episodes == 40


def test_early_on_the_statistics_are_the_median_episodes() -> None:
    norm = RunningNormalizer(1, trim=5)
    norm.update(np.array([[[0.0], [2.0]], [[9.0], [11.0]], [[-52.0], [-48.0]]]))
    # 3 episodes: one trimmed per side; the median mean (1) and variance (1) remain
    assert norm.mean[0] == pytest.approx(1.0) and norm.std[0] == pytest.approx(1.0)


def genuine_episodes(rng, n, T=50, dim=4):
    return rng.normal(size=(n, T, dim)) * 0.05 + rng.normal(size=(n, 1, dim)) * 0.1 + 1.3


@pytest.mark.parametrize("pattern", ["high", "low", "both", "alternating", "constant"])
@pytest.mark.parametrize("when", ["first", "middle", "last"])
def test_a_handful_of_in_bound_extreme_episodes_cannot_move_the_statistics(pattern, when):
    """Up to `trim` episodes, any values inside the task's bounds (|x| <= 99 here), at any
    time: the mean moves by at most trim / (B - 2 trim) of the genuine episode means' spread,
    and the std stays between the genuine episodes' trimmed and untrimmed std (the poison
    takes the place of genuine extremes). Untrimmed, the same episodes move them by tens of
    stds."""
    rng = np.random.default_rng(7)
    trim, dim, T = 5, 4, 50
    genuine = genuine_episodes(rng, 200, T, dim)
    poison = {
        "high": np.full((trim, T, dim), 99.0),
        "low": np.full((trim, T, dim), -99.0),
        "both": np.concatenate([np.full((2, T, dim), 99.0), np.full((3, T, dim), -99.0)]),
        "alternating": np.where(np.arange(T)[None, :, None] % 2, 99.0, -99.0)
        * np.ones((trim, T, dim)),
        "constant": np.full((trim, T, dim), 1.3),  # zero variance: pulls the std down
    }[pattern]
    at = {"first": 0, "middle": 100, "last": 200}[when]
    stream = np.concatenate([genuine[:at], poison, genuine[at:]])
    clean, genuine_plain = RunningNormalizer(dim, trim=trim), RunningNormalizer(dim)
    attacked, plain = RunningNormalizer(dim, trim=trim), RunningNormalizer(dim)
    for start in range(0, len(genuine), 16):
        clean.update(genuine[start:start + 16])
        genuine_plain.update(genuine[start:start + 16])
    for start in range(0, len(stream), 16):
        attacked.update(stream[start:start + 16])
        plain.update(stream[start:start + 16])
    mu = genuine.mean(1)
    spread = mu.max(0) - mu.min(0)
    bound = trim / (len(stream) - 2 * trim) * spread
    assert (np.abs(attacked.mean - clean.mean) <= bound + 1e-6).all()
    low = np.minimum(clean.std, genuine_plain.std)
    high = np.maximum(clean.std, genuine_plain.std)
    assert (attacked.std >= 0.98 * low).all() and (attacked.std <= 1.02 * high).all()
    assert (high / low).max() < 1.15
    if pattern != "constant":
        assert (np.abs(plain.mean - clean.mean) / clean.std).max() > 10 or \
            (plain.std / clean.std).max() > 10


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
        np.ones((1, 2, 2, 3)),
        np.array([[1.0, np.nan, 2.0]]),
        np.array([[[1.0, 2.0, np.inf]]]),
    ],
)
def test_bad_input_rejected_stats_unchanged(bad: np.ndarray) -> None:
    norm = RunningNormalizer(3, trim=2)
    norm.update(np.array([[1.0, 2.0, 3.0], [3.0, 2.0, 1.0]]))
    before = norm.state_dict()
    with pytest.raises(ValueError):
        norm.update(bad)
    after = norm.state_dict()
    assert after.keys() == before.keys()
    for key in before:
        np.testing.assert_array_equal(after[key], before[key])
    assert after["count"] == 2 and after["episodes"] == 1


def test_normalize_rejects_wrong_dim() -> None:
    with pytest.raises(ValueError):
        RunningNormalizer(3).normalize(np.ones((2, 4)))


def test_state_round_trip_keeps_the_extremes() -> None:
    rng = np.random.default_rng(2)
    norm = RunningNormalizer(3, eps=0.1, clip_range=3.0, trim=4)
    norm.update(rng.normal(size=(30, 10, 3)) * 4 + 1)
    other = RunningNormalizer(3)
    other.load_state_dict(norm.state_dict())
    np.testing.assert_array_equal(other.mean, norm.mean)
    np.testing.assert_array_equal(other.std, norm.std)
    assert other.clip_range == 3.0 and other.eps == 0.1 and other.trim == 4
    x = rng.normal(size=(5, 3)) * 10
    np.testing.assert_array_equal(other.normalize(x), norm.normalize(x))
    more = rng.normal(size=(7, 10, 3)) * 9
    norm.update(more)
    other.update(more)  # the restored extremes trim as the originals do
    np.testing.assert_allclose(other.std, norm.std, rtol=1e-6)
    # state is a copy: later updates to the source do not leak into it
    state = norm.state_dict()
    norm.update(np.ones((1, 3)))
    assert state["count"] == 370 and state["episodes"] == 37
    with pytest.raises(ValueError):
        RunningNormalizer(4).load_state_dict(state)
    state["ext_mu"] = state["ext_mu"][:3]
    with pytest.raises(ValueError, match="does not fit"):
        RunningNormalizer(3).load_state_dict(state)


def test_a_checkpoint_of_the_plain_normalizer_loads_as_an_untrimmed_base() -> None:
    rng = np.random.default_rng(3)
    x = rng.normal(size=(500, 2)) * [2.0, 0.3] + [1.0, -4.0]
    legacy = {"sum": x.sum(0), "sumsq": np.square(x).sum(0), "count": 500.0,
              "eps": 0.01, "clip_range": 5.0}
    norm = RunningNormalizer(2, trim=5)
    norm.load_state_dict(legacy)
    np.testing.assert_allclose(norm.mean, x.mean(0), rtol=1e-6)
    np.testing.assert_allclose(norm.std, x.std(0), rtol=1e-6)
    assert norm.count == 500 and norm.trim == 5
    more = rng.normal(size=(3, 100, 2)) * [2.0, 0.3] + [1.0, -4.0]
    norm.update(more)  # 3 episodes: the median one joins the base, which is never trimmed
    kept = more[np.argsort(more.mean(1), 0)[1], np.arange(100)[:, None], np.arange(2)]
    assert norm.count == 800
    np.testing.assert_allclose(norm.mean, np.concatenate([x, kept]).mean(0), rtol=1e-5)
    bad = dict(legacy, count=-1.0)
    with pytest.raises(ValueError, match="invalid"):
        RunningNormalizer(2).load_state_dict(bad)
