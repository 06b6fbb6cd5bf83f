"""Conversions between cdp_msgs messages and the core's numpy types, plus the stack's QoS.

Arrays go in and out through the buffer protocol (array.array from the numpy bytes, and
np.frombuffer on the way back), never element by element.
"""
from __future__ import annotations

import array

import numpy as np
from cdp_msgs.srv import SampleBatch
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from cdp_core.episode import EpisodeAdmission, EpisodeArrays, episode_from_flat
from cdp_core.her import HerSettings
from cdp_core.policy import PolicySnapshot
from cdp_core.replay import Batch
from cdp_core.spec import EpisodeSpec

# Episodes: reliable and deep, so a burst from many envs loses nothing.
EPISODE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2000,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
# What the replay node and the learner subscribe episodes with: KEEP_ALL, so that a flood from
# another writer never pushes a genuine episode out of the subscription's queue before its
# callback took it (with KEEP_LAST the oldest queued sample is dropped, and a reliable
# writer's sample that was queued counts as delivered). A full queue makes every writer wait
# and resend instead: a flood costs time, never an episode.
EPISODE_SUBSCRIPTION_QOS = QoSProfile(history=HistoryPolicy.KEEP_ALL,
                                      reliability=ReliabilityPolicy.RELIABLE,
                                      durability=DurabilityPolicy.VOLATILE)
# Policy: the newest one matters; late-joining env nodes get it at once.
POLICY_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Test results and statistics: small, reliable.
REPORT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
# The learner's test results subscription: KEEP_ALL for the reason episodes are.
REPORT_SUBSCRIPTION_QOS = QoSProfile(history=HistoryPolicy.KEEP_ALL,
                                     reliability=ReliabilityPolicy.RELIABLE,
                                     durability=DurabilityPolicy.VOLATILE)


def f32(values: np.ndarray) -> array.array:
    """A float32[] field value from any numeric array (one bulk copy)."""
    out = array.array("f")
    out.frombytes(np.ascontiguousarray(values, dtype=np.float32).tobytes())
    return out


def u32(values: np.ndarray) -> array.array:
    out = array.array("I")
    out.frombytes(np.ascontiguousarray(values, dtype=np.uint32).tobytes())
    return out


def read_f32(field) -> np.ndarray:
    """A read-only numpy view of a float32[] field."""
    return np.frombuffer(field, dtype=np.float32) if len(field) else np.zeros(0, np.float32)


def fill_episode_msg(msg, spec: EpisodeSpec, episode: EpisodeArrays, source: str,
                     sequence: int, policy_version: int, incarnation: int = 0):
    msg.source = source
    msg.incarnation = int(incarnation)
    msg.sequence = sequence
    msg.policy_version = policy_version
    msg.env_id = spec.env_id
    msg.horizon = spec.horizon
    msg.obs_dim, msg.goal_dim, msg.action_dim = spec.obs_dim, spec.goal_dim, spec.action_dim
    msg.observations = f32(episode.observations)
    msg.achieved_goals = f32(episode.achieved_goals)
    msg.desired_goals = f32(episode.desired_goals)
    msg.actions = f32(episode.actions)
    msg.is_success = episode.is_success.astype(bool).tolist()
    return msg


def episode_fields(msg) -> dict:
    """An Episode message's content as episode_from_flat's keyword arguments (views)."""
    return dict(
        env_id=msg.env_id, horizon=msg.horizon, obs_dim=msg.obs_dim,
        goal_dim=msg.goal_dim, action_dim=msg.action_dim,
        observations=read_f32(msg.observations), achieved_goals=read_f32(msg.achieved_goals),
        desired_goals=read_f32(msg.desired_goals), actions=read_f32(msg.actions),
        is_success=list(msg.is_success))


def episode_from_msg(msg, spec: EpisodeSpec) -> EpisodeArrays:
    """Validated EpisodeArrays, or EpisodeRejected with the reason."""
    return episode_from_flat(spec, **episode_fields(msg))


def admit_episode_msg(admission: EpisodeAdmission, msg) -> tuple[EpisodeArrays, str]:
    """EpisodeAdmission.admit for an Episode message."""
    return admission.admit(msg.source, msg.incarnation, msg.sequence, **episode_fields(msg))


def fill_policy_msg(msg, snapshot: PolicySnapshot, test_epoch: int = -1, incarnation: int = 0,
                    sequence: int = 0):
    msg.version = int(snapshot.version)
    msg.incarnation = int(incarnation)
    msg.sequence = int(sequence)
    msg.env_id = snapshot.env_id
    msg.test_epoch = int(test_epoch)
    msg.layer_sizes = u32(np.asarray(snapshot.layer_sizes))
    msg.weights = f32(snapshot.weights)
    msg.activation = snapshot.activation
    msg.layer_norm = bool(snapshot.layer_norm)
    msg.obs_mean, msg.obs_std = f32(snapshot.obs_mean), f32(snapshot.obs_std)
    msg.goal_mean, msg.goal_std = f32(snapshot.goal_mean), f32(snapshot.goal_std)
    msg.clip_obs = float(snapshot.clip_obs)
    msg.max_action = float(snapshot.max_action)
    return msg


