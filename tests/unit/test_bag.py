"""Bags of episodes: rosbag2 folders with MCAP storage that an independent reader (rosbags)
decodes; split by size; a killed writer's bag reindexed; a foreign file refused clearly."""
import os

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message

from cdp_bridge.bag import EPISODE_TYPE, EpisodeRecorder, free_bag_path, message_definition
from cdp_core import bag
from cdp_msgs.msg import Episode

T, OBS, GOAL, ACT = 50, 10, 3, 4
TOPIC = "/cdp_0123456789abcdef/episodes"


def episode(k: int, rng) -> Episode:
    return Episode(source="env_node_0", incarnation=7, sequence=k, policy_version=k // 2,
                   env_id="FetchReach-v4", horizon=T, obs_dim=OBS, goal_dim=GOAL,
                   action_dim=ACT,
                   observations=rng.normal(size=(T + 1) * OBS).astype(np.float32).tolist(),
                   achieved_goals=rng.normal(size=(T + 1) * GOAL).astype(np.float32).tolist(),
                   desired_goals=rng.normal(size=T * GOAL).astype(np.float32).tolist(),
                   actions=rng.uniform(-1, 1, T * ACT).astype(np.float32).tolist(),
                   is_success=(rng.random(T) < 0.3).tolist())


def record(path, n, split_bytes=256 << 20):
    rng = np.random.default_rng(0)
    sent = [episode(k, rng) for k in range(n)]
    writer = bag.BagWriter(str(path), split_bytes=split_bytes, chunk_bytes=16 << 10)
    writer.add_topic(TOPIC, EPISODE_TYPE, message_definition(EPISODE_TYPE))
    for msg in sent:
        writer.write(TOPIC, serialize_message(msg))
    return writer, sent


def test_an_independent_reader_decodes_every_episode_to_the_same_arrays(tmp_path):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore, get_types_from_msg

    writer, sent = record(tmp_path / "bag", 60, split_bytes=100_000)
    writer.close()
    info = bag.read_metadata(str(tmp_path / "bag"))
    assert info.message_count == 60 and len(info.files) > 1  # split by size
    assert info.topics[TOPIC].type == EPISODE_TYPE

    store = get_typestore(Stores.EMPTY)
    with Reader(tmp_path / "bag") as reader:
        (connection,) = reader.connections
        assert connection.msgtype == EPISODE_TYPE and connection.topic == TOPIC
        # The definition the bag embeds is enough to decode it.
        store.register(get_types_from_msg(connection.msgdef.data, EPISODE_TYPE))
        decoded = [store.deserialize_cdr(raw, connection.msgtype)
                   for _, _, raw in reader.messages()]
    assert [d.sequence for d in decoded] == list(range(60))
    for ours, theirs in zip(sent, decoded):
        for name in ("observations", "achieved_goals", "desired_goals", "actions"):
            np.testing.assert_array_equal(np.asarray(getattr(ours, name), np.float32),
                                          getattr(theirs, name))
        assert list(theirs.is_success) == list(ours.is_success)
        assert (theirs.source, theirs.incarnation, theirs.policy_version) == (
            ours.source, ours.incarnation, ours.policy_version)
    # Our own reader gives the same bytes in the same order.
    ours = [deserialize_message(data, Episode) for *_, data, _ in
            bag.read_messages(str(tmp_path / "bag"))]
    assert [m.sequence for m in ours] == list(range(60))


def test_a_killed_recording_is_reindexed_into_a_bag_that_opens(tmp_path):
    writer, _ = record(tmp_path / "bag", 40)
    writer.flush()  # episodes 0-39 written out
    rng = np.random.default_rng(5)
    for k in range(40, 45):  # in the chunk in progress when the kill -9 comes
        writer.write(TOPIC, serialize_message(episode(k, rng)))
    path = os.path.join(str(tmp_path / "bag"), writer.info.files[-1].path)
    with pytest.raises(bag.BagError, match=r"4\d messages before it are intact. "
                                           r"`ros2 bag reindex .*bag` rewrites"):
        list(bag.read_messages(str(tmp_path / "bag")))
    # Read as it is, the cut bag yields its intact prefix and says where it stops.
    damage = []
    prefix = [deserialize_message(data, Episode).sequence
              for *_, data, _ in bag.read_messages(str(tmp_path / "bag"), damage=damage)]
    # Everything up to the flush, and what later chunks were complete: a prefix, in order.
    assert 40 <= len(prefix) < 45 and prefix == list(range(len(prefix)))
    assert damage[0].read_in_bag == len(prefix)
    counts, cut = bag.readable_counts(str(tmp_path / "bag"))
    assert counts[TOPIC] == len(prefix) and cut is not None and cut.file == "bag_0.mcap"
    assert bag.read_metadata(str(tmp_path / "bag")).message_count == 40  # the last flush's
    info = bag.reindex(str(tmp_path / "bag"))
    assert bag.readable_counts(str(tmp_path / "bag")) == ({TOPIC: info.message_count}, None)
    kept = [deserialize_message(data, Episode).sequence
            for *_, data, _ in bag.read_messages(str(tmp_path / "bag"))]
    assert kept == prefix and info.message_count == len(prefix)
    assert os.path.getsize(path) > 0


