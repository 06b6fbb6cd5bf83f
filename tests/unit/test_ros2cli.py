"""Tests of cdp_tools.ros2cli, the project's own `ros2` command.

The conversions (message -> YAML, YAML -> message, parameter values) are tested in-process.
The end-to-end tests start one small node (a publisher, a service and a few parameters) as a
subprocess on a ROS domain of their own and run `python -m cdp_tools.ros2cli ...` against it.

Run after `source scripts/env.sh` (the ROS environment and the install space must be set).
"""

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import yaml
from geometry_msgs.msg import PoseWithCovariance
from rcl_interfaces.msg import ParameterType
from rcl_interfaces.srv import SetParameters
from std_msgs.msg import Float32MultiArray, Header, Int8, String

from conftest import claim_domain, stop_group
from cdp_tools import ros2cli
from cdp_tools.ros2cli import (
    CliError,
    FieldError,
    message_from_yaml,
    message_to_yaml,
    parameters_to_dump_dict,
    parse_parameter_value,
    format_parameter_value,
    resolve_field_path,
    to_yaml,
)

REPO = Path(__file__).resolve().parents[2]
TOOLS_SRC = REPO / "src" / "cdp_tools"


# ---------------------------------------------------------------------------------------
# Message -> YAML
# ---------------------------------------------------------------------------------------


def _multiarray():
    msg = Float32MultiArray()
    msg.layout.dim = [ros2cli.import_interface("std_msgs/msg/MultiArrayDimension")(
        label="rows", size=2, stride=4)]
    msg.layout.data_offset = 1
    msg.data = [0.5, 1.0, -2.25, 3.0]
    return msg


def test_message_to_yaml_nested_fields_and_arrays():
    text = message_to_yaml(_multiarray())
    assert text == textwrap.dedent("""\
        layout:
          dim:
          - label: rows
            size: 2
            stride: 4
          data_offset: 1
        data:
        - 0.5
        - 1.0
        - -2.25
        - 3.0
        """)
    # The output is YAML that reads back to the same values.
    assert yaml.safe_load(text)["data"] == [0.5, 1.0, -2.25, 3.0]


def test_message_to_yaml_scalars_quoted_like_ros2cli():
    assert message_to_yaml(String(data="hello")) == "data: hello\n"
    assert message_to_yaml(String(data="")) == "data: ''\n"
    assert message_to_yaml(String(data="true")) == "data: 'true'\n"
    header = Header(frame_id="map")
    header.stamp.sec = 7
    assert message_to_yaml(header) == "stamp:\n  sec: 7\n  nanosec: 0\nframe_id: map\n"


def test_long_arrays_printed_in_full():
    msg = Float32MultiArray(data=[float(i) for i in range(500)])
    assert yaml.safe_load(message_to_yaml(msg))["data"] == [float(i) for i in range(500)]


def test_no_arr_formatting():
    text = message_to_yaml(_multiarray(), no_arr=True)
    assert "data: '<sequence type: float, length: 4>'" in text
    assert "  dim: '<sequence type: std_msgs/MultiArrayDimension, length: 1>'" in text
    fixed = message_to_yaml(PoseWithCovariance(), no_arr=True)
    assert "covariance: '<array type: double[36]>'" in fixed
    assert "    w: 1.0" in fixed  # nested messages are still printed


def test_truncate_length():
    text = message_to_yaml(Float32MultiArray(data=[1.0, 2.0, 3.0]), truncate_length=2)
    assert yaml.safe_load(text)["data"] == [1.0, 2.0, "..."]


def test_field_paths():
    assert resolve_field_path(Float32MultiArray, "layout.data_offset") == "uint32"
    with pytest.raises(CliError, match="has no field 'nope'"):
        resolve_field_path(Float32MultiArray, "layout.nope")
    with pytest.raises(CliError, match="has no fields"):
        resolve_field_path(Header, "frame_id.x")


# ---------------------------------------------------------------------------------------
# YAML -> message / request
# ---------------------------------------------------------------------------------------


def test_yaml_to_request_nested_fields_and_arrays():
    request = message_from_yaml(SetParameters.Request, """
        parameters:
          - name: gain
            value: {type: 2, integer_value: 7}
          - name: weights
            value: {type: 8, double_array_value: [1, 2.5]}
    """)
    assert [p.name for p in request.parameters] == ["gain", "weights"]
    assert request.parameters[0].value.integer_value == 7
    assert list(request.parameters[1].value.double_array_value) == [1.0, 2.5]

    msg = message_from_yaml(Float32MultiArray,
                            "{layout: {dim: [{label: a, size: 3}]}, data: [1, 2, 1e-3]}")
    assert msg.layout.dim[0].label == "a" and msg.layout.dim[0].size == 3
    assert list(msg.data) == pytest.approx([1.0, 2.0, 0.001])
    assert message_from_yaml(String, "").data == ""  # nothing given: defaults


