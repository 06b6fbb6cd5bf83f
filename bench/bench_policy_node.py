"""The policy node's speed on this machine: action latency and the highest control rate it holds,
for the Fetch and Hand actors (default sizes, 3x256), and the exported file's size.

    scripts/bench.sh policy_node [--rates 25 50 100 200 500 1000] [--steps 400]
                                 [--out bench/results/policy_node.json]

Per actor, a policy node process (onnxruntime, one thread) serves an exported file; this
process plays the robot: it publishes a GoalObservation and waits for the PolicyCommand that
answers it, at each control rate in turn, for --steps observations. Reported: the node's own
latency from observation received to command published (p50, p99, its log's summary), the
round trip seen by the robot (observation published to command received, p50, p99), and per
rate the share of steps whose command came within the control period. The highest rate held
is the highest with at least 99% of commands in time.

The bench ends in bounded time whatever the node does: a step waits at most one period for
its answer (a late one still counts for the round trip), a rate whose answers stop for 2 s is
ended and reported as such, and --max-seconds bounds the whole. It stops every process it
started (the node's process group, SIGINT then SIGKILL, also on SIGTERM), and refuses to start
beside another policy node on its ROS domain.
"""
from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from cdp_core.agent import Agent, AgentConfig
from cdp_core.export import PolicyInfo, export_onnx
from cdp_core.rewards import GoalReward
from cdp_core.spec import EpisodeSpec, TaskSpec
from cdp_tools.results import write_result

ACTORS = {
    "FetchPush-v4": TaskSpec(EpisodeSpec("FetchPush-v4", 50, 25, 3, 4, 1.0, 50.0, 50.0),
                             GoalReward("distance", 0.05)),
    "HandManipulateBlock-v1": TaskSpec(
        EpisodeSpec("HandManipulateBlock-v1", 100, 61, 7, 20, 1.0, 50.0, 50.0),
        GoalReward("hand", 0.01, 0.1, True, True, False)),
}


def export_default_actor(task: TaskSpec, folder: str) -> str:
    agent = Agent(task.episode, AgentConfig())  # the default DDPG's actor, 3x256
    path = os.path.join(folder, f"{task.task_id}.onnx")
    export_onnx(agent.snapshot(0), PolicyInfo(task, 0, 0, "ddpg"), path)
    return path


STALL_S = 2.0
"""No answer for this long while observations go out: the node's answers stopped; the rate's
run ends there and is reported as such (the bench never waits on a silent node)."""


MATCH_S = 60.0
"""How long the bench waits for its policy node's topics to match."""


