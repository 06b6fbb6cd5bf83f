"""A live replay node: rejects bad episodes and requests with reasons and keeps serving;
serves PER's priorities and CDP's refits through its services; refuses another run's buffer."""
import math

import numpy as np
import pytest
from cdp_msgs.msg import DensityStats, Episode, ReplayStats
from cdp_msgs.srv import RefitDensity, SampleBatch, UpdatePriorities
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from cdp_core.replay import ReplayConfig, ReplayMemory
from cdp_core.spec import EpisodeSpec
from cdp_bridge.convert import sample_request
from conftest import ROOT, RUN_HER, announce_task, wait_until

pytestmark = pytest.mark.integration
T, OBS, GOAL, ACT = 50, 10, 3, 4  # FetchReach-v4


def episode(**override):
    msg = Episode(source="test", sequence=0, policy_version=-1, env_id="FetchReach-v4",
                  horizon=T, obs_dim=OBS, goal_dim=GOAL, action_dim=ACT)
    msg.observations = np.zeros((T + 1) * OBS, np.float32).tolist()
    msg.achieved_goals = np.linspace(0, 1, (T + 1) * GOAL).astype(np.float32).tolist()
    msg.desired_goals = np.full(T * GOAL, 0.5, np.float32).tolist()
    msg.actions = np.zeros(T * ACT, np.float32).tolist()
    msg.is_success = [False] * T
    for key, value in override.items():
        setattr(msg, key, value)
    return msg


def start_replay_node(processes, tmp_path, *params, name="replay"):
    args = ["ros2", "run", "cdp_replay_node", "replay_node", "--ros-args",
            "-p", "env_id:=FetchReach-v4", "-p", "max_batch_size:=1000",
            "-p", "stats_period_s:=0.5"]
    for p in params:
        args += ["-p", p]
    log = tmp_path / f"{name}.log"
    proc = processes.popen(args, stdout=open(log, "w"), stderr=-2, cwd=ROOT)  # -2: STDOUT
    return proc, log


@pytest.fixture(autouse=True)
def fetch_reach_announced(ros_client):
    """The TaskSpec an env node of FetchReach-v4 announces: the replay node serves it."""
    return announce_task(ros_client.node)


@pytest.fixture
def replay_node(processes, tmp_path):
    proc, _ = start_replay_node(processes, tmp_path)
    return proc


def episode_publisher(client):
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)
    pub = client.node.create_publisher(Episode, "episodes", qos)
    wait_until(lambda: pub.get_subscription_count() > 0, 60, what="episode subscription matched")
    return pub


def publish_until_stored(client, pub, episodes, sample, total=None):
    """Publish, then wait until the node holds `total` episodes (default: len(episodes),
    for a node that held none before)."""
    total = len(episodes) if total is None else total
    for msg in episodes:
        pub.publish(msg)

    def stored():
        answer = client.call(sample, sample_request(1, RUN_HER))
        return answer.success and answer.episodes_stored >= total
    wait_until(stored, 30, interval=0.1, what=f"{total} episodes stored")


