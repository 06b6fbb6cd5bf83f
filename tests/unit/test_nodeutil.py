"""Node parameters come from the config dataclasses: defaults and descriptions exist once."""
import dataclasses
from dataclasses import dataclass, field

import pytest
import rclpy

from cdp_bridge.nodeutil import declare_config, discovery_hint
from cdp_core.configdoc import field_docs
from cdp_core.config import AgentConfig, DensityConfig, EnvNodeConfig, ReplayConfig, TrainerConfig


@dataclass
class Inner:
    """Settings described in a Google-style section.

    Attributes:
        depth: How deep, in a Google-style section.
    """

    depth: int = 3


@dataclass
class Outer:
    rate: float = 0.5
    """How fast."""
    names: list[str] = field(default_factory=lambda: ["a", "b"])
    """Who."""
    inner: Inner = field(default_factory=Inner)
    """Nested settings."""


@pytest.mark.parametrize("cls", [TrainerConfig, AgentConfig, ReplayConfig, DensityConfig,
                                 EnvNodeConfig])
def test_every_config_field_is_described(cls):
    docs = field_docs(cls)
    assert set(docs) == {f.name for f in dataclasses.fields(cls)}
    assert all(len(text) > 5 for text in docs.values())


def test_a_field_without_description_is_an_error():
    @dataclass
    class Bare:
        x: int = 1

    with pytest.raises(TypeError, match="Bare fields without a description: x"):
        field_docs(Bare)


def test_declare_config_uses_defaults_descriptions_and_overrides(ros_domain):
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=ros_domain,
               args=["--ros-args", "-p", "rate:=2.0", "-p", "inner.depth:=7"])
    node = rclpy.create_node("declare_test", context=context)
    try:
        config = declare_config(node, Outer)
        assert config == Outer(rate=2.0, names=["a", "b"], inner=Inner(depth=7))
        described = {name: node.describe_parameter(name).description
                     for name in ("rate", "names", "inner.depth")}
        assert described == {"rate": "How fast.", "names": "Who.",
                             "inner.depth": "How deep, in a Google-style section."}
        assert node.describe_parameter("rate").read_only
    finally:
        node.destroy_node()
        context.try_shutdown()


def test_discovery_hint_names_the_domain_and_range(monkeypatch):
    monkeypatch.setenv("ROS_DOMAIN_ID", "17")
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    hint = discovery_hint()
    assert "ROS_DOMAIN_ID=17" in hint and "ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST" in hint
    assert "docs/networking.md" in hint  # a page that exists


def test_a_params_file_without_a_section_for_the_node_is_found(tmp_path):
    from cdp_bridge.nodeutil import params_file_problem

    own = tmp_path / "env_node_0.yaml"
    own.write_text("env_node_0:\n  ros__parameters:\n    n_envs: 8\n")
    shared = tmp_path / "shared.yaml"
    shared.write_text("/**:\n  ros__parameters:\n    seed: 1\n")
    args = ["x", "--ros-args", "-r", "__node:=env_node_5", "--params-file", str(own)]
    problem = params_file_problem("/env_node_5", args)
    assert "has a section for /env_node_5" in problem and "['env_node_0']" in problem
    assert params_file_problem("/env_node_0", args) == ""
    assert params_file_problem("/env_node_5", args + ["--params-file", str(shared)]) == ""
    assert params_file_problem("/env_node_5", ["x", "--ros-args", "-p", "seed:=3"]) == ""


def test_wait_future_ticks_while_it_waits():
    import threading

    from cdp_bridge.nodeutil import wait_future

    class Future:
        def __init__(self):
            self.callbacks = []

        def add_done_callback(self, cb):
            self.callbacks.append(cb)

        def done(self):
            return False

        def finish(self):
            for cb in self.callbacks:
                cb(self)

    ticks = []
    never = Future()
    assert not wait_future(never, 0.35, tick=lambda: ticks.append(1), tick_s=0.1)
    assert ticks  # ticked while it waited
    later = Future()
    threading.Timer(0.25, later.finish).start()
    ticks.clear()
    assert wait_future(later, 5.0, tick=lambda: ticks.append(1), tick_s=0.1)
    assert ticks


NODE_STOPPED_TWICE = """
import signal, sys, time
from cdp_bridge.nodeutil import run_node

def run(node):
    try:
        print("running", flush=True)
        while True:
            time.sleep(0.02)
    finally:  # the first interrupt's unwinding: a second one must not be able to land here
        print("unwinding; SIGINT ignored:", signal.getsignal(signal.SIGINT) is signal.SIG_IGN,
              flush=True)

def close(node):
    print("closing", flush=True)
    time.sleep(1.0)  # the second interrupt lands here
    print("closed", flush=True)

sys.exit(run_node(sys.argv, lambda: object(), run, close))
"""


def test_a_second_ctrl_c_cuts_neither_the_unwinding_nor_the_clean_up_short(ros_domain):
    """Ctrl-C of a run's group and the run script's own stop both send SIGINT to each node.
    Before SIGINT turned itself off at the first one, the second landed once in a CI run
    between the first one's unwinding and the clean-up, and the node died with a
    traceback."""
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-c", NODE_STOPPED_TWICE], text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        lines = []
        for wanted in ("running", "closing"):
            while not (lines and lines[-1].startswith(wanted)):
                line = proc.stdout.readline()
                assert line, "".join(lines)
                lines.append(line)
            proc.send_signal(signal.SIGINT)  # the first stops it, the second hits close()
        out = "".join(lines) + proc.stdout.read()
        assert proc.wait(timeout=30) == 0, out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert "unwinding; SIGINT ignored: True" in out and "closed" in out, out
    assert "Traceback" not in out, out
