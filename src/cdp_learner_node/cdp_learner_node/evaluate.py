"""Evaluate a checkpoint: N deterministic test episodes, the success rate, optionally a video.

    ros2 run cdp_learner_node evaluate CHECKPOINT [--episodes N] [--seed S]
        [--params RUN_DIR/params/env_node_0.yaml]
        [--video out.mp4] [--video-episodes K] [--fps F] [--size W H] [--bag DIR]

Loads a learner checkpoint (checkpoints/latest.pt or best.pt; torch.load with
weights_only=True), runs the env node's own rollout code (cdp_core.rollout.RolloutWorker)
with the same numpy actor, deterministic, on the task as the run made it (its env node's
task.* parameters: env_kwargs, success rule; read from --params, by default the params file
of the checkpoint's run folder), and prints the success rate at the last step. With --bag
the episodes are also written as a bag (TaskSpec, then Episodes from source "evaluate"):
demonstrations of a trained policy, to preload into a new run (all.preload). With --video the first K episodes are rendered offscreen by MuJoCo and
written as mp4 (or .gif). Rendering is offscreen and needs no display or GPU: OSMesa (Mesa's
software renderer; scripts/setup.sh provides Debian's libosmesa6) where it loads, else EGL;
an exported MUJOCO_GL overrides the choice.
"""
from __future__ import annotations

import argparse
import os
import sys


def offscreen_backend() -> str:
    """osmesa (software, needs no GPU or display) where libOSMesa loads, else egl."""
    import ctypes

    try:
        ctypes.CDLL("libOSMesa.so.8")
        return "osmesa"
    except OSError:
        return "egl"


def set_render_size(env, width: int, height: int) -> bool:
    """Size the offscreen frames. Fetch and Hand envs render through their own
    mujoco_renderer; a maze env renders through the MuJoCo robot env it wraps (PointMaze's
    point_env, AntMaze's ant_env), found among its attributes. False: none found."""
    import gymnasium as gym

    base = env.unwrapped
    for target in [base, *(v for v in vars(base).values() if isinstance(v, gym.Env))]:
        renderer = getattr(target, "mujoco_renderer", None)
        if renderer is not None:
            target.width, target.height = width, height
            renderer.width, renderer.height = width, height
            return True
    return False


def task_config_of(params: str | None, checkpoint: str):
    """(the TaskConfig of an env node's params file, its path); the default file is the
    run's own (RUN_DIR/params/env_node_0.yaml beside RUN_DIR/checkpoints/); none: defaults."""
    import yaml

    from cdp_core.config import TaskConfig

    if params is None:
        run_dir = os.path.dirname(os.path.dirname(os.path.abspath(checkpoint)))
        params = os.path.join(run_dir, "params", "env_node_0.yaml")
        if not os.path.exists(params):
            return TaskConfig(), ""
    with open(params) as f:
        sections = yaml.safe_load(f) or {}
    values = {}
    for section in sections.values():
        for key, value in (section or {}).get("ros__parameters", {}).items():
            if key.startswith("task."):
                values[key[len("task."):]] = value
    return TaskConfig(**values), params


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="evaluate a CDP learner checkpoint")
    ap.add_argument("checkpoint")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=12345)
    ap.add_argument("--video", default=None, help="write rendered episodes to this file")
    ap.add_argument("--video-episodes", type=int, default=1)
    ap.add_argument("--fps", type=int, default=25)
    ap.add_argument("--size", type=int, nargs=2, default=(480, 480), metavar=("W", "H"))
    ap.add_argument("--bag", default=None,
                    help="also write the episodes to this new bag folder (demonstrations)")
    ap.add_argument("--params", default=None,
                    help="an env node's params file, for the task's env_kwargs and success "
                         "rule (default: RUN_DIR/params/env_node_0.yaml of the checkpoint's "
                         "run, where it exists)")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        print("evaluate: --episodes must be >= 1", file=sys.stderr)
        return 2
    if args.video and "MUJOCO_GL" not in os.environ and "DISPLAY" not in os.environ:
        os.environ["MUJOCO_GL"] = offscreen_backend()  # before mujoco is imported

    import numpy as np

    from cdp_core.export import ExportError, checkpoint_policy, load_checkpoint
    from cdp_core.policy import actor_for_task
    from cdp_core.rollout import RolloutWorker

    try:
        state = load_checkpoint(args.checkpoint)
        snapshot, _ = checkpoint_policy(state)
    except ExportError as err:
        print(f"evaluate: cannot use {args.checkpoint}: {err}", file=sys.stderr)
        return 1
    env_id = state["env_id"]
    try:
        task_config, params = task_config_of(args.params, args.checkpoint)
    except (OSError, ValueError, TypeError) as err:
        print(f"evaluate: cannot use the params file: {err}", file=sys.stderr)
        return 1
    if params:
        print(f"task parameters from {params}")
    render = args.video is not None
    worker = RolloutWorker(env_id, 1, args.seed, 0.0, 0.0, task_config=task_config,
                           render_mode="rgb_array" if render else None)
    env = worker.envs[0]
    if render and not set_render_size(env, *args.size):
        print(f"evaluate: {env_id} has no MuJoCo renderer to size; frames keep its default size",
              file=sys.stderr)
    try:  # the env node's numpy actor, as the run acted
        actor = actor_for_task(snapshot, worker.spec)
    except ValueError as err:
        print(f"evaluate: the checkpoint cannot act in this task: {err}", file=sys.stderr)
        worker.close()
        return 1

    recorder = None
    if args.bag:
        from cdp_bridge.bag import (STANDALONE_EPISODE_TOPIC, STANDALONE_TASK_TOPIC,
                                    EpisodeRecorder)
        from cdp_bridge.convert import fill_episode_msg
        from cdp_core.bag import SPLIT_BYTES, BagError
        from cdp_msgs.msg import Episode

        try:
            recorder = EpisodeRecorder(args.bag, SPLIT_BYTES, STANDALONE_EPISODE_TOPIC,
                                       worker.task, STANDALONE_TASK_TOPIC, new_only=True)
        except BagError as err:
            print(f"evaluate: {err}", file=sys.stderr)
            return 1
    frames, successes, returns = [], [], []
    for episode in range(args.episodes):
        filming = render and episode < args.video_episodes
        batch = worker.collect(actor, explore=False,
                               after_step=(lambda: frames.append(env.render())) if filming
                               else None)
        successes.append(bool(batch.final_success[0]))
        returns.append(float(batch.returns[0]))
        if recorder is not None:
            recorder.write(fill_episode_msg(Episode(), worker.spec, batch.episode(0),
                                            "evaluate", episode, int(state["version"])))
    worker.close()
    if recorder is not None:
        recorder.close()
        print(f"wrote {args.episodes} episodes to {args.bag}")
    rate = float(np.mean(successes))
    print(f"{env_id}: checkpoint epoch {state['epoch']} (policy version {state['version']}): "
          f"success rate {rate:.3f} over {args.episodes} episodes, mean return "
          f"{np.mean(returns):.1f}")
    if render:
        import imageio.v2 as imageio

        os.makedirs(os.path.dirname(os.path.abspath(args.video)), exist_ok=True)
        if args.video.endswith(".gif"):
            imageio.mimsave(args.video, frames, duration=1.0 / args.fps)
        else:
            imageio.mimsave(args.video, frames, fps=args.fps, macro_block_size=1)
        print(f"wrote {len(frames)} frames to {args.video} (MUJOCO_GL={os.environ.get('MUJOCO_GL', 'default')})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
