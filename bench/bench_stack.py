"""Stack benchmark: measures, in one run on this machine,

1. env steps/s: the env node's rollout loop in-process, and a real env node process;
2. learner DDPG updates/s at batch 256 and 2048;
3. SampleBatch round trip p50/p99 against a real replay node;
4. the ratio of a full-stack epoch's wall time (real processes via scripts/run.sh) to an
   in-process loop of the same core components doing the same work (target <= 1.10);
5. where each core's time goes in a FetchPush-v4 stack epoch (cdp_tools.cpu_split: every
   node's CPU-seconds per epoch and wall / (all CPU-seconds / cores)), side by side for
   CORE_VARIANTS: the learner on 1 thread with gymnasium-robotics' own observation code
   (the config before 2026-12-13), 2 threads with OpenMP's spinning or passive waits, and
   the shipped config (2 threads, passive waits, the env nodes' indexed look-ups).

Usage: scripts/bench.sh [--quick]   (or, in the stack's environment: python bench/bench_stack.py)
Prints a table and writes bench/results/stack.json.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch

from cdp_core.agent import Agent, AgentConfig
from cdp_core.config import SharedConfig
from cdp_core.envs import make_env, spec_of
from cdp_core.her import HerSettings
from cdp_core.local import LocalStack
from cdp_core.policy import NumpyActor
from cdp_core.rollout import RolloutWorker
from cdp_core.stack import StackConfig
from cdp_core.training import read_csv
from cdp_tools.cpu_split import CpuSplit, summarise
from cdp_tools.runcmd import run_command

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

ENV_ID = "FetchPush-v4"
CONFIG = os.path.join(ROOT, "config", f"{ENV_ID}.yaml")


def bench_rollout_in_process(n_envs: int, batches: int) -> float:
    worker = RolloutWorker(ENV_ID, n_envs, seed=0)
    agent = Agent(worker.spec, AgentConfig())
    actor = NumpyActor(agent.snapshot(0))
    worker.collect(actor)
    start = time.perf_counter()
    for _ in range(batches):
        worker.collect(actor)
    steps = batches * n_envs * worker.spec.horizon
    return steps / (time.perf_counter() - start)


def bench_updates(batch_size: int, n: int) -> float:
    torch.set_num_threads(1)
    env = make_env(ENV_ID)
    s = spec_of(env, ENV_ID)
    agent = Agent(s, AgentConfig())
    rng = np.random.default_rng(0)
    batch = (rng.normal(size=(batch_size, s.obs_dim)).astype(np.float32),
             rng.normal(size=(batch_size, s.goal_dim)).astype(np.float32),
             rng.uniform(-1, 1, (batch_size, s.action_dim)).astype(np.float32),
             rng.normal(size=(batch_size, s.obs_dim)).astype(np.float32),
             -np.ones(batch_size, np.float32))
    agent.update(*batch)
    start = time.perf_counter()
    for _ in range(n):
        agent.update(*batch)
    return n / (time.perf_counter() - start)


def start_node(pkg, exe, *args, log):
    return subprocess.Popen(["ros2", "run", pkg, exe, "--ros-args", *args],
                            stdout=open(log, "w"), stderr=subprocess.STDOUT, cwd=ROOT)


def stop(proc):
    if proc.poll() is None:
        proc.send_signal(2)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def bench_ros(tmp: str, seconds: float) -> dict:
    import rclpy
    from cdp_msgs.msg import Episode
    from cdp_msgs.srv import SampleBatch
    from cdp_bridge.convert import EPISODE_QOS, fill_episode_msg, sample_request
    from cdp_bridge.nodeutil import BackgroundSpin, wait_future

    results = {}
    rclpy.init()
    node = rclpy.create_node("bench_client")
    counts = {"episodes": 0}
    node.create_subscription(Episode, "bench_episodes",
                             lambda m: counts.__setitem__("episodes", counts["episodes"] + 1),
                             EPISODE_QOS)
    pub = node.create_publisher(Episode, "episodes", EPISODE_QOS)
    client = node.create_client(SampleBatch, "sample_batch")
    spin = BackgroundSpin(node)
    env_proc = replay_proc = None
    try:
        # A real env node, random actions, free-running, into a topic only this bench reads.
        env_proc = start_node("cdp_env_node", "env_node", "-p", f"env_id:={ENV_ID}",
                              "-p", "n_envs:=8", "-p", "max_policy_lag:=-1",
                              "-p", "episode_subscribers:=[bench_client]", "-r", "episodes:=bench_episodes",
                              log=os.path.join(tmp, "env.log"))
        deadline = time.monotonic() + 120
        while counts["episodes"] < 16 and time.monotonic() < deadline:
            time.sleep(0.05)
        first, t0 = counts["episodes"], time.monotonic()
        time.sleep(seconds)
        got, elapsed = counts["episodes"] - first, time.monotonic() - t0
        results["env_node_steps_per_s"] = got * 50 / elapsed
        stop(env_proc)

        replay_proc = start_node("cdp_replay_node", "replay_node", "-p", f"env_id:={ENV_ID}",
                                 log=os.path.join(tmp, "replay.log"))
        assert client.wait_for_service(timeout_sec=60), "replay node did not start"
        while pub.get_subscription_count() == 0:
            time.sleep(0.05)
        worker = RolloutWorker(ENV_ID, 8, seed=1)
        for b in range(25):
            batch = worker.collect(None)
            for i in range(8):
                pub.publish(fill_episode_msg(Episode(), worker.spec, batch.episode(i), "bench",
                                             b * 8 + i, -1))
        for batch_size in (256, 2048):
            times = []
            for k in range(300):
                req = sample_request(batch_size, HerSettings.of(SharedConfig()))
                t = time.perf_counter()
                future = client.call_async(req)
                assert wait_future(future, 30)
                dt = time.perf_counter() - t
                if future.result().success and k >= 20:  # skip warm-up
                    times.append(dt)
            results[f"sample_{batch_size}_p50_ms"] = float(np.percentile(times, 50) * 1e3)
            results[f"sample_{batch_size}_p99_ms"] = float(np.percentile(times, 99) * 1e3)
    finally:
        for proc in (env_proc, replay_proc):
            if proc is not None:
                stop(proc)
        spin.stop()
        node.destroy_node()
        rclpy.shutdown()
    return results


def shape_sets(workers: int, n_envs: int, n_cycles: int, n_batches: int, batch_size: int,
               epochs: int, torch_threads: int = 1, indexed_lookups: bool = True) -> list[str]:
    """The --set overrides that give the FetchPush config a bench epoch's shape."""
    sets = {"run.workers": workers, "env_node.n_envs": n_envs, "learner_node.n_cycles": n_cycles,
            "learner_node.n_batches": n_batches, "learner_node.batch_size": batch_size,
            "learner_node.n_epochs": epochs, "learner_node.torch_threads": torch_threads,
            "env_node.indexed_lookups": str(indexed_lookups).lower()}
    return [f"{key}={value}" for key, value in sets.items()]