def snapshot_from_msg(msg) -> PolicySnapshot:
    """A validated PolicySnapshot (ValueError with the reason otherwise)."""
    snapshot = PolicySnapshot(
        version=int(msg.version), env_id=msg.env_id,
        layer_sizes=[int(x) for x in msg.layer_sizes],
        weights=read_f32(msg.weights).copy(),
        obs_mean=read_f32(msg.obs_mean).copy(), obs_std=read_f32(msg.obs_std).copy(),
        goal_mean=read_f32(msg.goal_mean).copy(), goal_std=read_f32(msg.goal_std).copy(),
        clip_obs=float(msg.clip_obs), max_action=float(msg.max_action),
        activation=msg.activation, layer_norm=bool(msg.layer_norm))
    snapshot.validate()
    return snapshot


def fill_from_report(msg, report):
    """msg (a RefitDensity answer, a DensityStats) with every field a refit's RefitReport
    (cdp_core.samplers) has under the same name, except success and message."""
    for name in msg.get_fields_and_field_types():
        if name not in ("success", "message") and hasattr(report, name):
            setattr(msg, name, getattr(report, name))
    return msg


def fill_refusal(response, reason: str, episodes: int, transitions: int):
    """A refused request's answer (any of the replay node's services): success false with
    the reason, nothing served or updated, and the buffer's size."""
    response.success, response.message = False, reason
    for field, value in (("batch_size", 0), ("updated", 0), ("episodes_stored", episodes),
                         ("stored_episodes", episodes), ("stored_transitions", transitions)):
        if hasattr(response, field):
            setattr(response, field, value)
    return response


def sample_request(batch_size: int, her: HerSettings, n_step: int = 1):
    """A SampleBatch request for batch_size transitions (each with its next n_step - 1
    steps) from a learner with these HER settings (unsigned: MessageAuth.sign stamps and
    signs it)."""
    return SampleBatch.Request(batch_size=int(batch_size), replay_strategy=her.replay_strategy,
                               replay_k=int(her.replay_k), n_step=int(n_step))


def fill_sample_response(response, spec: EpisodeSpec, batch: Batch, episodes_stored: int):
    """A successful SampleBatch answer from a core Batch."""
    response.success, response.message = True, ""
    response.obs_dim, response.goal_dim = spec.obs_dim, spec.goal_dim
    response.action_dim = spec.action_dim
    response.episodes_stored = int(episodes_stored)
    response.batch_size = len(batch.r)
    response.o, response.g, response.u = f32(batch.o), f32(batch.g), f32(batch.u)
    response.o2, response.r = f32(batch.o2), f32(batch.r)
    response.trajectory_indices, response.time_indices = u32(batch.slots), u32(batch.t)
    if batch.weights is not None:
        response.weights = f32(batch.weights)
    if batch.later_o is not None:
        response.later_o, response.later_r = f32(batch.later_o), f32(batch.later_r)
    if batch.extras:
        response.extra_names = list(batch.extras)
        response.extra_values = f32(np.concatenate([np.asarray(v, np.float32).reshape(-1)
                                                    for v in batch.extras.values()]))
    return response


def batch_from_response(response, spec: EpisodeSpec, n_step: int = 1) -> Batch:
    """The core Batch of a successful SampleBatch answer to a request for n_step (views, no
    copies), or ValueError with the reason it cannot be trained on: wrong task dimensions,
    arrays of the wrong length, NaN or Inf, negative importance weights."""
    n = response.batch_size
    if n == 0:
        raise ValueError("empty batch")
    dims = (response.obs_dim, response.goal_dim, response.action_dim)
    if dims != (spec.obs_dim, spec.goal_dim, spec.action_dim):
        raise ValueError(f"dimensions {dims} are not the task's "
                         f"{(spec.obs_dim, spec.goal_dim, spec.action_dim)}")
    k = n_step - 1
    expected = {"o": n * spec.obs_dim, "o2": n * spec.obs_dim, "g": n * spec.goal_dim,
                "u": n * spec.action_dim, "r": n, "trajectory_indices": n, "time_indices": n,
                "later_o": n * k * spec.obs_dim, "later_r": n * k}
    for name, length in expected.items():
        if len(getattr(response, name)) != length:
            raise ValueError(f"{name} has {len(getattr(response, name))} values, "
                             f"expected {length}")
    if len(response.weights) not in (0, n):
        raise ValueError(f"weights has {len(response.weights)} values, expected 0 or {n}")
    names = list(response.extra_names)
    if len(set(names)) != len(names) or not all(names):
        raise ValueError(f"extra_names must be distinct and non-empty, not {names}")
    if len(response.extra_values) != len(names) * n:
        raise ValueError(f"extra_values has {len(response.extra_values)} values, expected "
                         f"{len(names)} x {n} for extra_names {names}")
    arrays = {name: read_f32(getattr(response, name))
              for name in ("o", "o2", "g", "u", "r", "weights", "extra_values", "later_o",
                           "later_r")}
    for name, values in arrays.items():
        if not np.isfinite(values).all():
            raise ValueError(f"{name} contains NaN or Inf")
    if (arrays["weights"] < 0).any():
        raise ValueError("weights contains negative values")
    return Batch(
        o=arrays["o"].reshape(n, spec.obs_dim), g=arrays["g"].reshape(n, spec.goal_dim),
        u=arrays["u"].reshape(n, spec.action_dim), o2=arrays["o2"].reshape(n, spec.obs_dim),
        r=arrays["r"], slots=np.frombuffer(response.trajectory_indices, np.uint32),
        t=np.frombuffer(response.time_indices, np.uint32),
        weights=arrays["weights"] if len(arrays["weights"]) else None,
        extras={name: arrays["extra_values"][i * n:(i + 1) * n] for i, name in enumerate(names)},
        later_o=arrays["later_o"].reshape(n, k, spec.obs_dim) if k else None,
        later_r=arrays["later_r"].reshape(n, k) if k else None)