def test_bad_input_is_rejected_and_the_node_keeps_serving(replay_node, ros_client, tmp_path):
    client = ros_client
    stats = client.subscribe(ReplayStats, "replay_stats")
    sample = client.node.create_client(SampleBatch, "sample_batch")
    refit = client.node.create_client(RefitDensity, "refit_density")
    pub = episode_publisher(client)

    empty = client.call(sample, sample_request(8, RUN_HER))
    assert not empty.success and "empty" in empty.message
    for size in (0, 1001):
        bad = client.call(sample, sample_request(size, RUN_HER))
        assert not bad.success and "batch_size" in bad.message and len(bad.o) == 0

    nan_goals = np.zeros((T + 1) * GOAL, np.float32)
    nan_goals[7] = math.nan
    bad_episodes = [
        episode(env_id="FetchPush-v4"),
        episode(obs_dim=25),
        episode(actions=[0.0] * (T * ACT - 1)),
        episode(achieved_goals=nan_goals.tolist()),
        episode(is_success=[True] * 3),
    ]
    for i, msg in enumerate(bad_episodes):
        msg.sequence = i
        pub.publish(msg)
    publish_until_stored(client, pub, [episode(sequence=len(bad_episodes))], sample)
    batch = client.call(sample, sample_request(64, RUN_HER))
    assert batch.success and batch.episodes_stored == 1
    assert batch.batch_size == 64 and len(batch.o) == 64 * OBS and len(batch.g) == 64 * GOAL
    assert len(batch.r) == 64 and set(np.unique(batch.r)) <= {-1.0, 0.0}
    assert max(batch.time_indices) < T and set(batch.trajectory_indices) == {0}
    assert len(batch.weights) == 0 and len(batch.extra_names) == len(batch.extra_values) == 0

    report = client.call(refit, RefitDensity.Request(epoch=0))
    assert report.success and report.stored_episodes == 1 and report.stored_transitions == T
    wait_until(lambda: stats and stats[-1].rejected_episodes == len(bad_episodes), 10,
               what="stats counting the rejected episodes")
    # the 2 bad sizes; an empty buffer's "not yet" answers are no rejection
    assert stats[-1].accepted_episodes == 1 and stats[-1].rejected_requests == 2
    assert "is_success" in stats[-1].last_rejection or "SampleBatch" in stats[-1].last_rejection
    assert replay_node.poll() is None, "replay node died"
    log = open(tmp_path / "replay.log").read()
    for reason in ("env id", "dimensions", "actions has", "NaN", "is_success", "empty"):
        assert reason in log, reason


