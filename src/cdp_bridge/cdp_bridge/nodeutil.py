"""Small helpers shared by the stack's nodes: described parameters, future waiting, clean spin."""
from __future__ import annotations

import dataclasses
import faulthandler
import os
import signal
import sys
import threading
import time

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from cdp_core.stack import STOP_SIGNALS


def limit_blas_threads(threads: int = 1) -> None:
    """Cap numpy's BLAS thread pool. The nodes share a few cores, and idle BLAS threads
    spin: with the default pool an env node's small matmuls ran 5x slower and stole CPU
    from the learner. torch's own threads are set separately (torch_threads)."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=threads, user_api="blas")


class ParameterError(ValueError):
    """A parameter value a node cannot start with; its text is one line naming the parameter,
    the value given and what is allowed. A node's main reports it as that line and exits 2."""


def kind_of_value(value) -> str:
    """What a parameter value is, in a parameter error's words."""
    if isinstance(value, bool):
        return "a boolean (true or false)"
    if isinstance(value, int):
        return "an integer"
    if isinstance(value, float):
        return "a floating-point number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, (list, tuple)) or hasattr(value, "tolist"):
        items = list(value)
        if not items:
            return "an empty list"
        return f"a list of {kind_of_value(items[0]).split(' (')[0].replace('a ', '', 1)}s"
    return type(value).__name__


def declare(node, name: str, default, description: str, read_only: bool = True):
    """Declare a parameter with a description and return its value; ParameterError when the
    value given is of another type than the default's."""
    from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException

    try:
        node.declare_parameter(name, default,
                               ParameterDescriptor(description=description, read_only=read_only))
    except (InvalidParameterTypeException, InvalidParameterValueException) as err:
        given = getattr(node, "_parameter_overrides", {}).get(name)
        value = given.value if given is not None else "?"
        hint = " (write 2.0, not 2)" if isinstance(default, float) and isinstance(
            value, int) else ""
        raise ParameterError(f"parameter {name}: {value!r} is {kind_of_value(value)}; it must "
                             f"be {kind_of_value(default)}{hint}") from err
    return node.get_parameter(name).value


def params_file_problem(node_name: str, argv: list[str]) -> str:
    """Why the --params-file arguments in argv hold nothing for this node ('' when one of
    them has a section for it, or none was given). ROS applies a file's section only to the
    node it names (or to /** and other wildcards) and silently ignores the rest, so a node
    renamed to a name its file does not hold would run on every default."""
    import yaml

    files = [argv[i + 1] for i, arg in enumerate(argv[:-1]) if arg == "--params-file"]
    sections = []
    for path in files:
        with open(path) as f:
            sections += list((yaml.safe_load(f) or {}).keys())
    if not files or any("*" in key or key.lstrip("/") == node_name.lstrip("/")
                        for key in sections):
        return ""
    return (f"none of the params files {files} has a section for /{node_name.lstrip('/')} "
            f"(they hold {sorted(sections)}); pass the file written for this node name "
            "(scripts/run.sh writes RUN_DIR/params/<node>.yaml) or key a section by it")


def check_params_files(node) -> None:
    """Refuse to start (ParameterError with the reason: one line, exit 2) when the node was
    given params files and none of them is meant for it."""

    problem = params_file_problem(node.get_fully_qualified_name(), sys.argv)
    if problem:
        raise ParameterError(problem)


def declare_config(node, cls, prefix: str = "", skip: tuple[str, ...] = ()):
    """Declare one read-only parameter per field of a config dataclass, with the field's
    default and description (cdp_core.configdoc), and return the dataclass filled from the
    parameters' values. A dataclass-typed field becomes a group of parameters named
    `field.subfield` (e.g. density.n_components)."""
    from cdp_core.configdoc import field_docs

    docs = field_docs(cls)
    values = {}
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if dataclasses.is_dataclass(default):
            values[f.name] = declare_config(node, type(default), f"{prefix}{f.name}.")
        else:
            values[f.name] = declare(node, prefix + f.name, default, docs[f.name])
    try:
        return cls(**values)
    except ParameterError:
        raise
    except (TypeError, ValueError) as err:  # the dataclass's own checks (config.require)
        raise ParameterError(f"parameter {prefix}{err}") from err