@pytest.mark.parametrize("text, pattern", [
    ("{nope: 1}", "has no field 'nope'"),
    ("{layout: {dim: [{lable: a}]}}", "has no field 'layout.dim\\[0\\].lable'"),
    ("{data: [1, x]}", "data\\[1\\]' expects a number"),
    ("{data: 3}", "expects a list"),
    ("{layout: 3}", "needs a mapping"),
])
def test_yaml_to_message_bad_fields(text, pattern):
    with pytest.raises(FieldError, match=pattern):
        message_from_yaml(Float32MultiArray, text)


def test_yaml_to_message_checks_types_and_sizes():
    with pytest.raises(FieldError, match=r"\[-128, 127\]"):
        message_from_yaml(Int8, "{data: 300}")
    with pytest.raises(FieldError, match="exactly 36 values"):
        message_from_yaml(PoseWithCovariance, "{covariance: [1, 2]}")
    with pytest.raises(FieldError, match="expects a boolean"):
        message_from_yaml(SetParameters.Request,
                          "{parameters: [{value: {bool_value: maybe}}]}")
    with pytest.raises(CliError, match="dictionary in YAML"):
        message_from_yaml(String, "{data: [1")
    with pytest.raises(CliError, match="dictionary in YAML"):
        message_from_yaml(String, "just text")


# ---------------------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------------------


def test_parameter_values():
    assert parse_parameter_value("5").type == ParameterType.PARAMETER_INTEGER
    assert parse_parameter_value("5", ParameterType.PARAMETER_DOUBLE).double_value == 5.0
    assert parse_parameter_value("true").bool_value is True
    assert parse_parameter_value("hello: [").string_value == "hello: ["  # not YAML: a string
    assert list(parse_parameter_value("[1, 2.5]").double_array_value) == [1.0, 2.5]
    assert format_parameter_value(parse_parameter_value("0.5")) == "Double value is: 0.5"
    assert format_parameter_value(parse_parameter_value("[1, 2]")) == \
        "Integer values are: [1, 2]"
    assert format_parameter_value(parse_parameter_value("abc")) == "String value is: abc"
    assert format_parameter_value(parse_parameter_value("false")) == "Boolean value is: False"
    with pytest.raises(CliError):
        parse_parameter_value("[1, a]")


def test_param_dump_nests_dotted_names():
    text = to_yaml(parameters_to_dump_dict("/n", {"b.x": 1, "a": [1.0], "use_sim_time": False}))
    assert text == textwrap.dedent("""\
        /n:
          ros__parameters:
            a:
            - 1.0
            b:
              x: 1
            use_sim_time: false
        """)


# ---------------------------------------------------------------------------------------
# End to end
# ---------------------------------------------------------------------------------------

DEMO_NODE = textwrap.dedent("""\
    import sys
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from std_msgs.msg import Float32MultiArray, String
    from std_srvs.srv import SetBool

    rclpy.init()
    node = rclpy.create_node("cli_demo")
    chatter = node.create_publisher(String, "/cli_test/chatter", 10)
    arrays = node.create_publisher(Float32MultiArray, "/cli_test/arrays", 10)
    node.declare_parameter("gain", 5)
    node.declare_parameter("rate", 0.5)
    node.declare_parameter("label", "demo")
    node.declare_parameter("sub.flag", True)

    def publish():
        chatter.publish(String(data="hello"))
        arrays.publish(Float32MultiArray(data=[1.0, 2.0, 3.0]))

    def toggle(request, response):
        response.success = request.data
        response.message = "toggled" if request.data else "off"
        return response

    node.create_timer(0.05, publish)
    node.create_service(SetBool, "/cli_test/toggle", toggle)
    print("ready", flush=True)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        rclpy.try_shutdown()
""")

