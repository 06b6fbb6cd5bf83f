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


def robot_side(task: TaskSpec, rates: list[float], steps: int) -> dict:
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

    node.create_subscription(PolicyCommand, COMMAND_TOPIC, on_command, CONTROL_QOS)
    pub = node.create_publisher(GoalObservation, OBSERVATION_TOPIC, CONTROL_QOS)
    while pub.get_subscription_count() == 0 or node.count_publishers(COMMAND_TOPIC) == 0:
        time.sleep(0.05)
    e = task.episode
    rng = np.random.default_rng(0)
    msg = GoalObservation()
    sequence = 1
    per_rate = {}
    for rate in [0.0, *rates]:  # 0: a warm-up as fast as answers come
        period = 1.0 / rate if rate else 1.0
        trips, in_time = [], 0
        tick = time.perf_counter()
        for _ in range(steps if rate else 100):
            msg.sequence = sequence
            msg.stamp = node.get_clock().now().to_msg()
            msg.observation = rng.normal(0, 0.3, e.obs_dim).astype(np.float32).tolist()
            msg.achieved_goal = rng.normal(0, 0.3, e.goal_dim).astype(np.float32).tolist()
            msg.desired_goal = rng.normal(0, 0.3, e.goal_dim).astype(np.float32).tolist()
            sent = time.perf_counter()
            pub.publish(msg)
            with arrived:
                arrived.wait_for(lambda: sequence in answers, timeout=max(period, 1.0))
                got = answers.get(sequence)
            if got is not None:
                trips.append((got - sent) * 1e6)
                in_time += (got - sent) <= period
            sequence += 1
            if rate:
                tick += period
                time.sleep(max(0.0, tick - time.perf_counter()))
        if rate:
            per_rate[rate] = {"in_time": in_time / steps,
                              "round_trip_p50_us": float(np.percentile(trips, 50)),
                              "round_trip_p99_us": float(np.percentile(trips, 99))}
    executor.shutdown(timeout_sec=1.0)
    node.destroy_node()
    context.try_shutdown()
    return per_rate


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rates", type=float, nargs="+", default=[25, 50, 100, 200, 500, 1000])
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--out", default="bench/results/policy_node.json")
    args = ap.parse_args()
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
            per_rate = robot_side(task, args.rates, args.steps)
        finally:
            node.send_signal(signal.SIGINT)
            node.wait(timeout=30)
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
            print(f"  {rate:7g} Hz: {100 * v['in_time']:5.1f}% in time, round trip p50 "
                  f"{v['round_trip_p50_us']:.0f} us, p99 {v['round_trip_p99_us']:.0f} us")
    write_result(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
