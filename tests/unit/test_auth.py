"""cdp_core.auth and cdp_bridge.auth: a run's key, id and namespace, and the tags that bind
every message between its nodes to it."""
import array
import os
import stat

import numpy as np
import pytest

from cdp_core.auth import (KEY_FILE, RunAuth, RunKeyError, encode_field, ensure_run_key,
                           load_run_key, namespace_of, new_run_key, run_id_of, write_run_key)

FIELDS = [("source", "string", "env_node_0"), ("sequence", "uint64", 7),
          ("observations", "sequence<float>", array.array("f", [0.5, -1.25, 3.0])),
          ("is_success", "sequence<boolean>", [False, True]), ("rate", "double", 0.25)]


def test_a_run_key_is_made_once_owner_only_and_read_back(tmp_path):
    key = ensure_run_key(str(tmp_path))
    path = tmp_path / KEY_FILE
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert ensure_run_key(str(tmp_path)) == key  # a resumed run keeps its identity
    with pytest.raises(FileExistsError):
        write_run_key(str(path), new_run_key())
    assert len(key) == 32
    other = tmp_path / "other"
    other.mkdir()
    assert ensure_run_key(str(other)) != key  # another run folder, another run


def test_a_key_readable_by_others_or_malformed_is_refused(tmp_path):
    path = tmp_path / KEY_FILE
    write_run_key(str(path), new_run_key())
    os.chmod(path, 0o644)
    with pytest.raises(RunKeyError, match="readable by others"):
        load_run_key(str(path))
    os.chmod(path, 0o600)
    path.write_text("abcd\n")
    with pytest.raises(RunKeyError, match="not 32 bytes"):
        load_run_key(str(path))
    with pytest.raises(RunKeyError, match="cannot read"):
        load_run_key(str(tmp_path / "none"))


def test_run_ids_and_namespaces_differ_between_runs_and_follow_the_key():
    a, b = new_run_key(), new_run_key()
    assert run_id_of(a) == run_id_of(a) != run_id_of(b)
    assert namespace_of(a) == f"/cdp_{run_id_of(a)}" and len(run_id_of(a)) == 16
    assert a.hex()[:16] not in run_id_of(a)  # the id is a hash, not a piece of the key


def test_a_tag_verifies_only_unchanged_fields_from_the_same_run():
    auth = RunAuth(new_run_key())
    tag = auth.tag("Episode", FIELDS)
    assert auth.problem("Episode", auth.run_id, tag, FIELDS) == ""
    for i, (name, ros_type, value) in enumerate(FIELDS):
        changed = list(FIELDS)
        if isinstance(value, str):
            new = value + "x"
        elif isinstance(value, (array.array, list)):
            new = list(value)
            new[0] = not new[0] if isinstance(new[0], bool) else new[0] + 1.0
        else:
            new = value + 1
        changed[i] = (name, ros_type, new)
        assert "forged or altered" in auth.problem("Episode", auth.run_id, tag, changed), name
    assert "forged" in auth.problem("PolicyParams", auth.run_id, tag, FIELDS)  # another kind
    assert "forged" in auth.problem("Episode", auth.run_id, tag, FIELDS, context=b"request")
    other = RunAuth(new_run_key())
    assert "another run" in other.problem("Episode", auth.run_id, tag, FIELDS)
    forged = RunAuth(new_run_key()).tag("Episode", FIELDS)  # a forger claiming this run's id
    assert "forged" in auth.problem("Episode", auth.run_id, forged, FIELDS)
    assert "no run id" in auth.problem("Episode", "", b"", FIELDS)
    assert "8-byte tag" in auth.problem("Episode", auth.run_id, tag[:8], FIELDS)


def test_fields_are_hashed_as_the_wire_carries_them():
    # a float32 field: a double the sender set and the float32 the receiver reads agree
    assert encode_field("float", 0.1) == encode_field("float", float(np.float32(0.1)))
    assert encode_field("sequence<float>", [0.5, 2.0]) == encode_field(
        "sequence<float>", array.array("f", [0.5, 2.0]))
    assert encode_field("sequence<float>", np.array([0.5, 2.0])) == encode_field(
        "sequence<float>", array.array("f", [0.5, 2.0]))
    # lengths are part of the encoding: moving bytes between fields changes the tag
    assert encode_field("string", "ab") != encode_field("string", "a")
    # a list of strings: each with its length, so the split between them is part of it
    assert encode_field("sequence<string>", ["ab", "c"]) != encode_field(
        "sequence<string>", ["a", "bc"])
    assert encode_field("sequence<string>", ["ab"]) != encode_field("sequence<string>",
                                                                    ["ab", ""])
    assert encode_field("sequence<string>", []) == (0).to_bytes(8, "little")
    assert encode_field("sequence<string>", ["é"]) == (
        (10).to_bytes(8, "little") + (2).to_bytes(8, "little") + "é".encode())
    with pytest.raises(TypeError):
        encode_field("sequence<some_msgs/Thing>", [])


def test_message_auth_signs_and_checks_ros_messages():
    from cdp_msgs.msg import Episode, PolicyParams
    from cdp_msgs.srv import SampleBatch
    from rclpy.serialization import deserialize_message, serialize_message

    from cdp_bridge.auth import MessageAuth, tag_of

    auth = MessageAuth(new_run_key())
    msg = auth.sign(Episode(source="env_node_0", sequence=3, is_success=[True, False],
                            observations=array.array("f", [1.5, 2.0])))
    wire = deserialize_message(serialize_message(msg), Episode)
    assert auth.problem(wire) == ""
    wire.observations[1] = 2.5
    assert "forged or altered" in auth.problem(wire)
    assert "another run" in MessageAuth(new_run_key()).problem(msg)
    assert "no run id" in auth.problem(Episode(source="intruder"))
    policy = auth.sign(PolicyParams(clip_obs=0.1))  # float32 field set from a double
    assert auth.problem(deserialize_message(serialize_message(policy), PolicyParams)) == ""
    # an answer is bound to its request
    request = auth.sign(SampleBatch.Request(batch_size=8))
    answer = auth.sign(SampleBatch.Response(success=True, batch_size=8), tag_of(request))
    assert auth.problem(answer, tag_of(request)) == ""
    again = auth.sign(SampleBatch.Request(batch_size=8))  # the same request, a new nonce
    assert again.nonce != request.nonce and tag_of(again) != tag_of(request)
    assert "forged" in auth.problem(answer, tag_of(again))  # an old answer is not the new one's
    # without a key nothing is signed or checked
    none = MessageAuth(None)
    assert none.problem(Episode()) == "" and none.sign(Episode()).run_id == ""
