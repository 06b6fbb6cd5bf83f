"""Measure a task's plausible observation and goal magnitudes and print them as config.

    python -m cdp_core.calibrate ENV_ID [--episodes N] [--margin M] [--env-kwargs JSON]

Runs N episodes under uniformly random actions, takes the largest |observation| and |goal|
seen, multiplies them by the margin (what a trained policy reaches beyond random play, and
no simulator step produces 1e30) and prints the env node's task.* lines for the run's config.
The replay node and the learner refuse an episode beyond these bounds.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def measure(env_id: str, episodes: int = 10, env_kwargs: dict | None = None,
            seed: int = 0) -> tuple[float, float]:
    """(largest |observation|, largest |goal|) over `episodes` random-action episodes."""
    from .envs import make_env

    env = make_env(env_id, seed=seed, env_kwargs=env_kwargs)
    top_obs = top_goal = 0.0
    try:
        for _ in range(episodes):
            obs, _ = env.reset()
            for _ in range(int(env.spec.max_episode_steps)):
                top_obs = max(top_obs, float(np.abs(obs["observation"]).max()))
                top_goal = max(top_goal, float(np.abs(obs["achieved_goal"]).max()),
                               float(np.abs(obs["desired_goal"]).max()))
                obs, *_ = env.step(env.action_space.sample())
    finally:
        env.close()
    return top_obs, top_goal


def snippet(env_id: str, top_obs: float, top_goal: float, margin: float, episodes: int) -> str:
    def bound(x: float) -> float:
        return float(f"{max(x, 1e-3) * margin:.2g}")  # two digits: a stated bound, not a fit

    return (f"# {env_id}: |observation| <= {top_obs:.3g}, |goal| <= {top_goal:.3g} over "
            f"{episodes} random-action episodes; bounds x{margin:g}\n"
            "env_node:\n  ros__parameters:\n"
            f"    task.max_abs_observation: {bound(top_obs)}\n"
            f"    task.max_abs_goal: {bound(top_goal)}\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("env_id")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--margin", type=float, default=10.0)
    ap.add_argument("--env-kwargs", default="", help="gym.make keyword arguments, JSON")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.episodes < 1 or not args.margin >= 1:
        ap.error("--episodes must be >= 1 and --margin >= 1")
    try:
        kwargs = json.loads(args.env_kwargs) if args.env_kwargs else None
        top_obs, top_goal = measure(args.env_id, args.episodes, kwargs, args.seed)
    except (ValueError, json.JSONDecodeError) as err:
        print(f"calibrate: {err}", file=sys.stderr)
        return 2
    print(snippet(args.env_id, top_obs, top_goal, args.margin, args.episodes), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
