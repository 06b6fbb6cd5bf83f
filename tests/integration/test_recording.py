"""Recording a live run's accepted episodes (scripts/run.sh --record): the bag holds exactly
what the replay node accepted, in its order, and an independent reader (rosbags) decodes each
to the arrays the buffer holds; a kill -9 mid-recording leaves a bag that opens after
`ros2 bag reindex`, and the restarted replay node records on into the next bag. Played
into a fresh replay node (`ros2 bag play --no-loss`), the bag rebuilds the buffer exactly."""
import os
import signal

import numpy as np
import pytest

from cdp_msgs.srv import RefitDensity

from cdp_core.bag import read_metadata
from cdp_core.replay import read_held
from cdp_core.training import read_csv
from conftest import wait_until
from test_replay_validation import start_replay_node
from test_stack import REACH, RUN, pids_of

pytestmark = pytest.mark.integration
ROS2 = ["python", "-m", "cdp_tools.ros2cli"]


def decoded(bag_path):
    """(key, Episode) of every message of a bag, decoded by rosbags from the bag's own
    embedded definition (no code of ours)."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore, get_types_from_msg

    store = get_typestore(Stores.EMPTY)
    with Reader(bag_path) as reader:
        connections = [c for c in reader.connections if c.msgtype == "cdp_msgs/msg/Episode"]
        if not connections:  # a recording killed before it wrote an episode out
            return []
        (connection,) = connections
        store.register(get_types_from_msg(connection.msgdef.data, connection.msgtype))
        return [store.deserialize_cdr(raw, connection.msgtype)
                for _, _, raw in reader.messages(connections=[connection])]


@pytest.mark.timeout(900)  # three runs of the stack: 2-4 minutes idle, over 5 beside other runs
def test_a_recorded_run_bag_is_the_buffer_and_survives_a_kill(processes, ros_client, tmp_path):
    run_dir = tmp_path / "rec"
    out = processes.run([RUN, REACH, "--run-dir", str(run_dir), "--record",
                         "--set", "learner_node.n_epochs=2"], timeout=600)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    held, _ = read_held(str(run_dir / "checkpoints" / "replay.npz"), "FetchReach-v4")
    episodes = decoded(run_dir / "bag")
    b = held.buffer
    assert len(episodes) == b.size > 0  # every accepted episode, none twice
    T = 50
    for slot, msg in enumerate(episodes):  # the buffer's slots are in accepted order
        np.testing.assert_array_equal(msg.observations.reshape(-1, 10), b.o[slot])
        np.testing.assert_array_equal(msg.actions.reshape(T, 4), b.u[slot])
        np.testing.assert_array_equal(msg.desired_goals.reshape(T, 3), b.g[slot])
    info = processes.run([*ROS2, "bag", "info", str(run_dir / "bag")], timeout=60)
    assert info.returncode == 0, info.stderr
    assert f"Count: {b.size}" in info.stdout and "cdp_msgs/msg/Episode" in info.stdout
    assert "Storage id:        mcap" in info.stdout

    # Played as it is into a fresh replay node (started by hand, with no key) in recorded
    # order, the bag announces its task (its TaskSpec is latched again, as recorded) and
    # rebuilds the buffer: the same episode keys, the same arrays, bit for bit.
    topics = read_metadata(str(run_dir / "bag")).topics.values()
    (topic,) = [t.name for t in topics if t.type == "cdp_msgs/msg/Episode"]  # /cdp_<id>/episodes
    (task_topic,) = [t.name for t in topics if t.type == "cdp_msgs/msg/TaskSpec"]
    replayed = tmp_path / "replayed.npz"
    start_replay_node(processes, tmp_path, f"checkpoint_path:={replayed}", name="replayed")
    play = processes.run([*ROS2, "bag", "play", str(run_dir / "bag"), "--no-loss",
                          "--wait-for-subscriptions", "1",
                          "--remap", f"{topic}:=/episodes", f"{task_topic}:=/task_spec"],
                         timeout=120)
    assert play.returncode == 0 and f"[play] {b.size + 1} messages" in play.stderr, play.stderr
    refit = ros_client.node.create_client(RefitDensity, "refit_density")
    wait_until(lambda: ros_client.call(refit, RefitDensity.Request(epoch=0)).stored_episodes
               == b.size, 60, interval=0.5, what="every played episode stored")
    again, again_admission = read_held(str(replayed), "FetchReach-v4")
    _, admission = read_held(str(run_dir / "checkpoints" / "replay.npz"), "FetchReach-v4")
    assert again.buffer.size == b.size
    assert sorted(again_admission.state()) == sorted(admission.state())
    for name in ("o", "ag", "g", "u"):
        np.testing.assert_array_equal(getattr(again.buffer, name)[:b.size],
                                      getattr(b, name)[:b.size])

    # A new run preloaded with the bag: its replay node stores every recorded episode
    # before its own, and its learner's normalizers take them.
    preloaded = tmp_path / "preloaded"
    out = processes.run([RUN, REACH, "--run-dir", str(preloaded), "--set",
                         f"all.preload={run_dir / 'bag'}", "--set", "learner_node.n_epochs=1"],
                        timeout=600)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert f"preload: took {b.size} episodes" in (preloaded / "logs" / "replay_node.log").read_text()
    learner_log = (preloaded / "logs" / "learner_node.log").read_text()
    assert f"preload: took {b.size} episodes" in learner_log and "into the normalizers" in learner_log
    mixed, _ = read_held(str(preloaded / "checkpoints" / "replay.npz"), "FetchReach-v4")
    own = sum(r["episodes"] for r in read_csv(preloaded / "progress.csv")[-1:])
    assert mixed.buffer.size >= b.size + own > b.size
    np.testing.assert_array_equal(mixed.buffer.o[:b.size], b.o[:b.size])

    # Resumed with recording on, the replay node killed mid-run: its bag is cut.
    proc = processes.popen([RUN, REACH, "--run-dir", str(run_dir), "--resume", "--record",
                            "--set", "learner_node.n_epochs=4"],
                           stdout=open(tmp_path / "resume.out", "w"), stderr=-2)
    csv_path = run_dir / "progress.csv"
    wait_until(lambda: len(read_csv(csv_path)) >= 3, 300, interval=0.5, what="epoch 2")
    victim = pids_of(run_dir)["replay_node"]
    os.kill(victim, signal.SIGKILL)
    wait_until(lambda: pids_of(run_dir)["replay_node"] != victim, 60, what="a restart")
    assert proc.wait(timeout=600) == 0, (tmp_path / "resume.out").read_text()[-3000:]

    cut, after = run_dir / "bag_1", run_dir / "bag_2"
    # Cut, it says so, and what can be read; as a preload, the run script says what it takes.
    info = processes.run([*ROS2, "bag", "info", str(cut)], timeout=60)
    assert info.returncode == 0 and "Damaged:" in info.stdout, info.stdout + info.stderr
    assert f"`ros2 bag reindex {cut}`" in info.stdout
    start = processes.run(["python", "-m", "cdp_tools.run_params", REACH,
                           str(tmp_path / "from_cut"), "--set", f"all.preload={cut}"], timeout=120)
    assert start.returncode == 0, start.stderr
    assert f"[run] WARNING preload: {cut} is cut" in start.stderr
    assert "the run takes its" in start.stderr and "intact episodes" in start.stderr
    mended = processes.run([*ROS2, "bag", "reindex", str(cut)], timeout=60)
    assert mended.returncode == 0, mended.stderr
    held, _ = read_held(str(run_dir / "checkpoints" / "replay.npz"), "FetchReach-v4")
    first, cut_part, rest = decoded(run_dir / "bag"), decoded(cut), decoded(after)
    recorded = [(m.source, m.incarnation, m.sequence) for m in first + cut_part + rest]
    assert len(recorded) == len(set(recorded))  # nothing recorded twice
    # The cut bag keeps its complete chunks (all but at most the last 128 KB); the restarted
    # node recorded what the cut bag lacked and every episode it accepted after: the bags
    # hold the buffer, in its order.
    assert cut_part and rest and len(recorded) == held.buffer.size
    np.testing.assert_array_equal(np.stack([m.actions.reshape(50, 4) for m in
                                            first + cut_part + rest]), held.buffer.u[:len(recorded)])