def wait_future(future, timeout_s: float | None, tick=None, tick_s: float = 1.0) -> bool:
    """Block the calling (non-executor) thread until an rclpy future is done; `tick()` is
    called every tick_s meanwhile (a health beat: a long wait is not a hang)."""
    done = threading.Event()
    future.add_done_callback(lambda _: done.set())
    if future.done():
        return True
    if tick is None:
        return done.wait(timeout_s)
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    while True:
        left = tick_s if deadline is None else min(tick_s, deadline - time.monotonic())
        if left <= 0:
            return done.is_set()
        if done.wait(left):
            return True
        tick()


class BackgroundSpin:
    """Spins a node in a daemon thread (an executor of its own, in the node's context) so
    the main thread can run a blocking loop.

    stop() ends the spin before it shuts the executor down: rclpy's Executor.shutdown
    destroys the executor's guard condition at once, without waiting for the callback in
    progress, whose end triggers that condition; the race was a segfault in
    rcl_trigger_guard_condition at nodes' stops (the kernel log's traps in librcl.so)."""

    POLL_S = 0.25  # how long stop() waits at most for the spin to see it

    def __init__(self, node):
        self.executor = SingleThreadedExecutor(context=node.context)
        self.executor.add_node(node)
        self.stopping = threading.Event()
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self):
        try:
            while not self.stopping.is_set():
                self.executor.spin_once(timeout_sec=self.POLL_S)
        except (ExternalShutdownException, KeyboardInterrupt):
            pass
        except Exception:
            # A shutdown of the context from elsewhere (a test's, an embedding program's)
            # can invalidate it while the executor builds its wait set: that is a stop too.
            if self.executor.context.ok():
                raise

    def stop(self, timeout_s: float = 5.0) -> None:
        self.stopping.set()
        self.thread.join(timeout=timeout_s)
        if not self.thread.is_alive():  # else leave its guard condition to the process's end
            self.executor.shutdown(timeout_sec=0)


def finish_callbacks(executor, timeout_s: float = 8.0) -> None:
    """Shut a MultiThreadedExecutor down once the callbacks it started have ended (not spun
    any more: the caller's loop has stopped). rclpy's shutdown does not wait for them (see
    BackgroundSpin), and each one's end triggers the executor's guard condition; so its
    worker pool is drained first, for at most timeout_s (a refit of the density model in
    progress), and the executor left alone if a callback is still running then."""
    pool = getattr(executor, "_executor", None)  # rclpy's ThreadPoolExecutor of callbacks
    if pool is not None:
        pool.shutdown(wait=False)
        deadline = time.monotonic() + timeout_s
        for thread in list(getattr(pool, "_threads", ())):
            thread.join(timeout=max(0.0, deadline - time.monotonic()))
            if thread.is_alive():
                return
    executor.shutdown(timeout_sec=0)


def discovery_hint() -> str:
    """Where this process looks for peers, for a log line when none has answered: the usual
    cause is another domain id or a LOCALHOST discovery range on a multi-host run."""
    domain = os.environ.get("ROS_DOMAIN_ID", "0")
    scope = os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "SUBNET (default)")
    peers = os.environ.get("ROS_STATIC_PEERS", "")
    return (f"this node is on ROS_DOMAIN_ID={domain}, ROS_AUTOMATIC_DISCOVERY_RANGE={scope}"
            + (f", ROS_STATIC_PEERS={peers}" if peers else "")
            + "; peers must share the domain, and nodes on other hosts need SUBNET discovery "
            "(docs/networking.md)")


def ignore_signal(signum, frame):
    """What a stop signal does once the node is stopping: nothing. A Python handler, not
    SIG_IGN: a signal that arrived just before the handlers changed is still delivered to
    Python, which, finding SIG_IGN, writes "Signal 15 ignored due to race condition" with a
    traceback (SIGTERM from `timeout`'s or Ctrl-C's group beside the supervisor's SIGINT)."""


