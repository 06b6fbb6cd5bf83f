"""Shared test fixtures: private ROS domains, process groups that are always cleaned up.

Every test that starts processes gets a ROS domain id of its own (claimed with a lock file,
so concurrent test runs on one machine never share one) and starts its processes through
`Processes`, which puts each in its own process group, marks it with a token in its
environment, stops whole groups at teardown and fails the test if any marked process
outlives it.
"""
import contextlib
import errno
import fcntl
import os
import pathlib
import re
import signal
import subprocess
import threading
import time
import uuid

import pytest

from cdp_core.config import SharedConfig
from cdp_core.her import HerSettings
from cdp_tools.processes import stop_group  # tests import it from here too

RUN_HER = HerSettings.of(SharedConfig())
"""The HER settings of the tests' runs (the defaults), which their SampleBatch requests carry."""

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# ROS documents domain ids 0-101 as safe on Linux (higher ones can collide with ephemeral
# ports). 0 is the default of every other ROS user, 42 the stack's own default.
SAFE_DOMAINS = [d for d in range(1, 102) if d != 42]
LOCK_DIR = "/tmp/cdp-test-domains"
# An env node's log line for each resend of its kept episodes (cdp_env_node).
RESENDS = re.compile(r"resending the last \d+ episodes \(sequence [\d-]+\)")
_held_locks: list = []


@pytest.fixture
def measured(request):
    """measured(text): a figure the test observed (episodes published, held, resent...),
    listed under "measured" at the end of the run, so that CI logs carry them."""
    return lambda text: request.node.user_properties.append(("measured", text))


def pytest_terminal_summary(terminalreporter):
    lines = [f"{report.nodeid.split('::')[-1]}: {text}"
             for reports in terminalreporter.stats.values() for report in reports
             if getattr(report, "when", None) == "call"
             for key, text in getattr(report, "user_properties", ()) if key == "measured"]
    if lines:
        terminalreporter.section("measured")
        for line in lines:
            terminalreporter.line(line)


def pytest_sessionstart(session):
    """CI (scripts/test.sh sets CDP_REQUIRE_ROS) fails at once without the ROS environment,
    instead of turning a missing set-up into skipped or green tests."""
    if os.environ.get("CDP_REQUIRE_ROS") == "1":
        try:
            import cdp_msgs.msg  # noqa: F401  (built by colcon into install/)
            import rclpy  # noqa: F401
        except ImportError as err:
            pytest.exit(f"the ROS environment is missing ({err}); run scripts/test.sh, "
                        "which sets it up", returncode=3)


def claim_domain() -> int:
    """A safe ROS domain id no other test process on this machine holds (until it exits)."""
    os.makedirs(LOCK_DIR, exist_ok=True)
    start = os.getpid() % len(SAFE_DOMAINS)
    for i in range(len(SAFE_DOMAINS)):
        domain = SAFE_DOMAINS[(start + i) % len(SAFE_DOMAINS)]
        f = open(os.path.join(LOCK_DIR, f"{domain}.lock"), "w")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.close()
            continue
        _held_locks.append(f)
        return domain
    raise RuntimeError("every safe ROS domain id is held by another test process")


def release_domain(domain: int) -> None:
    for f in list(_held_locks):
        if f.name.endswith(f"/{domain}.lock"):
            fcntl.flock(f, fcntl.LOCK_UN)
            f.close()
            _held_locks.remove(f)


CALLER_DISCOVERY = ("ROS_STATIC_PEERS", "ROS_DISCOVERY_SERVER", "ROS_LOCALHOST_ONLY",
                    "ROS_SUPER_CLIENT")


@pytest.fixture(scope="session", autouse=True)
def private_ros_domain():
    """Keep test traffic on loopback and away from any run on the default domain (42), and
    away from discovery settings of the caller's shell (peers, a discovery server, the
    deprecated localhost switch), which would send it elsewhere or change what it finds."""
    domain = claim_domain()
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    for name in CALLER_DISCOVERY:
        os.environ.pop(name, None)
    yield domain


