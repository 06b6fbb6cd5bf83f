"""Bags of episodes to and from plain arrays, for people who train with other tools.

    python -m cdp_tools.bag export BAG OUT.npz      every Episode of a bag as arrays
    python -m cdp_tools.bag import IN.npz BAG       arrays from elsewhere as a bag to preload

The npz holds, for N episodes of horizon T (float32 unless said):
  observations (N, T+1, obs_dim), achieved_goals (N, T+1, goal_dim),
  desired_goals (N, T, goal_dim), actions (N, T, action_dim), is_success (N, T) bool,
  source (N,) str, incarnation (N,) uint64, sequence (N,) uint64, policy_version (N,) int64,
  env_id () str, and task_spec () str: the bag's TaskSpec as JSON (cdp_core.spec.TaskSpec
  .as_dict) when the bag holds one (a recording does), else absent.
import needs the five arrays and env_id (or --env-id); the rest is optional (source
'import', incarnation 0 and sequence 0..N-1, policy_version -1 by default). Each episode is
admitted by the rules a preload applies (the task's dimensions and bounds, from the npz's
task_spec or the registered task; finite values; no key twice): the refused ones are left
out of the bag, listed by kind, and import exits with 1.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from cdp_core.bag import SPLIT_BYTES, BagError, read_messages
from cdp_core.spec import TaskSpec as TaskSpecType
ARRAYS = ("observations", "achieved_goals", "desired_goals", "actions", "is_success")


class ConvertError(ValueError):
    """Input that cannot be converted; the message says why."""


def export_bag(bag: str, out: str) -> int:
    """Write the bag's episodes to `out` (npz); returns how many."""
    from rclpy.serialization import deserialize_message

    from cdp_bridge.bag import EPISODE_TYPE, TASK_TYPE
    from cdp_bridge.convert import read_f32
    from cdp_bridge.task import task_from_msg
    from cdp_msgs.msg import Episode, TaskSpec

    columns: dict[str, list] = {k: [] for k in ARRAYS + ("source", "incarnation", "sequence",
                                                         "policy_version")}
    shape = task = None
    for _topic, type_name, data, _time in read_messages(bag):
        if type_name == TASK_TYPE and task is None:
            task = task_from_msg(deserialize_message(data, TaskSpec))
            continue
        if type_name != EPISODE_TYPE:
            continue
        msg = deserialize_message(data, Episode)
        this = (msg.env_id, msg.horizon, msg.obs_dim, msg.goal_dim, msg.action_dim)
        if shape is None:
            shape = this
        elif this != shape:
            raise ConvertError(f"{bag} mixes tasks or shapes: episode {msg.sequence} of "
                               f"{msg.source!r} is {this}, the first was {shape}")
        env_id, T, obs, goal, act = shape
        try:
            columns["observations"].append(read_f32(msg.observations).reshape(T + 1, obs))
            columns["achieved_goals"].append(read_f32(msg.achieved_goals).reshape(T + 1, goal))
            columns["desired_goals"].append(read_f32(msg.desired_goals).reshape(T, goal))
            columns["actions"].append(read_f32(msg.actions).reshape(T, act))
            columns["is_success"].append(np.asarray(msg.is_success, bool).reshape(T))
        except ValueError as err:
            raise ConvertError(f"episode {msg.sequence} of {msg.source!r} does not have the "
                               f"sizes it states: {err}") from None
        columns["source"].append(msg.source)
        columns["incarnation"].append(msg.incarnation)
        columns["sequence"].append(msg.sequence)
        columns["policy_version"].append(msg.policy_version)
    if shape is None:
        raise ConvertError(f"{bag} holds no cdp_msgs/msg/Episode")
    arrays = {k: np.stack(columns[k]) for k in ARRAYS}
    arrays["source"] = np.asarray(columns["source"], str)
    arrays["incarnation"] = np.asarray(columns["incarnation"], np.uint64)
    arrays["sequence"] = np.asarray(columns["sequence"], np.uint64)
    arrays["policy_version"] = np.asarray(columns["policy_version"], np.int64)
    arrays["env_id"] = np.asarray(shape[0])
    if task is not None:
        arrays["task_spec"] = np.asarray(json.dumps(task.as_dict()))
    np.savez_compressed(out, **arrays)
    return len(arrays["sequence"])


def _load(path: str) -> dict:
    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except (OSError, ValueError) as err:  # missing, not an npz, or object arrays
        raise ConvertError(f"cannot read {path} as npz: {err}") from None


def task_for_import(env_id: str, task_spec: TaskSpecType | None):
    """The task whose rules an import's episodes must meet: the npz's own TaskSpec, else the
    registered gymnasium task's (its bounds, as an env node announces them)."""
    if task_spec is not None:
        return task_spec
    from cdp_core.envs import make_env, task_of

    try:
        env = make_env(env_id)
    except Exception as err:  # gymnasium's errors for an unknown id vary
        raise ConvertError(f"{env_id!r} is no registered task and the npz holds no task_spec "
                           f"to check its episodes against ({err})") from None
    try:
        return task_of(env, env_id)
    finally:
        env.close()