def interrupt_once(signum, frame):
    """A node's handler of SIGINT and SIGTERM (rclpy's own are off, run_node): the first
    signal stops the node (KeyboardInterrupt in the main thread) and, before that, turns
    both off, so a second one (Ctrl-C of the run's group and the run script's own stop both
    send one) cannot land anywhere in the clean-up. The node's context stays valid until
    the node has stopped its executors and closed its files: rclpy's handlers shut it down
    at once, from their own thread, under callbacks still running."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, ignore_signal)
    raise KeyboardInterrupt


def ignore_further_interrupts() -> None:
    """Call when a node starts shutting down for another reason than a signal (the end of
    the run, a failure): a signal from then on must not cut the clean-up short. One that
    lands as this runs is taken here, and both are ignored all the same."""
    for sig in STOP_SIGNALS:
        try:
            signal.signal(sig, ignore_signal)
        except KeyboardInterrupt:  # the interrupt landed as the clean-up began
            signal.signal(sig, ignore_signal)


def shutdown_quietly():
    try:
        if rclpy.ok():
            rclpy.shutdown()
    except Exception:  # already shut down by a signal
        pass


def exit_status_of(err: BaseException) -> int | None:
    """The exit status a node ends with for err when it is no crash: its own `exit_status`
    (the learner's unsaved results), EXIT_DISK_FULL for a full disk; None otherwise."""
    from cdp_core.stack import EXIT_DISK_FULL
    from cdp_core.training import is_disk_full

    status = getattr(err, "exit_status", None)
    if isinstance(status, int):
        return status
    return EXIT_DISK_FULL if is_disk_full(err) else None


def run_node(args, build, run, close, stop_quietly: tuple[type, ...] = (),
             failure: str = "") -> int:
    """A node process's main(): rclpy up (BLAS on one thread), node = build(), run(node);
    then, however it ended (Ctrl-C, SIGTERM, ros2's shutdown, a failure), close(node) once,
    with further interrupts ignored so the clean-up is not cut short, and rclpy down.
    stop_quietly: exceptions that mean a requested stop, like Ctrl-C. A failure propagates
    (a non-zero exit tells the run script), logged first as fatal with the text `failure`
    when one is given; without it, one that raced a shutdown of the context from elsewhere
    (rclpy no longer ok) is no failure. Signals do not shut the context down (rclpy's
    handlers are off, interrupt_once): close() stops the node's executors and closes its
    files while the context is valid, and rclpy goes down after."""
    limit_blas_threads(1)
    # A crash in native code (rclpy, MuJoCo, torch) leaves every thread's Python stack in
    # the node's log instead of nothing.
    faulthandler.enable()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    for sig in STOP_SIGNALS:
        signal.signal(sig, interrupt_once)
    node = None
    closed = None  # close()'s exit status, when it has one (what it could not write)
    try:
        node = build()
        run(node)
    except (KeyboardInterrupt, ExternalShutdownException, *stop_quietly):
        pass
    except ParameterError as err:  # a start refused for its parameters: one line, exit 2
        print(f"[FATAL] {err}", file=sys.stderr, flush=True)
        return 2
    except Exception as err:
        status = exit_status_of(err)
        if status is not None:  # a full disk: named, and told from a crash by its status
            if node is not None:
                node.get_logger().error(f"stopped: {err}")
            return status
        if failure:
            if node is not None:
                node.get_logger().fatal(f"{failure}: {err!r}")
            raise
        if rclpy.ok():
            raise
    finally:
        ignore_further_interrupts()
        if node is not None:
            closed = close(node)
        shutdown_quietly()
        # Python's finalization gives a signal with a Python handler its default action
        # back, and a node stopping on the group's Ctrl-C gets the supervisor's SIGINT as
        # well: it killed a learner in its exit, after a clean close, and the run named it.
        # SIG_IGN keeps through finalization; signal.signal first runs a pending signal's
        # no-op handler, so none is caught between the two.
        for sig in STOP_SIGNALS:
            signal.signal(sig, signal.SIG_IGN)
    return closed if isinstance(closed, int) else 0