# Announce every 0.5 s instead of Fast DDS's 3 s: a participant started later (each command)
# is otherwise often discovered only at the demo node's next periodic announcement.
FAST_DISCOVERY_PROFILE = textwrap.dedent("""\
    <?xml version="1.0" encoding="UTF-8"?>
    <profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
      <participant profile_name="cli_test" is_default_profile="true">
        <rtps><builtin><discovery_config>
          <initialAnnouncements><count>10</count>
            <period><sec>0</sec><nanosec>50000000</nanosec></period></initialAnnouncements>
          <leaseAnnouncement><sec>0</sec><nanosec>500000000</nanosec></leaseAnnouncement>
        </discovery_config></builtin></rtps>
      </participant>
    </profiles>
""")


@pytest.fixture(scope="module")
def ros_env(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ros2cli")
    profile = tmp / "fastdds.xml"
    profile.write_text(FAST_DISCOVERY_PROFILE)
    env = dict(os.environ)
    env.update(
        ROS_DOMAIN_ID=str(claim_domain()),
        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
        FASTRTPS_DEFAULT_PROFILES_FILE=str(profile),
        ROS_LOG_DIR=str(tmp / "log"),
        PYTHONPATH=os.pathsep.join(filter(None, [str(TOOLS_SRC), env.get("PYTHONPATH")])),
        PYTHONUNBUFFERED="1",
    )
    return env


@pytest.fixture(scope="module")
def demo_node(ros_env, tmp_path_factory):
    script = tmp_path_factory.mktemp("demo") / "demo_node.py"
    script.write_text(DEMO_NODE)
    log = script.with_suffix(".log")
    with open(log, "w") as stderr:
        proc = subprocess.Popen([sys.executable, str(script)], env=ros_env,
                                stdout=subprocess.PIPE, stderr=stderr, text=True,
                                start_new_session=True)
    try:
        line = proc.stdout.readline()  # blocks until the node is up (or died)
        if line.strip() != "ready":
            pytest.fail(f"demo node did not start: {log.read_text()}")
        yield proc
    finally:
        stop_group(proc, timeout=5)


def ros2(env, *args, timeout=20):
    """Run the command; return (exit status, stdout, stderr)."""
    result = subprocess.run([sys.executable, "-m", "cdp_tools.ros2cli", *args], env=env,
                            capture_output=True, text=True, timeout=timeout)
    return result.returncode, result.stdout, result.stderr


def ros2_until(env, done, *args, timeout=30):
    """Run a discovery verb (list, info) again until done(stdout) holds: what a command
    that listens a fixed while sees depends on discovery timing, the test must not."""
    deadline = time.monotonic() + timeout
    while True:
        rc, out, err = ros2(env, *args)
        if (rc == 0 and done(out)) or time.monotonic() > deadline:
            return rc, out, err


def test_topic_echo_once_infers_type(ros_env, demo_node):
    rc, out, err = ros2(ros_env, "topic", "echo", "/cli_test/chatter", "--once")
    assert rc == 0, err
    assert out == "data: hello\n---\n"


def test_topic_echo_no_arr_and_field(ros_env, demo_node):
    rc, out, err = ros2(ros_env, "topic", "echo", "/cli_test/arrays",
                        "std_msgs/msg/Float32MultiArray", "--once", "--no-arr")
    assert rc == 0, err
    assert "data: '<sequence type: float, length: 3>'" in out and out.endswith("---\n")
    rc, out, err = ros2(ros_env, "topic", "echo", "cli_test/arrays", "--once", "--field", "data")
    assert rc == 0, err
    assert out == "- 1.0\n- 2.0\n- 3.0\n---\n"


def test_topic_echo_errors(ros_env, demo_node):
    rc, out, err = ros2(ros_env, "topic", "echo", "/cli_test/chatter", "--field", "nope")
    assert rc == 1 and "no field 'nope'" in err and out == ""
    rc, out, err = ros2(ros_env, "topic", "echo", "/cli_test/absent", "--timeout", "0.5")
    assert rc == 1 and "Could not determine the type" in err


def test_topic_list_and_info(ros_env, demo_node):
    line = "/cli_test/chatter [std_msgs/msg/String]"
    rc, out, err = ros2_until(ros_env, lambda o: line in o.splitlines(), "topic", "list", "-t")
    assert rc == 0, err
    assert line in out.splitlines()
    expected = ["Type: std_msgs/msg/String", "Publisher count: 1", "Subscription count: 0"]
    rc, out, err = ros2_until(ros_env, lambda o: o.splitlines() == expected,
                              "topic", "info", "/cli_test/chatter")
    assert rc == 0, err
    assert out.splitlines() == expected


def test_topic_hz_and_ctrl_c(ros_env, demo_node):
    proc = subprocess.Popen([sys.executable, "-m", "cdp_tools.ros2cli", "topic", "hz",
                             "/cli_test/chatter"], env=ros_env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 15
        line = ""
        while time.monotonic() < deadline and not line.startswith("average rate:"):
            line = proc.stdout.readline()
            if not line:
                break
        assert line.startswith("average rate:"), proc.stderr.read() if proc.poll() else line
        rate = float(line.split(":")[1])
        assert 5 < rate < 40  # published at 20 Hz on a busy machine
        assert proc.stdout.readline().startswith("\tmin: ")
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=5) == 0
        assert "Traceback" not in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_service_call(ros_env, demo_node):
    rc, out, err = ros2(ros_env, "service", "call", "/cli_test/toggle", "std_srvs/srv/SetBool",
                        "{data: true}")
    assert rc == 0, err
    assert "requester: making request: std_srvs.srv.SetBool_Request(data=True)\n" in out
    assert "response:\nstd_srvs.srv.SetBool_Response(success=True, message='toggled')\n" in out


def test_service_call_errors(ros_env, demo_node):
    rc, _, err = ros2(ros_env, "service", "call", "/cli_test/toggle", "std_srvs/srv/SetBool",
                      "{dta: true}")
    assert rc == 1 and "no field 'dta'" in err
    rc, _, err = ros2(ros_env, "service", "call", "/cli_test/toggle", "std_srvs/srv/Nope")
    assert rc == 1 and "invalid" in err
    rc, _, err = ros2(ros_env, "service", "call", "/cli_test/absent", "std_srvs/srv/SetBool",
                      "{data: true}", "--timeout", "1")
    assert rc == 1 and "not available" in err


def test_service_list(ros_env, demo_node):
    line = "/cli_test/toggle [std_srvs/srv/SetBool]"
    rc, out, err = ros2_until(ros_env, lambda o: line in o.splitlines(), "service", "list", "-t")
    assert rc == 0, err
    assert line in out.splitlines()


def test_param_get_set_dump(ros_env, demo_node):
    rc, out, err = ros2(ros_env, "param", "get", "/cli_demo", "gain")
    assert (rc, out) == (0, "Integer value is: 5\n"), err
    rc, out, err = ros2(ros_env, "param", "get", "cli_demo", "label")
    assert (rc, out) == (0, "String value is: demo\n"), err
    rc, out, err = ros2(ros_env, "param", "set", "cli_demo", "rate", "2")  # int for a double
    assert (rc, out) == (0, "Set parameter successful\n"), err
    rc, out, err = ros2(ros_env, "param", "get", "cli_demo", "rate")
    assert (rc, out) == (0, "Double value is: 2.0\n"), err
    rc, out, err = ros2(ros_env, "param", "set", "cli_demo", "gain", "abc")
    assert rc == 1 and "Set parameter failed" in err
    rc, out, err = ros2(ros_env, "param", "get", "cli_demo", "nope")
    assert rc == 1 and "Parameter not set" in err

    rc, out, err = ros2(ros_env, "param", "dump", "/cli_demo")
    assert rc == 0, err
    params = yaml.safe_load(out)["/cli_demo"]["ros__parameters"]
    assert params["gain"] == 5 and params["label"] == "demo"
    assert params["sub"] == {"flag": True}
    assert out.startswith("/cli_demo:\n  ros__parameters:\n")

    names = {"  gain", "  rate", "  label", "  sub.flag"}
    rc, out, err = ros2_until(ros_env, lambda o: names <= set(o.splitlines()),
                              "param", "list", "cli_demo")
    assert rc == 0, err
    assert names <= set(out.splitlines())


def test_param_unknown_node(ros_env, demo_node):
    rc, _, err = ros2(ros_env, "param", "get", "/no_such_node", "x", "--timeout", "0.5")
    assert rc == 1 and "Node not found" in err


def test_node_list(ros_env, demo_node):
    rc, out, err = ros2_until(ros_env, lambda o: "/cli_demo" in o.splitlines(), "node", "list")
    assert rc == 0, err
    names = out.splitlines()
    assert "/cli_demo" in names
    assert not any(n.startswith("/_ros2cli") for n in names)  # our own node is hidden


@pytest.fixture
def fake_prefix(tmp_path, ros_env):
    prefix = tmp_path / "prefix"
    (prefix / "share" / "ament_index" / "resource_index" / "packages").mkdir(parents=True)
    (prefix / "share" / "ament_index" / "resource_index" / "packages" / "fake_pkg").touch()
    lib = prefix / "lib" / "fake_pkg"
    lib.mkdir(parents=True)
    script = lib / "hello"
    script.write_text(f"#!{sys.executable}\nimport json, sys\nprint(json.dumps(sys.argv[1:]))\n")
    script.chmod(0o755)
    other = lib / "other_tool"
    other.write_text("#!/bin/sh\necho other\n")
    other.chmod(0o755)
    env = dict(ros_env)
    env["AMENT_PREFIX_PATH"] = os.pathsep.join(
        filter(None, [env.get("AMENT_PREFIX_PATH"), str(prefix)]))
    return env


def test_run(fake_prefix):
    args = ["--ros-args", "--params-file", "f.yaml", "-p", "x:=1"]
    rc, out, err = ros2(fake_prefix, "run", "fake_pkg", "hello", *args)
    assert rc == 0, err
    assert json.loads(out) == args
    rc, out, err = ros2(fake_prefix, "run", "fake_pkg", "nope")
    assert rc == 1 and "hello, other_tool" in err
    rc, out, err = ros2(fake_prefix, "run", "no_such_pkg", "hello")
    assert rc == 1 and "Package 'no_such_pkg' not found" in err


@pytest.mark.slow
def test_bag_record_play_and_info(ros_env, demo_node, tmp_path):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore, get_types_from_msg

    out = tmp_path / "bag"
    rc, _, err = ros2(ros_env, "bag", "record", "/cli_test/chatter", "/cli_test/arrays",
                      "-o", str(out), "-d", "3")
    assert rc == 0, err
    rc, info, err = ros2(ros_env, "bag", "info", str(out))
    assert rc == 0, err
    counts = dict(re.findall(r"Topic: (\S+) \| Type: \S+ \| Count: (\d+)", info))
    assert set(counts) == {"/cli_test/chatter", "/cli_test/arrays"}, info
    chatter = int(counts["/cli_test/chatter"])
    assert chatter > 5, info  # 20 Hz for up to 3 s, less discovery
    store = get_typestore(Stores.EMPTY)  # an independent reader, with the bag's definitions
    with Reader(out) as reader:
        (arrays,) = [c for c in reader.connections if c.topic == "/cli_test/arrays"]
        store.register(get_types_from_msg(arrays.msgdef.data, arrays.msgtype))
        raw = next(r for _, _, r in reader.messages(connections=[arrays]))
        assert list(store.deserialize_cdr(raw, arrays.msgtype).data) == [1.0, 2.0, 3.0]

    # Played under another name, none lost: an echo sees every recorded message.
    echo = subprocess.Popen([sys.executable, "-m", "cdp_tools.ros2cli", "topic", "echo",
                             "/cli_test/replayed", "std_msgs/msg/String", "--qos-depth",
                             "1000"], env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        rc, _, err = ros2(ros_env, "bag", "play", str(out), "--topics", "/cli_test/chatter",
                          "--remap", "/cli_test/chatter:=/cli_test/replayed", "--no-loss",
                          "--wait-for-subscriptions", "1", timeout=90)
        assert rc == 0 and f"[play] {chatter} messages" in err, err
    finally:
        echo.send_signal(signal.SIGINT)
        printed, _ = echo.communicate(timeout=10)
    assert printed.count("data: hello") == chatter

    # Ctrl-C ends a recording with a complete bag; bad input gets one clear line.
    proc = subprocess.Popen([sys.executable, "-m", "cdp_tools.ros2cli", "bag", "record",
                             "-a", "-o", str(tmp_path / "all")], env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline, seen = time.monotonic() + 30, ""
    while "subscribed to /cli_test/chatter" not in seen and time.monotonic() < deadline:
        seen += proc.stderr.readline()
    time.sleep(1)  # a second of what the demo node sends
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=10)
    err = seen + err
    assert proc.returncode == 0 and "Traceback" not in err, err
    rc, info, err = ros2(ros_env, "bag", "info", str(tmp_path / "all"))
    assert rc == 0 and int(dict(re.findall(r"Topic: (\S+) \| Type: \S+ \| Count: (\d+)",
                                           info))["/cli_test/chatter"]) > 0, info + err
    for args, pattern in ((("bag", "record", "-o", str(out), "/x"), "never appended"),
                          (("bag", "record"), "name the topics"),
                          (("bag", "play", str(tmp_path)), "is not a bag"),
                          (("bag", "play", str(out), "--rate", "0"), "--rate must be > 0")):
        rc, _, err = ros2(ros_env, *args)
        assert rc == 1 and re.search(pattern, err) and "Traceback" not in err, (args, err)