def import_arrays(path: str, bag: str, env_id: str = "", source: str = "import"
                  ) -> tuple[int, str]:
    """Write the npz's episodes to a new bag (Episode messages, unsigned: a bag is the
    user's own input to preload), each admitted first by the rules a preload applies (the
    task's dimensions and bounds, finite values, no repeated key); returns how many were
    written and a summary of what was refused ('' when none)."""
    from cdp_bridge.bag import (PRELOAD_SOURCE_PREFIX, STANDALONE_EPISODE_TOPIC,
                                STANDALONE_TASK_TOPIC, EpisodeRecorder, PreloadReport)
    from cdp_bridge.convert import fill_episode_msg
    from cdp_core.episode import EpisodeAdmission, EpisodeRejected
    from cdp_core.spec import TaskSpec
    from cdp_msgs.msg import Episode

    data = _load(path)
    missing = [k for k in ARRAYS if k not in data]
    if missing:
        raise ConvertError(f"{path} lacks {', '.join(missing)} (it needs {', '.join(ARRAYS)})")
    env_id = env_id or (str(data["env_id"]) if "env_id" in data else "")
    if not env_id:
        raise ConvertError(f"{path} names no env_id: pass --env-id")
    o, ag, g, u, success = (data[k] for k in ARRAYS)
    if o.ndim != 3 or ag.ndim != 3 or g.ndim != 3 or u.ndim != 3 or success.ndim != 2:
        raise ConvertError("observations, achieved_goals, desired_goals and actions must be "
                           "(N, steps, dim), is_success (N, T)")
    n, T = u.shape[:2]
    want = {"observations": (n, T + 1), "achieved_goals": (n, T + 1), "desired_goals": (n, T),
            "is_success": (n, T)}
    for name, lead in want.items():
        if data[name].shape[:2] != lead:
            raise ConvertError(f"{name} is {data[name].shape}; with actions {u.shape} it must "
                               f"start {lead} (T+1 observations and achieved goals, T of the "
                               "rest)")
    if g.shape[2] != ag.shape[2]:
        raise ConvertError(f"desired goals have {g.shape[2]} values, achieved {ag.shape[2]}")
    for name in ("observations", "achieved_goals", "desired_goals", "actions"):
        if not np.issubdtype(data[name].dtype, np.number):
            raise ConvertError(f"{name} must be numbers, not {data[name].dtype}")
    extra = {k: data.get(k) for k in ("source", "incarnation", "sequence", "policy_version")}
    for k, v in extra.items():
        if v is not None and v.shape != (n,):
            raise ConvertError(f"{k} must have one value per episode ({n}), not {v.shape}")
    task = None
    if "task_spec" in data:
        try:
            task = TaskSpec.from_dict(json.loads(str(data["task_spec"])))
        except (ValueError, TypeError, KeyError) as err:
            raise ConvertError(f"task_spec is not a TaskSpec: {err!r}") from None
    task = task_for_import(env_id, task)
    if task.episode.env_id != env_id:
        raise ConvertError(f"task_spec is {task.episode.env_id!r}, env_id {env_id!r}")
    spec = task.episode
    admission = EpisodeAdmission(spec)
    refused = PreloadReport()
    written = 0
    bag_out = EpisodeRecorder(bag, SPLIT_BYTES, STANDALONE_EPISODE_TOPIC, task,
                              STANDALONE_TASK_TOPIC, new_only=True)
    try:
        for i in range(n):
            key = (str(extra["source"][i]) if extra["source"] is not None else source,
                   int(extra["incarnation"][i]) if extra["incarnation"] is not None else 0,
                   int(extra["sequence"][i]) if extra["sequence"] is not None else i)
            try:  # keyed as a preload keys it: its repeats are refused alike
                episode, _ = admission.admit(
                    PRELOAD_SOURCE_PREFIX + key[0], key[1], key[2], any_source=True,
                    env_id=env_id, horizon=T, obs_dim=o.shape[2], goal_dim=g.shape[2],
                    action_dim=u.shape[2], observations=np.ravel(o[i]),
                    achieved_goals=np.ravel(ag[i]), desired_goals=np.ravel(g[i]),
                    actions=np.ravel(u[i]), is_success=list(np.ravel(success[i])))
            except EpisodeRejected as err:
                refused.refuse(err.kind, f"episode {i}: {err}")
                continue
            bag_out.write(fill_episode_msg(
                Episode(), spec, episode, source=key[0], sequence=key[2],
                policy_version=(int(extra["policy_version"][i])
                                if extra["policy_version"] is not None else -1),
                incarnation=key[1]))
            written += 1
    finally:
        bag_out.close()
    summary = ""
    if refused.refused:
        summary = f"refused {sum(refused.refused.values())} of {n} episodes (" + "; ".join(
            f"{k} x {kind}, first: {refused.first_refusal[kind]}"
            for kind, k in refused.refused.most_common()) + ")"
    return written, summary


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cdp_tools.bag", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    verbs = parser.add_subparsers(dest="verb", required=True)
    p = verbs.add_parser("export", help="a bag's episodes as arrays (npz)")
    p.add_argument("bag")
    p.add_argument("out", help="the .npz to write")
    p = verbs.add_parser("import", help="arrays (npz) as a bag of episodes to preload")
    p.add_argument("npz")
    p.add_argument("bag", help="the bag folder to write (must not exist, or be empty)")
    p.add_argument("--env-id", default="", help="the task, where the npz names none")
    p.add_argument("--source", default="import",
                   help="the episodes' source, where the npz names none (default: import)")
    args = parser.parse_args(argv)
    try:
        if args.verb == "export":
            n = export_bag(args.bag, args.out)
            print(f"exported {n} episodes from {args.bag} to {args.out}")
        else:
            n, refused = import_arrays(args.npz, args.bag, args.env_id, args.source)
            print(f"imported {n} episodes from {args.npz} into {args.bag}")
            if refused:
                print(f"{refused}: a preload would refuse them too", file=sys.stderr)
                return 1
    except (BagError, ConvertError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
