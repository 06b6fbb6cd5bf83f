"""A fourth replay method written against cdp_core.samplers' contract alone, registered from
this file, runs through ReplayMemory (store, draw, refit outside the lock, checkpoint) and is
accepted by a run's config by name."""
import os
import sys
import threading

import numpy as np
import pytest

from cdp_core.config import ReplayConfig
from cdp_core.episode import EpisodeArrays
from cdp_core.replay import ReplayMemory
from cdp_core.samplers import SAMPLERS, Draw, RefitReport, Sampler, register_sampler
from cdp_core.spec import EpisodeSpec
from cdp_core.stack import ConfigError, StackConfig

SPEC = EpisodeSpec("FetchReach-v4", horizon=5, obs_dim=3, goal_dim=3, action_dim=2)


def reward_fn(ag2, g):
    return -(np.linalg.norm(ag2 - g, axis=-1) > 0.05).astype(np.float32)


def episode(value: float) -> EpisodeArrays:
    T = SPEC.horizon
    return EpisodeArrays(np.full((T + 1, 3), value, np.float32),
                         np.full((T + 1, 3), value, np.float32), np.zeros((T, 3), np.float32),
                         np.zeros((T, 2), np.float32), np.zeros(T, bool))


class RecentFirst(Sampler):
    """Toy method: trajectories weighted by recency (newest stored = heaviest), reweighted
    at each refit by the mean achieved-goal value it computes outside the lock."""

    fits_model = True

    def __init__(self, memory, settings=None):
        super().__init__(memory, settings)
        self.order = np.zeros(memory.capacity, np.int64)  # store count of each slot
        self.scale = 1.0
        self.calls: list[str] = []
        self.fitting = threading.Event()
        self.release = threading.Event()

    def stored(self, slot):
        self.order[slot] = self.memory.stored_total
        self.calls.append("stored")

    def probabilities(self):
        weights = np.zeros(self.memory.capacity)
        n = self.memory.size
        weights[:n] = self.order[:n].astype(float) ** self.scale
        return weights / weights.sum()

    def draw(self, batch_size, rng):
        p = self.probabilities()[: self.memory.size]
        slots = rng.choice(self.memory.size, batch_size, p=p)
        return Draw(slots, rng.integers(0, self.memory.horizon, batch_size))

    def refit_begin(self, epoch):
        if self.memory.size == 0:
            return RefitReport(0, 0, success=False, message="empty")
        return self.memory.trajectory_features().copy()

    def refit_compute(self, features):
        self.fitting.set()
        assert self.release.wait(10)
        return 1.0 + float(np.abs(features).mean() > 0.5)

    def refit_commit(self, epoch, features, scale):
        self.scale = scale
        return RefitReport(self.memory.size, self.memory.transitions, fitted=True,
                           message=f"epoch {epoch}: scale {scale}")

    def state(self):
        return {"toy_order": self.order[: self.memory.size].copy()}, {"toy_scale": self.scale}

    def check_state(self, arrays, meta, n):
        return "" if arrays.get("toy_order", np.zeros(0)).shape == (n,) else "toy_order missing"

    def restore(self, arrays, meta, n):
        self.order[:n] = arrays["toy_order"]
        self.scale = meta["toy_scale"]


@pytest.fixture
def toy_method():
    register_sampler("recent_first", RecentFirst)
    yield "recent_first"
    SAMPLERS.pop("recent_first")


def test_a_toy_sampler_runs_through_the_memory(toy_method, tmp_path):
    memory = ReplayMemory(SPEC, reward_fn, ReplayConfig(replay_method=toy_method,
                                                        capacity_transitions=50))
    sampler = memory.sampler
    assert not hasattr(sampler.memory, "lock") and not hasattr(sampler.memory, "buffer")
    assert not memory.refit(0).success  # nothing stored yet: the sampler's own reason
    for i in range(6):
        memory.add_episode(episode(0.1 * i))
    assert sampler.calls == ["stored"] * 6
    batch = memory.sample(4000)
    counts = np.bincount(batch.slots, minlength=6)
    assert counts[5] > counts[0] * 3  # newest most likely: the draw is the sampler's
    assert batch.o.shape == (4000, 3) and batch.weights is None

    # The memory runs refit_compute without its lock: sampling goes on during the fit.
    result = {}
    thread = threading.Thread(target=lambda: result.update(report=memory.refit(1)))
    thread.start()
    assert sampler.fitting.wait(10)
    assert memory.sample(8).o.shape == (8, 3)  # served while the refit computes
    memory.add_episode(episode(0.9))
    sampler.release.set()
    thread.join(10)
    assert result["report"].fitted and "scale" in result["report"].message

    path = str(tmp_path / "replay.npz")
    memory.save(path, epoch=1)
    restored = ReplayMemory(SPEC, reward_fn, ReplayConfig(replay_method=toy_method,
                                                          capacity_transitions=50))
    restored.load(path)
    np.testing.assert_array_equal(restored.sampler.order, sampler.order)
    assert restored.sampler.scale == sampler.scale
    np.testing.assert_allclose(restored.probabilities(), memory.probabilities())