@pytest.fixture
def ros_domain(private_ros_domain):
    """A fresh domain for one test: nothing left from an earlier test can talk to it."""
    domain = claim_domain()
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    yield domain
    os.environ["ROS_DOMAIN_ID"] = str(private_ros_domain)
    release_domain(domain)


def marked_pids(token: str) -> list[int]:
    """Live processes whose environment carries CDP_TEST_TOKEN=token."""
    needle = f"CDP_TEST_TOKEN={token}".encode()
    found = []
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/environ", "rb") as f:
                if needle not in f.read().split(b"\0"):
                    continue
            with open(f"/proc/{name}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] == "Z":
                    continue
        except OSError:
            continue
        found.append(int(name))
    return found


class Processes:
    """Starts test processes in their own groups, marked so that orphans can be found."""

    def __init__(self):
        self.token = uuid.uuid4().hex
        self.started: list[subprocess.Popen] = []

    def env(self, extra: dict | None = None) -> dict:
        return {**os.environ, "CDP_TEST_TOKEN": self.token, **(extra or {})}

    def popen(self, args, env: dict | None = None, **kwargs) -> subprocess.Popen:
        proc = subprocess.Popen(args, env=self.env(env), start_new_session=True, **kwargs)
        self.started.append(proc)
        return proc

    def run(self, args, timeout: float, env: dict | None = None, **kwargs):
        """subprocess.run in its own group; on timeout the whole group is stopped."""
        proc = self.popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          text=True, **kwargs)
        try:
            out, err = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            stop_group(proc)
            out, err = proc.communicate()
            raise AssertionError(f"{args[0]} ran past {timeout} s\n{out[-3000:]}\n{err[-3000:]}")
        return subprocess.CompletedProcess(args, proc.returncode, out, err)

    def stop_all(self) -> None:
        for proc in self.started:
            stop_group(proc)

    def orphans(self, timeout: float = 10.0) -> list[int]:
        """Marked processes still alive after stop_all (they escaped their group)."""
        deadline = time.monotonic() + timeout
        while True:
            left = marked_pids(self.token)
            if not left or time.monotonic() > deadline:
                return left
            time.sleep(0.1)


@pytest.fixture
def processes(ros_domain):
    """Processes of one test, on the test's own ROS domain."""
    procs = Processes()
    yield procs
    procs.stop_all()
    left = procs.orphans()
    for pid in left:  # never leave them running, then fail the test
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert not left, f"processes outlived the test: {left}"


def assert_reach_learned(rows):
    """A short FetchReach run (3-4 epochs) learned: test success reached 0.8 and ended at
    0.6 or more. A clean run usually reads 0.9-1.0 from epoch 1 or 2, but not always: clean
    runs beside other work have read 0.3/0.8/0.7 (10 tests an epoch, one env node stopped)
    and 0.5/0.6/0.8/0.85 (20 tests, 5% frame loss), policies not yet converged rather than
    unlucky tests. A policy corrupted by a fault or by poisoned data scores 0.0-0.1 at
    every epoch (untrimmed normalizers gave 0.0 after one poisoned episode), far
    below either bound."""
    success = [r["test_success_rate"] for r in rows]
    assert max(success) >= 0.8 and success[-1] >= 0.6, success


