"""The anchor, side by side: stable-baselines3 + sb3-contrib TQC+HER with rl-baselines3-zoo's
FetchPush hyperparameters, on this machine, against a run of the stack's best recipe.

    .venv/bin/python -m pip install -r bench/requirements-sb3.txt   # once; not the stack's
    scripts/bench.sh sb3 --wall-s 3600 --stack-run RUN_DIR [--out bench/results/sb3.json]

The zoo's FetchPush settings (hyperparams/tqc.yml): MultiInputPolicy, 3x512 networks, two
quantile critics (25 quantiles each, 2 dropped per net: TQC's defaults), batch 2048, one
gradient step per env step, gamma 0.95, learning rate 1e-3, tau 0.05, a 1M buffer, HER
'future' with 4 sampled goals, the entropy coefficient learned. TQC trains for --wall-s
seconds of wall-clock (or --steps env steps, whichever comes first) with torch on --threads
threads; every --eval-every env steps it runs --eval-episodes deterministic test episodes on
a test env of its own (their time is left out of its clock). Printed: its env steps per
second, its success curve, and against the stack's run (its progress.csv: success by env
steps and by wall-clock, test time included there, so the stack is not favoured): success at
equal env steps (the stack's last epoch at or below TQC's steps) and at equal wall-clock (the
stack's last epoch finished within TQC's seconds), and the stack's wall-clock to 90%.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

from cdp_core.training import read_csv
from cdp_tools.results import write_result


def zoo_tqc(env, seed: int):
    from sb3_contrib import TQC
    from stable_baselines3 import HerReplayBuffer

    return TQC("MultiInputPolicy", env, buffer_size=1_000_000, batch_size=2048, gamma=0.95,
               learning_rate=1e-3, tau=0.05, replay_buffer_class=HerReplayBuffer,
               replay_buffer_kwargs=dict(goal_selection_strategy="future", n_sampled_goal=4),
               policy_kwargs=dict(net_arch=[512, 512, 512], n_critics=2), seed=seed, verbose=0)


def success_rate(model, env, episodes: int) -> float:
    wins = 0
    for _ in range(episodes):
        obs, _ = env.reset()
        done = False
        info = {}
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        wins += float(info.get("is_success", 0.0))
    return wins / episodes


def stack_at(rows: list[dict], key: str, limit: float) -> tuple[float, float]:
    """(test success, env steps) of the stack's last epoch with rows[key] <= limit."""
    within = [r for r in rows if r[key] <= limit]
    if not within:
        return float("nan"), 0.0
    return within[-1]["test_success_rate"], within[-1]["env_steps"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="FetchPush-v4")
    parser.add_argument("--wall-s", type=float, default=3600.0)
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--eval-every", type=int, default=2000)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--stack-run", default="", help="a stack run folder (progress.csv)")
    parser.add_argument("--out", default="")
    args = parser.parse_args()
    try:
        import gymnasium as gym
        import gymnasium_robotics
        import sb3_contrib  # noqa: F401
        import torch
    except ImportError as err:
        print(f"bench_sb3: {err}; install the anchor's packages first: .venv/bin/python -m pip "
              "install -r bench/requirements-sb3.txt", file=sys.stderr)
        return 2
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(args.threads)
    gym.register_envs(gymnasium_robotics)
    env, test_env = gym.make(args.task), gym.make(args.task)
    test_env.reset(seed=args.seed + 1_000_003)
    model = zoo_tqc(env, args.seed)
    curve: list[dict] = []

    class Clock(BaseCallback):
        """Stops at the wall-clock budget; evaluates every eval_every steps off the clock."""

        def __init__(self):
            super().__init__()
            self.start = time.monotonic()
            self.paused = 0.0

        def train_seconds(self) -> float:
            return time.monotonic() - self.start - self.paused

        def _on_step(self) -> bool:
            if self.num_timesteps % args.eval_every == 0:
                t = time.monotonic()
                success = success_rate(model, test_env, args.eval_episodes)
                self.paused += time.monotonic() - t
                curve.append({"env_steps": self.num_timesteps, "wall_s": self.train_seconds(),
                              "test_success_rate": success})
                print(f"TQC+HER {self.num_timesteps} steps, {self.train_seconds():.0f} s: "
                      f"success {success:.2f}", flush=True)
            return self.train_seconds() < args.wall_s

    clock = Clock()
    model.learn(total_timesteps=args.steps, callback=clock)
    steps, wall = int(model.num_timesteps), clock.train_seconds()
    final = success_rate(model, test_env, max(args.eval_episodes, 50))
    result = {"task": args.task, "threads": args.threads, "seed": args.seed,
              "tqc": {"env_steps": steps, "wall_s": wall, "env_steps_per_s": steps / wall,
                      "final_success": final, "final_episodes": max(args.eval_episodes, 50),
                      "curve": curve}}
    print(f"TQC+HER (zoo settings): {steps} env steps in {wall:.0f} s, "
          f"{steps / wall:.1f} env steps/s, final success {final:.2f}")
    if args.stack_run:
        rows = read_csv(os.path.join(args.stack_run, "progress.csv"))
        at_steps = stack_at(rows, "env_steps", steps)
        at_wall = stack_at(rows, "wall_time_s", wall)
        reached = [r for r in rows if r["test_success_rate"] >= 0.9]
        stack = {"run": os.path.abspath(args.stack_run),
                 "env_steps_per_s": rows[-1]["env_steps"] / rows[-1]["wall_time_s"],
                 "success_at_equal_steps": at_steps[0], "steps_compared": at_steps[1],
                 "success_at_equal_wall": at_wall[0], "steps_at_equal_wall": at_wall[1],
                 "wall_s_to_90": reached[0]["wall_time_s"] if reached else float("nan")}
        result["stack"] = stack
        print(f"stack ({args.stack_run}): {stack['env_steps_per_s']:.1f} env steps/s "
              f"({stack['env_steps_per_s'] / (steps / wall):.1f}x TQC's); at TQC's {steps} steps "
              f"(its epoch at {at_steps[1]:.0f}) success {at_steps[0]:.2f} vs {final:.2f}; within "
              f"TQC's {wall:.0f} s it reached {at_wall[1]:.0f} steps and success "
              f"{at_wall[0]:.2f}; first 90% after {stack['wall_s_to_90']:.0f} s")
    if args.out:
        write_result(args.out, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
