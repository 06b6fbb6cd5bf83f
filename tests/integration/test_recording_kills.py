"""No episode outside the recording: a recorded run whose replay node is killed (kill -9) at
several moments (before its first snapshot, as soon as a snapshot appears, mid-epoch later)
ends with bags that hold every episode the buffer holds, exactly once, in the buffer's
order, bit for bit, decoded by an independent reader (rosbags) after `ros2 bag reindex`
mends the cut bags; and the node's counters add up across its restarts."""
import json
import os
import signal

import numpy as np
import pytest

from cdp_core.replay import read_held
from cdp_core.training import read_csv
from conftest import wait_until
from test_recording import ROS2, decoded
from test_stack import REACH, RUN, pids_of

pytestmark = pytest.mark.integration
T, OBS, GOAL, ACT = 50, 10, 3, 4


def logged_episodes(run_dir) -> int:
    """Episodes in the replay node's episode log now (whole records of every segment)."""
    record = 8 + 4 * ((T + 1) * (OBS + GOAL) + T * (GOAL + ACT)) + T
    folder = run_dir / "checkpoints"
    if not folder.exists():
        return 0
    return sum(os.path.getsize(folder / n) // record for n in os.listdir(folder)
               if n.startswith("replay.npz.episodes.") and n.rsplit(".", 1)[1].isdigit())


def kill_replay_node(run_dir):
    victim = pids_of(run_dir)["replay_node"]
    os.kill(victim, signal.SIGKILL)
    wait_until(lambda: pids_of(run_dir)["replay_node"] != victim, 60, what="a restart")
    return victim


@pytest.mark.timeout(900)
def test_bags_hold_every_held_episode_exactly_once_after_kills_at_several_moments(
        processes, tmp_path):
    run_dir = tmp_path / "rec"
    out = open(tmp_path / "run.out", "w")
    proc = processes.popen([RUN, REACH, "--run-dir", str(run_dir), "--record",
                            "--set", "learner_node.n_epochs=5"], stdout=out, stderr=-2)
    # 1. Before any snapshot: everything it held is in its log, some not yet in the bag.
    wait_until(lambda: logged_episodes(run_dir) >= 7, 300, interval=0.05, what="7 episodes")
    kill_replay_node(run_dir)
    # 2. As soon as its first snapshot is in place (the bag written out around it).
    snapshot = run_dir / "checkpoints" / "replay.npz"
    wait_until(snapshot.exists, 300, interval=0.01, what="the first snapshot")
    kill_replay_node(run_dir)
    # 3. Mid-epoch, later.
    wait_until(lambda: len(read_csv(run_dir / "progress.csv")) >= 3, 400, interval=0.2,
               what="epoch 2")
    wait_until(lambda: logged_episodes(run_dir) >= 5, 120, interval=0.05, what="5 logged")
    kill_replay_node(run_dir)
    assert proc.wait(timeout=600) == 0, (tmp_path / "run.out").read_text()[-3000:]
    # The last replay node closed its bag itself: a node killed at the stop cuts it.
    assert "did not stop within" not in (tmp_path / "run.out").read_text()

    bags = sorted((p for p in run_dir.iterdir() if p.name == "bag" or p.name.startswith("bag_")),
                  key=lambda p: (len(p.name), p.name))
    assert len(bags) == 4, bags  # the first recording and one per restart
    for bag in bags[:-1]:  # the killed ones: mended by the command the hints name
        mended = processes.run([*ROS2, "bag", "reindex", str(bag)], timeout=60)
        assert mended.returncode == 0, mended.stderr
    recorded = [m for bag in bags for m in decoded(bag)]
    keys = [(m.source, int(m.incarnation), int(m.sequence)) for m in recorded]
    assert len(keys) == len(set(keys)), "an episode recorded twice"

    held, admission = read_held(str(run_dir / "checkpoints" / "replay.npz"), "FetchReach-v4")
    b = held.buffer
    assert len(recorded) == b.size > 0  # no eviction at this size: held = ever stored
    for slot, msg in enumerate(recorded):  # the recordings, in order, are the buffer's slots
        np.testing.assert_array_equal(msg.observations.reshape(T + 1, OBS), b.o[slot])
        np.testing.assert_array_equal(msg.achieved_goals.reshape(T + 1, GOAL), b.ag[slot])
        np.testing.assert_array_equal(msg.desired_goals.reshape(T, GOAL), b.g[slot])
        np.testing.assert_array_equal(msg.actions.reshape(T, ACT), b.u[slot])
    held_keys = set()
    for source, incarnation, prefix, above in admission.state():
        held_keys |= {(source, incarnation, s) for s in [*range(prefix), *above]}
    assert set(keys) == held_keys

    log = (run_dir / "logs" / "replay_node.log").read_text()
    assert log.count("held episodes they lacked recorded into") == 3
    # The counters add up over the restarts: at the last snapshot, every episode stored in
    # the run was counted accepted once (a restarted node counting from 0 had 'accepted'
    # below 'stored').
    with np.load(run_dir / "checkpoints" / "replay.npz") as f:
        meta = json.loads(str(f["meta"]))
    counters = meta["extra"]["counters"]
    assert counters["accepted"] == meta["stored_total"] > 0, counters
    assert counters["rejected"] >= 1  # the env node's resends after each restart: duplicates