def in_process_epochs(tmp: str, test_episodes: int, **shape) -> list[float]:
    """The stack's work, sequentially in one process: the same config (StackConfig) and the
    same Trainer as the learner node, with cdp_core.local.LocalStack in place of the env and
    replay nodes."""
    config = StackConfig.load([CONFIG], shape_sets(**shape) + [
        f"learner_node.test_episodes={test_episodes}", "learner_node.tensorboard=false"],
        run_dir=os.path.join(tmp, "in_process"))
    stack = LocalStack(config)
    trainer = stack.trainer(logging.getLogger("bench"))
    try:
        trainer.run()
    finally:
        trainer.close()
        stack.close()
    return [r.epoch_time_s for r in stack.records]


def stack_epochs(tmp: str, name: str = "stack", env: dict | None = None,
                 **shape) -> tuple[list[dict], dict]:
    """The stack's progress.csv rows and its per-node CPU split (cpu_split.summarise)."""
    run_dir = os.path.join(tmp, name)
    cmd = run_command(ROOT, [CONFIG], run_dir, shape_sets(**shape))
    with CpuSplit(run_dir) as split:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=3600,
                             env={**os.environ, **(env or {})})
    if out.returncode != 0:
        raise RuntimeError(out.stdout + out.stderr)
    return read_csv(os.path.join(run_dir, "progress.csv")), summarise(split.epochs(), os.cpu_count())