@contextlib.contextmanager
def tmpfs(folder, size_mb: int):
    """`folder` (made if missing) as a tmpfs of size_mb MB while the block runs, unmounted
    after; the test is skipped where mounting one is not allowed (it needs root)."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs",
                           str(folder)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {done.stderr.strip()}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], capture_output=True)


def fill_disk(folder) -> None:
    """Fill the file system of `folder` to the last block (a file named filler)."""
    fd = os.open(os.path.join(folder, "filler"), os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    try:
        for chunk in (1 << 20, 1 << 16, 1 << 12):
            try:
                while True:
                    os.write(fd, bytes(chunk))
            except OSError as err:
                assert err.errno == errno.ENOSPC, err
    finally:
        os.close(fd)


def wait_until(predicate, timeout: float, interval: float = 0.05, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


class RosClient:
    """An rclpy node in the test process, on its own context and domain, spun in a thread:
    subscriptions collect messages, calls wait on futures (no fixed sleeps or spins)."""

    def __init__(self, name: str, domain: int):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.messages: dict[str, list] = {}
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self):
        from rclpy.executors import ExternalShutdownException

        try:
            self.executor.spin()
        except ExternalShutdownException:
            pass

    def subscribe(self, msg_type, topic: str, qos=None) -> list:
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

        qos = qos or QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                                durability=DurabilityPolicy.VOLATILE)
        received = self.messages.setdefault(topic, [])
        self.node.create_subscription(msg_type, topic, received.append, qos)
        return received

    def call(self, client, request, timeout: float = 30.0):
        assert client.wait_for_service(timeout_sec=timeout), f"{client.srv_name} not available"
        future = client.call_async(request)
        done = threading.Event()
        future.add_done_callback(lambda _: done.set())
        assert done.wait(timeout), f"{client.srv_name} did not answer within {timeout} s"
        return future.result()

    def close(self):
        self.executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()
        self.context.try_shutdown()
        self.thread.join(timeout=5)


def task_spec_of(task_id: str = "FetchReach-v4", **task_config):
    """The TaskSpec an env node of task_id announces (task_config: cdp_core.config.TaskConfig)."""
    from cdp_core.config import TaskConfig
    from cdp_core.envs import make_env

    config = TaskConfig(**task_config)
    env = make_env(task_id, env_kwargs=config.kwargs)
    try:
        return config.task_of(env, task_id)
    finally:
        env.close()


def announce_task(node, task=None, source: str = "env_node", auth=None):
    """Publish a TaskSpec as an env node does (latched); keep the returned publisher alive."""
    from cdp_bridge.task import TASK_QOS, TASK_TOPIC, fill_task_msg
    from cdp_msgs.msg import TaskSpec

    pub = node.create_publisher(TaskSpec, TASK_TOPIC, TASK_QOS)
    msg = fill_task_msg(TaskSpec(), task or task_spec_of(), source)
    pub.publish(auth.sign(msg) if auth is not None else msg)
    return pub


@pytest.fixture
def ros_client(ros_domain):
    client = RosClient("cdp_test_client", ros_domain)
    yield client
    client.close()


C0, C1 = (31, 119, 180), (255, 127, 14)  # matplotlib's first two line colours


def pixels_of_color(path, rgb, tol=0.02) -> int:
    """How many pixels of a PNG have this colour (a plotted line's, e.g. matplotlib's C0)."""
    import matplotlib.image
    import numpy as np

    image = matplotlib.image.imread(str(path))[..., :3]
    return int((abs(image - np.array(rgb) / 255.0).max(axis=-1) < tol).sum())


def reach_nodes_by_hand(processes, tmp_path, learner_params=(), env_args=(), replay_params=(),
                        learning_env=None, before_env=None):
    """A replay node, a learner and one env node of 2 envs for FetchReach, started with
    `ros2 run` and no run key (as a person would), logging to tmp_path/{replay,learner,env}.log:
    the learner's 2 epochs (10 test episodes each) go to tmp_path/run. learner_params and
    replay_params ('name:=value', ...) come on top of those (the last of a name wins);
    env_args are the env node's extra --ros-args; learning_env, extra environment variables
    of the replay node and the learner; before_env(logs), what to wait for before the env
    node starts. Returns (the learner's process, the log paths)."""
    logs = {name: tmp_path / f"{name}.log" for name in ("replay", "learner", "env")}
    common = ["-p", "env_id:=FetchReach-v4"]

    def args(params):
        return [arg for p in params for arg in ("-p", p)]

    processes.popen(["ros2", "run", "cdp_replay_node", "replay_node", "--ros-args", *common,
                     *args(replay_params)], env=learning_env,
                    stdout=open(logs["replay"], "w"), stderr=-2, cwd=ROOT)
    params = ["n_epochs:=2", "episodes_per_cycle:=2", "test_episodes:=10",
              "tensorboard:=false", f"run_dir:={tmp_path / 'run'}", *learner_params]
    learner = processes.popen(
        ["ros2", "run", "cdp_learner_node", "learner_node", "--ros-args", *common,
         *args(params)], env=learning_env,
        stdout=open(logs["learner"], "w"), stderr=-2, cwd=ROOT)
    if before_env is not None:
        before_env(logs)
    processes.popen(["ros2", "run", "cdp_env_node", "env_node", "--ros-args", *common,
                     "-p", "n_envs:=2", "-p", "test_rollouts:=10", *env_args],
                    stdout=open(logs["env"], "w"), stderr=-2, cwd=ROOT)
    return learner, logs


def reach_stack(run_dir, method: str = "uniform", **learner):
    """A LocalStack of FetchReach in the FetchReach configs' shape (1 env node x 2 envs, 10
    cycles x 20 updates of 256, 3x128 networks, 10 test episodes, 3 epochs) writing to
    run_dir; `learner` overrides learner_node settings."""
    from cdp_core.local import LocalStack
    from cdp_core.stack import StackConfig

    config = StackConfig.from_sections(
        {"/**": {"env_id": "FetchReach-v4"}, "env_node": {"n_envs": 2},
         "replay_node": {"replay_method": method},
         "learner_node": {"n_epochs": 3, "n_cycles": 10, "n_batches": 20, "batch_size": 256,
                          "test_episodes": 10, "tensorboard": False, "hidden_size": 128,
                          **learner}},
        run_dir=str(run_dir))
    assert config.trainer.episodes_per_cycle == 2  # derived: 1 worker x 2 envs
    return LocalStack(config)


@pytest.fixture(scope="session")
def trained_reach(tmp_path_factory):
    """A run folder of FetchReach trained to 90% test success in one process (about a
    minute): its checkpoints/best.pt serves the export and policy node tests."""
    import logging

    from cdp_core.training import read_csv

    run_dir = tmp_path_factory.mktemp("trained_reach")
    stack = reach_stack(run_dir, n_epochs=4, stop_success=0.9)
    trainer = stack.trainer(logging.getLogger("trained_reach"))
    try:
        trainer.run()
    finally:
        trainer.close()
        stack.close()
    rows = read_csv(run_dir / "progress.csv")
    assert rows[-1]["test_success_rate"] >= 0.9, [r["test_success_rate"] for r in rows]
    return run_dir


# A plain control loop over a gymnasium goal env: episode i from env.reset(seed=seed + i),
# success at the last step. The deployment tests run it with onnxruntime alone, and with the
# stack's own actor for the outcomes to expect.
PLAIN_LOOP = '''
import json, sys
import gymnasium as gym
import gymnasium_robotics
import numpy as np

def run(env_id, act, episodes, seed):
    gym.register_envs(gymnasium_robotics)
    env = gym.make(env_id)
    successes = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        done = False
        while not done:
            a = act(obs["observation"][None].astype(np.float32),
                    obs["desired_goal"][None].astype(np.float32))[0]
            obs, _, terminated, truncated, info = env.step(a)
            done = terminated or truncated
        successes.append(bool(info["is_success"]))
    env.close()
    return successes

if __name__ == "__main__":
    import onnxruntime
    path, env_id, episodes, seed = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    session = onnxruntime.InferenceSession(path, providers=["CPUExecutionProvider"])
    act = lambda o, g: session.run(["action"], {"observation": o, "desired_goal": g})[0]
    successes = run(env_id, act, episodes, seed)
    print(json.dumps({"successes": successes, "torch": "torch" in sys.modules,
                      "cdp": any(m.startswith("cdp_") for m in sys.modules)}))
'''


def plain_loop_successes(env_id: str, actor, episodes: int, seed: int) -> list[bool]:
    """PLAIN_LOOP's outcomes for an actor with act(o, g) (the stack's NumpyActor)."""
    namespace: dict = {}
    exec(compile(PLAIN_LOOP, "plain_loop", "exec"), namespace)  # noqa: S102 - the test's own
    return namespace["run"](env_id, actor.act, episodes, seed)
