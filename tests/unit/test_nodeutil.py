"""Node parameters come from the config dataclasses: defaults and descriptions exist once."""
import contextlib
import dataclasses
import signal
import subprocess
import sys
import time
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


@contextlib.contextmanager
def node_process(script: str):
    """A node script in a process of its own (output on its stdout), killed if the test
    leaves it running."""
    proc = subprocess.Popen([sys.executable, "-c", script], text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


NODE_STOPPED_TWICE = """
import signal, sys, time
from cdp_bridge.nodeutil import ignore_signal, run_node

def run(node):
    try:
        print("running", flush=True)
        while True:
            time.sleep(0.02)
    finally:  # the first interrupt's unwinding: a second one must not be able to land here
        print("unwinding; SIGINT ignored:", signal.getsignal(signal.SIGINT) is ignore_signal,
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
    with node_process(NODE_STOPPED_TWICE) as proc:
        lines = []
        for wanted in ("running", "closing"):
            while not (lines and lines[-1].startswith(wanted)):
                line = proc.stdout.readline()
                assert line, "".join(lines)
                lines.append(line)
            proc.send_signal(signal.SIGINT)  # the first stops it, the second hits close()
        out = "".join(lines) + proc.stdout.read()
        assert proc.wait(timeout=30) == 0, out
    assert "unwinding; SIGINT ignored: True" in out and "closed" in out, out
    assert "Traceback" not in out, out


# A node's main loop that runs until a signal stops it: the start of the node scripts below.
RUNNING_NODE = """
import os, sys, time
import rclpy
from cdp_bridge.nodeutil import run_node

def run(node):
    print("running", flush=True)
    while True:
        time.sleep(0.02)
"""

NODE_CLOSING_ON_A_SIGNAL = RUNNING_NODE + """
def close(node):
    print("closing; context ok:", rclpy.ok(), flush=True)

sys.exit(run_node(sys.argv, lambda: object(), run, close))
"""


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
def test_a_signal_leaves_the_context_valid_until_the_node_has_closed(ros_domain, signame):
    """rclpy's own handlers shut the context down from their thread at the signal, under the
    callbacks still running: a node's stop then segfaulted now and then in librcl (a
    callback's end triggering a guard condition already freed), a replay node once with
    its bag half closed. Off, the signal only stops the main loop."""
    with node_process(NODE_CLOSING_ON_A_SIGNAL) as proc:
        assert proc.stdout.readline().startswith("running")
        proc.send_signal(getattr(signal, signame))
        out = proc.stdout.read()
        assert proc.wait(timeout=30) == 0, out
    assert "closing; context ok: True" in out, out


def slow_callback_node(context, name):
    """A node whose timer callback takes 0.4 s; events say when one started and ended."""
    import threading

    node = rclpy.create_node(name, context=context)
    started, ended = threading.Event(), threading.Event()

    def slow():
        if not started.is_set():
            started.set()
            time.sleep(0.4)
            ended.set()

    node.create_timer(0.01, slow)
    return node, started, ended


def shutdown_spy(executor, ended):
    """Replace executor.shutdown with one that notes whether the callback had ended."""
    seen, shutdown = [], executor.shutdown

    def spy(*args, **kwargs):
        seen.append(ended.is_set())
        return shutdown(*args, **kwargs)

    executor.shutdown = spy
    return seen


def test_a_background_spin_shuts_its_executor_down_only_after_the_callback_in_progress(ros_domain):
    """rclpy's Executor.shutdown frees the guard condition that the callback in progress
    triggers as it ends; before, BackgroundSpin.stop called it at once."""
    from cdp_bridge.nodeutil import BackgroundSpin

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=ros_domain)
    node, started, ended = slow_callback_node(context, "spin_stop_test")
    try:
        spin = BackgroundSpin(node)
        assert started.wait(10)
        seen = shutdown_spy(spin.executor, ended)
        spin.stop()
        assert seen == [True] and not spin.thread.is_alive()
    finally:
        node.destroy_node()
        context.try_shutdown()


def test_finish_callbacks_drains_a_multithreaded_executor_before_its_shutdown(ros_domain):
    from rclpy.executors import MultiThreadedExecutor

    from cdp_bridge.nodeutil import finish_callbacks

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=ros_domain)
    node, started, ended = slow_callback_node(context, "finish_callbacks_test")
    executor = MultiThreadedExecutor(num_threads=2, context=context)
    executor.add_node(node)
    try:
        while not started.is_set():
            executor.spin_once(timeout_sec=0.1)
        seen = shutdown_spy(executor, ended)
        finish_callbacks(executor)
        assert seen == [True]
    finally:
        node.destroy_node()
        context.try_shutdown()


def test_sigint_and_sigterm_together_stop_a_node_once_and_quietly(ros_domain):
    """`timeout` and a terminal's Ctrl-C signal the whole group while the supervisor sends
    its own SIGINT: a node gets two different signals at once. With the second one's
    handler set to SIG_IGN while it was already pending, Python wrote "Signal 15 ignored
    due to race condition" with a traceback into the node's log."""
    for attempt in range(5):
        with node_process(NODE_CLOSING_ON_A_SIGNAL) as proc:
            assert proc.stdout.readline().startswith("running")
            proc.send_signal(signal.SIGINT)
            proc.send_signal(signal.SIGTERM)
            out = proc.stdout.read()
            assert proc.wait(timeout=30) == 0, out
        assert "closing; context ok: True" in out and "Traceback" not in out, out


NODE_SLOW_TO_EXIT = RUNNING_NODE + """
def close(node):
    print("closed", flush=True)

class SlowTeardown:  # what torch's or MuJoCo's teardown does in Python's finalization
    def __del__(self):
        os.write(1, b"exiting\\n")
        time.sleep(1.0)

teardown = SlowTeardown()  # a module global: deleted after signal handling is torn down
sys.exit(run_node(sys.argv, lambda: object(), run, close))
"""


def test_a_signal_in_the_exit_after_a_clean_close_does_not_kill_the_node(ros_domain):
    """At Ctrl-C a node gets the group's SIGINT and then the supervisor's. Python's
    finalization puts the default action back for signals it handles, and the second
    SIGINT killed a learner in its exit: the supervisor said it "ended its stop with signal
    2 (SIGINT)" though it had closed cleanly."""
    with node_process(NODE_SLOW_TO_EXIT) as proc:
        assert proc.stdout.readline().startswith("running")
        proc.send_signal(signal.SIGINT)
        lines = [proc.stdout.readline() for _ in range(2)]
        assert lines == ["closed\n", "exiting\n"], lines
        proc.send_signal(signal.SIGINT)
        proc.send_signal(signal.SIGTERM)
        out = proc.stdout.read()
        assert proc.wait(timeout=30) == 0, out
    assert "Traceback" not in out and "race condition" not in out, out