# The settings compared in one run: (name, torch_threads, environment, env nodes' indexed
# look-ups). The first is the configuration before the learner used both cores.
CORE_VARIANTS = (("1 thread (before)", 1, {}, False),
                 ("2 threads, spinning waits", 2, {"OMP_WAIT_POLICY": "ACTIVE"}, False),
                 ("2 threads, passive waits", 2, {"OMP_WAIT_POLICY": "PASSIVE"}, False),
                 ("2 threads, passive waits, indexed look-ups (shipped)", 2,
                  {"OMP_WAIT_POLICY": "PASSIVE"}, True))


def core_split(tmp: str, quick: bool) -> list[dict]:
    shape = dict(workers=2, n_envs=8, n_cycles=3 if quick else 8, n_batches=40,
                 batch_size=2048, epochs=3 if quick else 4)
    out = []
    for k, (label, threads, env, indexed) in enumerate(CORE_VARIANTS):
        _, split = stack_epochs(tmp, **shape, torch_threads=threads, name=f"cores{k}", env=env,
                                indexed_lookups=indexed)
        out.append({"variant": label, "torch_threads": threads, **env,
                    "indexed_lookups": indexed, **split})
        print(f"{label}: {split['epoch_wall_s']:.1f} s/epoch, CPU-s "
              + ", ".join(f"{n} {c:.1f}" for n, c in split["cpu_s_per_epoch"].items())
              + f"; wall/(CPU/cores) {split['wall_to_cpu_per_core']:.2f}", flush=True)
    for row in out:
        row["speedup_vs_before"] = out[0]["epoch_wall_s"] / row["epoch_wall_s"]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (a smoke run)")
    args = ap.parse_args()
    q = args.quick
    results: dict = {"machine": f"{os.cpu_count()} cores", "env_id": ENV_ID}
    results["rollout_in_process_steps_per_s"] = bench_rollout_in_process(8, 2 if q else 6)
    results["updates_per_s_batch_256"] = bench_updates(256, 20 if q else 100)
    results["updates_per_s_batch_2048"] = bench_updates(2048, 5 if q else 20)
    with tempfile.TemporaryDirectory() as tmp:
        results.update(bench_ros(tmp, 3 if q else 10))
        # The FetchPush config's shape (2 workers x 8 envs, batch 2048), shorter epochs.
        shape = dict(workers=2, n_envs=8, n_cycles=3 if q else 10, n_batches=40,
                     batch_size=2048, epochs=3)
        rows, _ = stack_epochs(tmp, **shape)
        stack_times = [r["epoch_time_s"] for r in rows[1:]]  # epoch 0 includes start-up
        local_times = in_process_epochs(tmp, **shape, test_episodes=10)[1:]
        results["learner_threads"] = core_split(tmp, q)
    results["epoch_shape"] = shape
    results["stack_epoch_s"] = float(np.mean(stack_times))
    results["in_process_epoch_s"] = float(np.mean(local_times))
    results["stack_to_in_process_ratio"] = results["stack_epoch_s"] / results["in_process_epoch_s"]
    width = max(len(k) for k in results)
    for key, value in results.items():
        if key == "learner_threads":
            continue  # printed as it was measured
        text = f"{value:.3f}" if isinstance(value, float) else str(value)
        print(f"{key:<{width}}  {text}")
    os.makedirs(os.path.join(ROOT, "bench", "results"), exist_ok=True)
    with open(os.path.join(ROOT, "bench", "results", "stack.json"), "w") as f:
        json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