def robot_side(task: TaskSpec, rates: list[float], steps: int, deadline: float) -> dict:
    """Per rate: observations at that rate (never waiting longer than a period for an answer,
    as a robot's control loop), each answer's round trip matched by sequence afterwards."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from cdp_bridge.control import COMMAND_TOPIC, CONTROL_QOS, OBSERVATION_TOPIC
    from cdp_msgs.msg import GoalObservation, PolicyCommand

    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("bench_robot", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    arrived = threading.Condition()
    answers: dict[int, float] = {}

    def on_command(msg):
        with arrived:
            answers[msg.sequence] = time.perf_counter()
            arrived.notify_all()

    try:
        node.create_subscription(PolicyCommand, COMMAND_TOPIC, on_command, CONTROL_QOS)
        pub = node.create_publisher(GoalObservation, OBSERVATION_TOPIC, CONTROL_QOS)
        match_by = min(deadline, time.monotonic() + MATCH_S)
        while pub.get_subscription_count() == 0 or node.count_publishers(COMMAND_TOPIC) == 0:
            if time.monotonic() > match_by:
                print(f"  the policy node never matched the bench's topics (waited "
                      f"{MATCH_S:g} s): no figures", flush=True)
                return {}
            time.sleep(0.05)
        print(f"  {task.task_id}: matched; warming up", flush=True)
        e = task.episode
        rng = np.random.default_rng(0)
        msg = GoalObservation()
        sequence = 1
        per_rate = {}
        for rate in [0.0, *rates]:  # 0: a warm-up, each step waiting for its answer
            period = 1.0 / rate if rate else 1.0
            sent_at: dict[int, float] = {}
            stopped = False
            tick = time.perf_counter()
            last_answer = tick
            for _ in range(steps if rate else 100):
                msg.sequence = sequence
                msg.stamp = node.get_clock().now().to_msg()
                msg.observation = rng.normal(0, 0.3, e.obs_dim).astype(np.float32).tolist()
                msg.achieved_goal = rng.normal(0, 0.3, e.goal_dim).astype(np.float32).tolist()
                msg.desired_goal = rng.normal(0, 0.3, e.goal_dim).astype(np.float32).tolist()
                sent_at[sequence] = time.perf_counter()
                pub.publish(msg)
                with arrived:
                    if arrived.wait_for(lambda: sequence in answers, timeout=period):
                        last_answer = time.perf_counter()
                sequence += 1
                now = time.perf_counter()
                if now - last_answer > STALL_S or time.monotonic() > deadline:
                    stopped = True
                    break
                if rate:
                    tick += period
                    time.sleep(max(0.0, tick - time.perf_counter()))
            with arrived:  # the late answers of the last steps, briefly
                arrived.wait_for(lambda: sequence - 1 in answers, timeout=0.5)
                trips = np.array([(answers[s] - t) for s, t in sent_at.items()
                                  if s in answers]) * 1e6
            if stopped:
                print(f"  answers stopped at {rate:g} Hz after {len(sent_at)} observations "
                      f"({len(trips)} answered)", flush=True)
            if rate or stopped:
                per_rate[rate] = {
                    "observations": len(sent_at), "answered": len(trips) / len(sent_at),
                    "in_time": float(np.sum(trips <= period * 1e6)) / steps,
                    "answers_stopped": stopped,
                    "round_trip_p50_us": float(np.percentile(trips, 50)) if len(trips) else None,
                    "round_trip_p99_us": float(np.percentile(trips, 99)) if len(trips) else None}
            if stopped:
                break
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        context.try_shutdown()
    return per_rate


def policy_nodes_on_domain(wait_s: float = 2.0) -> list[str]:
    """The nodes named policy_node on this domain (any namespace), after wait_s of discovery."""
    import rclpy

    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("bench_policy_probe", context=context)
    try:
        end = time.monotonic() + wait_s
        found = []
        while time.monotonic() < end:
            found = [f"{ns.rstrip('/')}/{name}" for name, ns in
                     node.get_node_names_and_namespaces() if name == "policy_node"]
            time.sleep(0.1)
        return found
    finally:
        node.destroy_node()
        context.try_shutdown()


def stop_group(proc: subprocess.Popen) -> None:
    """The node's whole process group (ros2 run and the node under it): SIGINT, then SIGKILL."""
    for sig, wait_s in ((signal.SIGINT, 15.0), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait_s)
            return
        except subprocess.TimeoutExpired:
            continue


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rates", type=float, nargs="+", default=[25, 50, 100, 200, 500, 1000])
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--max-seconds", type=float, default=600.0,
                    help="the whole bench ends within about this (default: %(default)s)")
    ap.add_argument("--out", default="bench/results/policy_node.json")
    args = ap.parse_args()
    # A SIGTERM (a timeout around the bench) runs the clean-up below like Ctrl-C does.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    others = policy_nodes_on_domain()
    if others:
        print(f"bench_policy_node: refused: {', '.join(others)} already on ROS domain "
              f"{os.environ.get('ROS_DOMAIN_ID', '0')}; its answers would mix with the "
              "bench's node's (stop it, or set BENCH_ROS_DOMAIN_ID)", file=sys.stderr)
        return 2
    deadline = time.monotonic() + args.max_seconds
    folder = tempfile.mkdtemp(prefix="bench_policy_node_")
    result = {"date": time.strftime("%Y-%m-%d"), "steps_per_rate": args.steps, "actors": {}}
    for task_id, task in ACTORS.items():
        path = export_default_actor(task, folder)
        log_path = os.path.join(folder, f"{task_id}.log")
        node = subprocess.Popen(
            ["ros2", "run", "cdp_policy_node", "policy_node", "--ros-args", "-p",
             f"policy_file:={path}", "-p", "autostart:=true", "-p", "watchdog_s:=0.0"],
            stdout=open(log_path, "w"), stderr=subprocess.STDOUT, start_new_session=True)
        try:
            per_rate = robot_side(task, args.rates, args.steps, deadline)
        finally:
            stop_group(node)
        log = open(log_path).read()
        found = re.search(r"p50 (\d+) us, p99 (\d+) us over (\d+)", log)
        held = [r for r, v in per_rate.items() if v["in_time"] >= 0.99]
        actor = {"file_kB": round(os.path.getsize(path) / 1e3, 1),
                 "node_latency_p50_us": int(found.group(1)) if found else None,
                 "node_latency_p99_us": int(found.group(2)) if found else None,
                 "highest_rate_held_hz": max(held) if held else 0.0,
                 "rates": {str(k): v for k, v in per_rate.items()}}
        result["actors"][task_id] = actor
        print(f"{task_id}: file {actor['file_kB']} kB; node latency p50 "
              f"{actor['node_latency_p50_us']} us, p99 {actor['node_latency_p99_us']} us; "
              f"highest rate held (99% of commands within the period): "
              f"{actor['highest_rate_held_hz']:g} Hz")
        for rate, v in per_rate.items():
            trip = (f"round trip p50 {v['round_trip_p50_us']:.0f} us, p99 "
                    f"{v['round_trip_p99_us']:.0f} us" if v["round_trip_p50_us"] is not None
                    else "no round trip")
            print(f"  {rate:7g} Hz: {100 * v['in_time']:5.1f}% in time, "
                  f"{100 * v['answered']:5.1f}% answered, {trip}"
                  + (" (answers stopped)" if v["answers_stopped"] else ""))
    write_result(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