def moving_episodes(n, seed=0):
    """Episodes whose achieved goals wander: a density model has something to fit."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        ag = np.cumsum(rng.normal(0, 0.01 * (1 + 5 * (i % 7 == 0)), ((T + 1), GOAL)), axis=0)
        out.append(episode(sequence=i, achieved_goals=ag.astype(np.float32).ravel().tolist()))
    return out


def test_per_node_serves_weights_and_applies_priority_updates(processes, ros_client, tmp_path):
    start_replay_node(processes, tmp_path, "replay_method:=per")
    client = ros_client
    sample = client.node.create_client(SampleBatch, "sample_batch")
    update = client.node.create_client(UpdatePriorities, "update_priorities")
    pub = episode_publisher(client)
    publish_until_stored(client, pub, moving_episodes(20), sample)

    batch = client.call(sample, sample_request(256, RUN_HER))
    assert batch.success and len(batch.weights) == 256
    w = np.frombuffer(batch.weights, np.float32)
    assert np.all((w > 0) & (w <= 1))
    # Refused with reasons, nothing changed:
    bad = client.call(update, UpdatePriorities.Request(trajectory_indices=[0, 1],
                                                       time_indices=[0], td_errors=[1.0, 1.0]))
    assert not bad.success and "differ in length" in bad.message and bad.updated == 0
    bad = client.call(update, UpdatePriorities.Request(trajectory_indices=[999],
                                                       time_indices=[0], td_errors=[1.0]))
    assert not bad.success and "unknown transition" in bad.message
    bad = client.call(update, UpdatePriorities.Request(trajectory_indices=[0], time_indices=[0],
                                                       td_errors=[math.nan]))
    assert not bad.success and "NaN" in bad.message
    # Every stored transition gets |TD| 1e-3, one an absurd 1e30, which the node clips to the
    # task's horizon T = 50 (per_max_td 0): priorities (|TD| + eps)^0.6 give it
    # 50^0.6 / (50^0.6 + 999 * 1e-3^0.6) = 0.40 of the draws, not all of them.
    slots, steps = np.divmod(np.arange(20 * T), T)
    td = np.full(20 * T, 1e-3, np.float32)
    td[7 * T + 13] = 1e30
    ok = client.call(update, UpdatePriorities.Request(
        trajectory_indices=slots.astype(np.uint32).tolist(),
        time_indices=steps.astype(np.uint32).tolist(), td_errors=td.tolist()))
    assert ok.success and ok.updated == 20 * T
    hot, rest = (50 + 1e-6) ** 0.6, 999 * (1e-3 + 1e-6) ** 0.6
    expected = hot / (hot + rest)
    after = client.call(sample, sample_request(1000, RUN_HER))
    hits = np.mean((np.frombuffer(after.trajectory_indices, np.uint32) == 7)
                   & (np.frombuffer(after.time_indices, np.uint32) == 13))
    assert abs(hits - expected) < 5 * np.sqrt(expected * (1 - expected) / 1000), (hits, expected)
    bad = client.call(update, UpdatePriorities.Request(trajectory_indices=[0], time_indices=[0],
                                                       td_errors=[-1.0]))
    assert not bad.success and "negative" in bad.message
    w = np.frombuffer(after.weights, np.float32)
    assert w.min() < 0.5 * w.max()  # the hot transition is down-weighted


def test_cdp_node_refits_publishes_density_stats_and_serves_complementary_density(
        processes, ros_client, tmp_path):
    start_replay_node(processes, tmp_path, "replay_method:=cdp", "max_epoch:=5")
    client = ros_client
    density = client.subscribe(DensityStats, "density_stats")
    sample = client.node.create_client(SampleBatch, "sample_batch")
    refit = client.node.create_client(RefitDensity, "refit_density")
    pub = episode_publisher(client)

    empty = client.call(refit, RefitDensity.Request(epoch=0))  # nothing stored: refused
    assert not empty.success and empty.fit_samples == 0 and "empty" in empty.message
    for epoch, reason in ((-2**63, "negative"), (9, "past the run's last epoch 5")):
        forged = client.call(refit, RefitDensity.Request(epoch=epoch))
        assert not forged.success and reason in forged.message, forged.message
    publish_until_stored(client, pub, moving_episodes(60, seed=1), sample)
    before = client.call(sample, sample_request(64, RUN_HER))
    assert list(before.extra_names) == [] and len(before.extra_values) == 0  # no model yet
    report = client.call(refit, RefitDensity.Request(epoch=3))
    assert report.success and report.fit_samples == 60 and report.fit_iterations > 0
    assert report.effective_components >= 1
    wait_until(lambda: density, 10, what="a DensityStats message")
    stats = density[-1]
    assert stats.epoch == 3 and stats.fit_samples == 60 and stats.stored_episodes == 60
    assert stats.log_density_min <= stats.log_density_mean <= stats.log_density_max
    assert 1.0 < stats.effective_trajectories < 60.0  # rank-based: not uniform, not one
    counts, comp_of_slot = np.zeros(60), np.full(60, np.nan)
    for _ in range(5):
        after = client.call(sample, sample_request(1000, RUN_HER))
        assert list(after.extra_names) == ["complementary_density"]
        comp = np.frombuffer(after.extra_values, np.float32)
        assert comp.shape == (1000,) and np.all((comp >= 0) & (comp <= 1))
        slots = np.frombuffer(after.trajectory_indices, np.uint32)
        counts += np.bincount(slots, minlength=60)
        comp_of_slot[slots] = comp
    # Replayed by rank (p proportional to rank 0..59, so p = k / 1770): the most common
    # trajectory is never drawn, the rarest about twice as often as under uniform replay
    # (59/1770 of 5000 = 167 draws against 83; uniform gives 83 +- 9).
    assert counts.min() == 0 and np.sum(counts == 0) <= 3
    assert counts.max() > 1.6 * counts.mean()
    assert np.isfinite(comp_of_slot[counts > 0]).all()


def test_resume_with_another_tasks_buffer_is_refused_with_its_reason(processes, tmp_path):
    path = tmp_path / "replay.npz"
    other = ReplayMemory(EpisodeSpec("FetchPush-v4", 50, 25, 3, 4), lambda ag, g: ag[..., 0] * 0,
                         ReplayConfig())
    other.save(str(path), epoch=2)
    proc, log = start_replay_node(processes, tmp_path, "resume:=true",
                                  f"checkpoint_path:={path}")
    assert proc.wait(timeout=120) != 0
    text = log.read_text()
    assert "does not fit this replay node" in text
    assert "env_id is 'FetchPush-v4', here 'FetchReach-v4'" in text and "obs_dim is 25" in text


def test_a_node_started_with_another_nodes_params_file_refuses_to_start(processes, tmp_path):
    other = tmp_path / "learner_node.yaml"
    other.write_text("learner_node:\n  ros__parameters:\n    env_id: FetchPush-v4\n")
    log = tmp_path / "replay.log"
    proc = processes.popen(["ros2", "run", "cdp_replay_node", "replay_node", "--ros-args",
                            "--params-file", str(other)], stdout=open(log, "w"), stderr=-2,
                           cwd=ROOT)
    assert proc.wait(timeout=120) != 0
    assert "has a section for /replay_node" in log.read_text()


def test_a_restarted_replay_node_still_refuses_what_it_had_accepted(processes, ros_client,
                                                                     tmp_path):
    """kill -9 of the replay node, one episode before and one after its epoch snapshot: the
    restarted node (resume) holds both, and a resend of either is refused as a duplicate."""
    import os
    import signal
    import time

    path = tmp_path / "replay.npz"
    params = ("resume:=true", f"checkpoint_path:={path}")
    proc, _ = start_replay_node(processes, tmp_path, *params)
    client = ros_client
    sample = client.node.create_client(SampleBatch, "sample_batch")
    refit = client.node.create_client(RefitDensity, "refit_density")
    pub = episode_publisher(client)
    first = episode(source="env_node_0", incarnation=5, sequence=0)
    second = episode(source="env_node_0", incarnation=5, sequence=1)
    publish_until_stored(client, pub, [first], sample)
    assert client.call(refit, RefitDensity.Request(epoch=0)).success  # snapshot with episode 0
    publish_until_stored(client, pub, [second], sample, total=2)  # in the episode log only
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)

    _, log = start_replay_node(processes, tmp_path, *params, name="replay_restarted")

    def stored_now():
        # Asked again until answered, as the learner does: an answer sent before the new
        # server has matched this client's response reader is lost.
        future = sample.call_async(sample_request(1, RUN_HER))
        deadline = time.monotonic() + 2.0
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.05)
        return future.result().episodes_stored if future.done() else None
    wait_until(lambda: stored_now() is not None, 60, what="an answer of the restarted node")
    # An answer can still be lost under load (None): asked until one says 2.
    wait_until(lambda: stored_now() == 2, 30, what="the 2 episodes recovered")

    def stored_after_publishing(msg, want):
        pub.publish(msg)  # again until the restarted node's subscription has matched
        return stored_now() == want
    new = episode(source="env_node_0", incarnation=5, sequence=2)
    wait_until(lambda: stored_after_publishing(new, 3), 60, interval=1.0,
               what="a new episode stored by the restarted node")
    pub.publish(first)
    pub.publish(second)
    # Refusals are logged as the first of their kind in full (the resend of episode 0, or a
    # repeat of the new one, published until it was stored), the rest in a summary each 10 s.
    wait_until(lambda: "last: episode 1: duplicate: episode 1 of 'env_node_0'"
               in log.read_text(), 30, what="the resend of episode 1 refused")
    assert "from 'env_node_0': duplicate: episode" in log.read_text()
    answers = []
    wait_until(lambda: answers.append(stored_now()) or answers[-1] is not None, 30,
               what="an answer after the resends")
    assert answers[-1] == 3, answers