def test_a_foreign_or_truncated_file_gets_a_clear_error(tmp_path):
    with pytest.raises(bag.BagError, match="is not a bag"):
        bag.read_metadata(str(tmp_path))
    (tmp_path / "metadata.yaml").write_text("just: text\n")
    with pytest.raises(bag.BagError, match="not rosbag2 metadata"):
        bag.read_metadata(str(tmp_path))
    writer, _ = record(tmp_path / "bag", 5)
    writer.close()
    with pytest.raises(bag.BagError, match="never appended"):
        bag.BagWriter(str(tmp_path / "bag"))
    assert free_bag_path(str(tmp_path / "bag")) == str(tmp_path / "bag") + "_1"
    mcap_file = tmp_path / "bag" / "bag_0.mcap"
    mcap_file.write_bytes(b"not an mcap file at all")
    with pytest.raises(bag.BagError, match="bag is cut: bag_0.mcap ends in the middle"):
        list(bag.read_messages(str(tmp_path / "bag")))


def test_the_recorder_of_the_replay_node_writes_cdr_of_its_messages(tmp_path):
    recorder = EpisodeRecorder(str(tmp_path / "bag"), 1 << 20, TOPIC)
    msg = episode(0, np.random.default_rng(1))
    recorder.write(msg)
    recorder.close()
    (topic, type_name, data, _), = bag.read_messages(recorder.path)
    assert (topic, type_name) == (TOPIC, EPISODE_TYPE)
    back = deserialize_message(data, Episode)  # (CDR padding bytes are not always zeroed)
    assert (back.sequence, back.source, list(back.actions)) == (msg.sequence, msg.source,
                                                                list(msg.actions))


def test_a_close_while_threads_still_write_leaves_a_bag_that_opens_and_drops_nothing_silently(
        tmp_path):
    # A node's stop closes its recording while executor threads may still be storing
    # episodes: the file must end as a bag does, and each write says whether it made it in.
    import threading

    rng = np.random.default_rng(2)
    msgs = [episode(k, rng) for k in range(8)]
    for attempt in range(5):
        recorder = EpisodeRecorder(str(tmp_path / f"bag{attempt}"), 1 << 20, TOPIC)
        written = [0, 0, 0, 0]
        started = threading.Barrier(5)

        def keep_writing(i):
            started.wait()
            for k in range(400):
                if recorder.write(msgs[k % len(msgs)]):
                    written[i] += 1
                elif k:
                    return  # closed: every later write is refused too

        threads = [threading.Thread(target=keep_writing, args=(i,)) for i in range(4)]
        for t in threads:
            t.start()
        started.wait()
        recorder.close()
        for t in threads:
            t.join()
        mcap = min(name for name in os.listdir(recorder.path) if name.endswith(".mcap"))
        with open(os.path.join(recorder.path, mcap), "rb") as f:
            assert f.read()[-8:] == bag.MCAP_MAGIC
        assert len(list(bag.read_messages(recorder.path))) == sum(written)
        assert not recorder.write(msgs[0])