def test_the_memory_refuses_priority_updates_for_a_method_without_them(toy_method):
    memory = ReplayMemory(SPEC, reward_fn, ReplayConfig(replay_method=toy_method))
    memory.add_episode(episode(0.0))
    with pytest.raises(ValueError, match="keeps no TD priorities"):
        memory.update_priorities(np.zeros(1), np.zeros(1), np.ones(1))


def test_a_run_config_takes_a_registered_method_by_name(toy_method):
    cfg = StackConfig.from_sections({"/**": {"env_id": "FetchReach-v4"},
                                     "replay_node": {"replay_method": toy_method}})
    assert cfg.replay.replay_method == toy_method
    with pytest.raises(ConfigError, match="unknown replay_method 'recent_frist' .did you mean "
                                          "recent_first"):
        StackConfig.from_sections({"/**": {"env_id": "FetchReach-v4"},
                                   "replay_node": {"replay_method": "recent_frist"}})


def test_register_refuses_what_is_not_a_sampler():
    with pytest.raises(TypeError):
        register_sampler("nothing", object)
    with pytest.raises(ValueError, match="already registered"):
        register_sampler("cdp", RecentFirst)


PLUGIN = "cdp_test_samplers.recent:RecentWindow"
PLUGINS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "plugins")


@pytest.fixture
def plugins_importable(monkeypatch):
    monkeypatch.syspath_prepend(PLUGINS)
    yield
    for name in [m for m in sys.modules if m.startswith("cdp_test_samplers")]:
        del sys.modules[name]


def test_a_method_from_a_package_draws_with_its_own_settings(plugins_importable):
    from cdp_core.samplers import settings_from_params

    settings = settings_from_params(PLUGIN, {"method.window_episodes": 3, "other": 1})
    assert settings.window_episodes == 3
    memory = ReplayMemory(SPEC, reward_fn, ReplayConfig(replay_method=PLUGIN,
                                                        capacity_transitions=50), settings)
    for i in range(8):  # 10 episodes' room: nothing overwritten yet
        memory.add_episode(episode(0.1 * i))
    batch = memory.sample(2000)
    assert set(np.unique(batch.slots)) == {5, 6, 7}  # the newest three only
    for i in range(4):  # slots wrap: episodes 8..11 go to slots 8, 9, 0, 1
        memory.add_episode(episode(0.5))
    assert set(np.unique(memory.sample(2000).slots)) == {9, 0, 1}


def test_a_method_from_a_package_is_refused_with_the_reason(plugins_importable):
    from cdp_core.samplers import sampler_class, settings_from_params

    for method, reason in (
            ("cdp_test_samplers.nowhere:RecentWindow", "cannot import cdp_test_samplers.nowhere"),
            ("cdp_test_samplers.recent:Missing", "has no Sampler subclass Missing"),
            ("cdp_test_samplers.recent:NotASampler", "has no Sampler subclass NotASampler"),
            ("cdp_test_samplers.recent:", "write package.module:Class"),
            ("recent_window", "unknown replay_method 'recent_window'")):
        with pytest.raises(ValueError, match=reason):
            sampler_class(method)
    with pytest.raises(ValueError, match="method.windows is not a setting of RecentWindow; its "
                                         "settings are method.announce, method.window_episodes"):
        settings_from_params(PLUGIN, {"method.windows": 3})
    with pytest.raises(ValueError, match="window_episodes must be >= 1, not 0"):
        settings_from_params(PLUGIN, {"method.window_episodes": 0})
    with pytest.raises(ValueError, match="UniformSampler has no settings"):
        settings_from_params("uniform", {"method.window_episodes": 3})


def test_a_run_config_checks_a_package_method_and_its_settings(plugins_importable):
    def config(**replay):
        return StackConfig.from_sections({"/**": {"env_id": "FetchReach-v4"},
                                          "replay_node": {"replay_method": PLUGIN, **replay}})

    cfg = config(**{"method.window_episodes": 4})
    params = cfg.node_params()["replay_node"]
    assert params["replay_method"] == PLUGIN
    assert (params["method.window_episodes"], params["method.announce"]) == (4, False)
    assert "method.window_episodes" not in cfg.node_params()["learner_node"]
    assert config().node_params()["replay_node"]["method.window_episodes"] == 8
    for replay, reason in (({"method.window_episodes": "four"}, "method.window_episodes"),
                           ({"method.window_episodes": 0}, "window_episodes must be >= 1"),
                           ({"method.window": 2}, "method.window is not a setting")):
        with pytest.raises(ConfigError, match=reason):
            config(**replay)
    with pytest.raises(ConfigError, match="cannot import cdp_test_samplers.gone"):
        StackConfig.from_sections({"/**": {"env_id": "FetchReach-v4"}, "replay_node": {
            "replay_method": "cdp_test_samplers.gone:RecentWindow"}})
    with pytest.raises(ConfigError, match="UniformSampler has no settings"):
        StackConfig.from_sections({"/**": {"env_id": "FetchReach-v4"},
                                   "replay_node": {"method.window_episodes": 2}})