def test_a_recording_starts_with_its_task_spec_and_exports_to_arrays_and_back(tmp_path):
    from cdp_bridge.bag import TASK_TYPE
    from cdp_core.rewards import GoalReward
    from cdp_core.spec import EpisodeSpec, TaskSpec
    from cdp_tools.bag import ConvertError, export_bag, import_arrays, main

    task = TaskSpec(EpisodeSpec("FetchReach-v4", T, OBS, GOAL, ACT, 1.0, 50.0, 5.0),
                    GoalReward("distance", 0.05))
    recorder = EpisodeRecorder(str(tmp_path / "bag"), 1 << 20, TOPIC, task, "/cdp_x/task_spec")
    rng = np.random.default_rng(2)
    sent = [episode(k, rng) for k in range(7)]
    for msg in sent:
        recorder.write(msg)
    recorder.close()
    assert [m[1] for m in bag.read_messages(recorder.path)] == [TASK_TYPE] + [EPISODE_TYPE] * 7

    assert export_bag(recorder.path, str(tmp_path / "out.npz")) == 7
    with np.load(tmp_path / "out.npz") as f:
        arrays = {k: f[k] for k in f.files}
    assert arrays["observations"].shape == (7, T + 1, OBS) and arrays["actions"].shape == (7, T, ACT)
    np.testing.assert_array_equal(arrays["desired_goals"][3].ravel(),
                                  np.asarray(sent[3].desired_goals, np.float32))
    assert list(arrays["sequence"]) == list(range(7)) and str(arrays["env_id"]) == "FetchReach-v4"
    import json
    assert TaskSpec.from_dict(json.loads(str(arrays["task_spec"]))) == task

    # Back into a bag: the same episodes, keys and task.
    assert import_arrays(str(tmp_path / "out.npz"), str(tmp_path / "again")) == (7, "")
    again = [deserialize_message(data, Episode) for _, type_name, data, _ in
             bag.read_messages(str(tmp_path / "again")) if type_name == EPISODE_TYPE]
    for ours, theirs in zip(sent, again):
        assert (ours.source, ours.incarnation, ours.sequence, ours.policy_version) == (
            theirs.source, theirs.incarnation, theirs.sequence, theirs.policy_version)
        for name in ("observations", "achieved_goals", "desired_goals", "actions", "is_success"):
            assert list(getattr(ours, name)) == list(getattr(theirs, name)), name

    # Arrays from elsewhere: only the five arrays and a task name are needed.
    np.savez(tmp_path / "plain.npz", **{k: arrays[k] for k in
                                        ("observations", "achieved_goals", "desired_goals",
                                         "actions", "is_success")})
    with pytest.raises(ConvertError, match="names no env_id"):
        import_arrays(str(tmp_path / "plain.npz"), str(tmp_path / "b1"))
    assert import_arrays(str(tmp_path / "plain.npz"), str(tmp_path / "b2"),
                         "FetchReach-v4") == (7, "")
    b2 = list(bag.read_messages(str(tmp_path / "b2")))
    assert b2[0][1] == TASK_TYPE  # the registered task's TaskSpec, which admitted them
    keys = [(m.source, m.sequence) for m in (deserialize_message(d, Episode) for *_, d, _ in
                                             b2[1:])]
    assert keys == [("import", k) for k in range(7)]
    bad = dict(arrays, actions=arrays["actions"][:, :-1])
    np.savez(tmp_path / "bad.npz", **bad)
    with pytest.raises(ConvertError, match="must start"):
        import_arrays(str(tmp_path / "bad.npz"), str(tmp_path / "b3"))
    # The door a preload would close is closed here too: absurd values, repeated keys.
    absurd = dict(arrays, sequence=np.array([0, 1, 2, 3, 4, 5, 5], np.uint64))
    absurd["observations"] = arrays["observations"].copy()
    absurd["observations"][2, 3, 0] = 1e30
    np.savez(tmp_path / "absurd.npz", **absurd)
    written, refused = import_arrays(str(tmp_path / "absurd.npz"), str(tmp_path / "b5"))
    assert written == 5
    assert refused.startswith("refused 2 of 7 episodes (") and "duplicate" in refused
    assert "episode 2: observations" in refused and "1e+30" in refused
    assert main(["import", str(tmp_path / "absurd.npz"), str(tmp_path / "b6")]) == 1
    (tmp_path / "junk.npz").write_bytes(b"junk")
    assert main(["import", str(tmp_path / "junk.npz"), str(tmp_path / "b4")]) == 1
    assert main(["export", str(tmp_path), str(tmp_path / "x.npz")]) == 1  # not a bag


def test_a_definition_carries_its_nested_types(tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore, get_types_from_msg

    kind = "diagnostic_msgs/msg/DiagnosticArray"
    text = message_definition(kind)
    for nested in ("MSG: std_msgs/Header", "MSG: builtin_interfaces/Time",
                   "MSG: diagnostic_msgs/DiagnosticStatus", "MSG: diagnostic_msgs/KeyValue"):
        assert text.count(nested) == 1, nested
    assert "MSG:" not in message_definition(EPISODE_TYPE)
    writer = bag.BagWriter(str(tmp_path / "diag"))
    writer.add_topic("/diagnostics", kind, text)
    status = DiagnosticStatus(name="n", values=[KeyValue(key="k", value="v")])
    writer.write("/diagnostics", serialize_message(DiagnosticArray(status=[status])))
    writer.close()
    store = get_typestore(Stores.EMPTY)  # knows no ROS type: all from the bag
    with Reader(tmp_path / "diag") as reader:
        (connection,) = reader.connections
        store.register(get_types_from_msg(connection.msgdef.data, kind))
        ((_, _, raw),) = reader.messages()
        back = store.deserialize_cdr(raw, kind)
    assert back.status[0].values[0].value == "v"


def test_a_bag_cut_or_damaged_anywhere_gives_a_bag_error_or_a_prefix(tmp_path):
    writer, sent = record(tmp_path / "bag", 12)
    writer.close()
    whole = (tmp_path / "bag" / "bag_0.mcap").read_bytes()
    meta = (tmp_path / "bag" / "metadata.yaml").read_text()
    for k, at in enumerate(range(0, len(whole), max(1, len(whole) // 60))):
        for damaged in (whole[:at], whole[:at] + bytes([whole[at] ^ 0x5A]) + whole[at + 1:]):
            folder = tmp_path / f"cut{k}_{len(damaged)}"
            folder.mkdir()
            (folder / "metadata.yaml").write_text(meta)
            (folder / "bag_0.mcap").write_bytes(damaged)
            try:
                got = [deserialize_message(d, Episode).sequence
                       for *_, d, _ in bag.read_messages(str(folder))]
                assert got == list(range(len(got)))
            except bag.BagError:
                pass
            try:  # reindex keeps a prefix of what it can read, or says why it cannot
                info = bag.reindex(str(folder))
                assert info.message_count <= len(sent)
            except bag.BagError:
                pass
