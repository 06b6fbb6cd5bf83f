"""A trained actor as one self-contained file: ONNX (or TorchScript) with the observation
normalizers, their clipping and the action bound inside, and the task in its metadata.

The exported model is the PolicySnapshot the env nodes act with (cdp_core.policy), so every
learner the stack has exports the same way: a stochastic (SAC) actor's snapshot is already its
deterministic mean action. The graph, for raw inputs as the task gives them:

    o_n = clip((observation - obs_mean) / obs_std, -clip_obs, clip_obs)
    g_n = clip((desired_goal - goal_mean) / goal_std, -clip_obs, clip_obs)
    action = clip(max_action * tanh(MLP([o_n, g_n])), -max_action, max_action)
    action = hold_action where an input row is not finite (NaN or +-inf), unless exported
             without the guard (metadata policy.nonfinite_input: "hold" or "unguarded")

Without the guard a NaN input gives NaN actions (a NaN passes clip and tanh), and an infinite
one a finite, clipped action: a file's user checks the inputs itself then.

ONNX: inputs ``observation`` float32 [N, obs_dim] and ``desired_goal`` float32 [N, goal_dim],
output ``action`` float32 [N, action_dim]; metadata_props (strings) as METADATA_KEYS says.
TorchScript: ``forward(observation, desired_goal) -> action``, the same metadata as the extra
file ``cdp_policy.json``. Torch is needed to write a file, not to read one: onnxruntime alone
runs it (read_onnx_metadata reads the task back with onnxruntime or the onnx package).
"""
from __future__ import annotations

import json
import logging
import math
import os
import warnings
from dataclasses import dataclass

import numpy as np

from .policy import PolicySnapshot
from .spec import EpisodeSpec, TaskSpec

FORMAT = "cdp_policy/1"
"""The metadata's ``format``: which graph and metadata layout the file has (bumped on change)."""
INPUTS = ("observation", "desired_goal")
OUTPUT = "action"
TORCHSCRIPT_EXTRA_FILE = "cdp_policy.json"
ONNX_OPSET = 18
TOLERANCE = 1e-4
"""Largest action difference an exported file may have from the stack's numpy actor, in
units of the action: float32 rounding in other summation orders, which grows with the size of
the pre-activations (1e-6 to 1.2e-5 measured on the tests' actors); a wrong graph (a missing
clip, a swapped normalizer) differs by 1e-2 and more."""

METADATA_KEYS = {
    "format": "cdp_policy/1",
    "task.<field>": "every TaskSpec field, flat: task.episode.env_id, task.episode.obs_dim, "
                    "..., task.success.kind, ... (floats as Python repr; 'inf': no bound)",
    "policy.version": "the policy version the learner published this actor as",
    "policy.epoch": "the checkpoint's epoch",
    "policy.algorithm": "the learner (ddpg, td3, sac); the file holds its deterministic actor",
    "policy.layer_sizes": "the actor's layer sizes, comma separated (input first)",
    "policy.activation": "the hidden layers' activation",
    "policy.layer_norm": "'true' where each hidden layer has a LayerNorm",
    "policy.clip_obs": "normalized inputs are clipped to +-clip_obs",
    "policy.max_action": "actions lie within +-max_action",
    "policy.test_success": "the checkpoint's best test success rate (nan: none measured)",
    "policy.nonfinite_input": "'hold': a row of inputs with a NaN or inf gives hold_action "
                              "(the guard in the graph); 'unguarded': no guard, NaN in, NaN out",
    "policy.hold_action": "the guard's action, comma separated (action_dim values)",
}
"""What an exported file's metadata holds (docs/deploy.md shows it)."""


class ExportError(ValueError):
    """A checkpoint or snapshot that cannot be exported, with the reason."""


@dataclass(frozen=True)
class PolicyInfo:
    """What travels with an exported actor besides its weights."""

    task: TaskSpec
    version: int
    epoch: int
    algorithm: str
    test_success: float = math.nan
    nonfinite_guard: bool = True
    """The graph maps a non-finite input row to hold_action (a NaN would else come out)."""
    hold_action: tuple[float, ...] = ()
    """The guard's action: action_dim values within the bound; () zeros (a Fetch arm holds
    still)."""

    def hold(self) -> np.ndarray:
        """The guard's action, checked against the task (ExportError when it does not fit)."""
        e = self.task.episode
        values = np.asarray(self.hold_action or [0.0], np.float32).reshape(-1)
        if values.size == 1:
            values = np.repeat(values, e.action_dim)
        if values.shape != (e.action_dim,):
            raise ExportError(f"the hold action has {values.size} values; the task's actions "
                              f"have {e.action_dim}")
        if not (np.isfinite(values).all() and np.abs(values).max() <= e.max_abs_action):
            raise ExportError(f"the hold action must be finite and within "
                              f"+-{e.max_abs_action:g}, not {values.tolist()}")
        return values


def metadata(snapshot: PolicySnapshot, info: PolicyInfo) -> dict[str, str]:
    """The file's metadata as strings (METADATA_KEYS)."""
    flat = {f"task.{key}": value for key, value in _flat_task(info.task).items()}
    return {
        "format": FORMAT,
        **{key: _text(value) for key, value in flat.items()},
        "policy.version": str(info.version),
        "policy.epoch": str(info.epoch),
        "policy.algorithm": info.algorithm,
        "policy.layer_sizes": ",".join(str(int(s)) for s in snapshot.layer_sizes),
        "policy.activation": snapshot.activation,
        "policy.layer_norm": "true" if snapshot.layer_norm else "false",
        "policy.clip_obs": repr(float(snapshot.clip_obs)),
        "policy.max_action": repr(float(snapshot.max_action)),
        "policy.test_success": repr(float(info.test_success)),
        "policy.nonfinite_input": "hold" if info.nonfinite_guard else "unguarded",
        "policy.hold_action": ",".join(repr(float(v)) for v in info.hold()),
    }


def task_from_metadata(meta: dict[str, str]) -> TaskSpec:
    """The TaskSpec an exported file carries; ExportError when the metadata is not this
    format's or does not make a valid task."""
    if meta.get("format") != FORMAT:
        raise ExportError(f"not a CDP policy file of format {FORMAT} "
                          f"(its format: {meta.get('format', 'none')})")
    types = {**EpisodeSpec.__annotations__}
    episode, success = {}, {}
    for key, text in meta.items():
        if key.startswith("task.episode."):
            name = key[len("task.episode."):]
            episode[name] = _parse(text, types.get(name, "float"))
        elif key.startswith("task.success."):
            success[key[len("task.success."):]] = text
    try:
        from .rewards import GoalReward

        rule_types = GoalReward.__annotations__
        return TaskSpec(EpisodeSpec(**episode),
                        GoalReward(**{k: _parse(v, rule_types.get(k, "str"))
                                      for k, v in success.items()}))
    except (TypeError, ValueError) as err:
        raise ExportError(f"the file's task metadata is not a valid task: {err}") from err


def _flat_task(task: TaskSpec) -> dict:
    d = task.as_dict()
    return {**{f"episode.{k}": v for k, v in d["episode"].items()},
            **{f"success.{k}": v for k, v in d["success"].items()}}


def _text(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)  # round-trips exactly; inf as 'inf'
    return str(value)


def _parse(text: str, kind) -> object:
    kind = kind if isinstance(kind, str) else getattr(kind, "__name__", str(kind))
    if kind == "int":
        return int(text)
    if kind == "float":
        return float(text)
    if kind == "bool":
        if text not in ("true", "false"):
            raise ExportError(f"expected true or false, got {text!r}")
        return text == "true"
    return text


# ---- the model ---------------------------------------------------------------------------

def policy_module(snapshot: PolicySnapshot, hold_action=None):
    """The snapshot as a torch module forward(observation, desired_goal) -> action, float32,
    the normalizers and bound inside (cdp_core.agent's own Actor carries the weights, so the
    network is the one the learner trained). hold_action (action_dim values): a row whose
    inputs are not all finite gives it instead; None: no such guard."""
    import torch
    from torch import nn

    from .agent import Actor

    try:
        snapshot.validate()
    except ValueError as err:
        raise ExportError(f"the actor cannot be exported: {err}") from err
    sizes = [int(s) for s in snapshot.layer_sizes]
    actor = Actor(sizes, float(snapshot.max_action), snapshot.layer_norm, snapshot.activation)
    flat = torch.from_numpy(np.ascontiguousarray(snapshot.weights, np.float32))
    pos = 0
    with torch.no_grad():
        for parameter in actor.packed_parameters():
            n = parameter.numel()
            parameter.copy_(flat[pos: pos + n].reshape(parameter.shape))
            pos += n

    class ExportedPolicy(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.actor = actor
            for name in ("obs_mean", "obs_std", "goal_mean", "goal_std"):
                self.register_buffer(name, torch.from_numpy(
                    np.asarray(getattr(snapshot, name), np.float32).copy()))
            self.clip_obs = float(snapshot.clip_obs)
            self.max_action = float(snapshot.max_action)
            self.guarded = hold_action is not None
            self.register_buffer("hold_action", torch.from_numpy(np.asarray(
                hold_action if self.guarded else np.zeros(sizes[-1]), np.float32).copy()))

        def forward(self, observation: torch.Tensor, desired_goal: torch.Tensor) -> torch.Tensor:
            o = torch.clamp((observation - self.obs_mean) / self.obs_std,
                            -self.clip_obs, self.clip_obs)
            g = torch.clamp((desired_goal - self.goal_mean) / self.goal_std,
                            -self.clip_obs, self.clip_obs)
            action = self.actor(torch.cat([o, g], dim=1))
            action = torch.clamp(action, -self.max_action, self.max_action)
            if self.guarded:
                finite = (torch.isfinite(observation).all(dim=1, keepdim=True)
                          & torch.isfinite(desired_goal).all(dim=1, keepdim=True))
                action = torch.where(finite, action, self.hold_action)
            return action

    return ExportedPolicy().eval()


def _example_inputs(snapshot: PolicySnapshot):
    import torch

    return (torch.zeros(2, len(snapshot.obs_mean)), torch.zeros(2, len(snapshot.goal_mean)))


def export_onnx(snapshot: PolicySnapshot, info: PolicyInfo, path: str) -> None:
    """Writes the ONNX file (opset ONNX_OPSET, batch size dynamic), metadata included."""
    import onnx
    import torch

    _check_task(snapshot, info.task)
    module = policy_module(snapshot, info.hold() if info.nonfinite_guard else None)
    batch = torch.export.Dim("N", min=1)
    # The exporter warns of its own internals (the shared batch axis, pytree deprecations,
    # torchvision's operators it skips): nothing a user of this file acts on.
    exporter_log = logging.getLogger("torch.onnx")
    level = exporter_log.level
    exporter_log.setLevel(logging.ERROR)
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            warnings.simplefilter("ignore", FutureWarning)
            program = torch.onnx.export(
                module, _example_inputs(snapshot), input_names=list(INPUTS),
                output_names=[OUTPUT],
                dynamic_shapes={"observation": {0: batch}, "desired_goal": {0: batch}},
                opset_version=ONNX_OPSET, external_data=False, verbose=False)
    finally:
        exporter_log.setLevel(level)
    model = program.model_proto
    del model.metadata_props[:]
    for key, value in metadata(snapshot, info).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    model.doc_string = (f"CDP policy for {info.task.task_id}: action = f(observation, "
                        "desired_goal), raw inputs, normalizers and action bound inside")
    onnx.checker.check_model(model)
    _write_whole(path, model.SerializeToString())


def export_torchscript(snapshot: PolicySnapshot, info: PolicyInfo, path: str) -> None:
    """Writes the TorchScript file, the metadata as the extra file cdp_policy.json."""
    import io

    import torch

    _check_task(snapshot, info.task)
    module = policy_module(snapshot, info.hold() if info.nonfinite_guard else None)
    buffer = io.BytesIO()
    # PyTorch deprecates TorchScript for torch.export, yet libtorch's C++ loader reads only
    # TorchScript: the format is offered for that, ONNX being the main one.
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        scripted = torch.jit.trace(module, _example_inputs(snapshot))
        torch.jit.save(scripted, buffer, _extra_files={
            TORCHSCRIPT_EXTRA_FILE: json.dumps(metadata(snapshot, info), sort_keys=True)})
    _write_whole(path, buffer.getvalue())


def _check_task(snapshot: PolicySnapshot, task: TaskSpec) -> None:
    e = task.episode
    sizes = list(snapshot.layer_sizes)
    if snapshot.env_id != e.env_id:
        raise ExportError(f"the actor is for {snapshot.env_id!r}, the task {e.env_id!r}")
    if (len(snapshot.obs_mean), len(snapshot.goal_mean), sizes[-1]) != (
            e.obs_dim, e.goal_dim, e.action_dim):
        raise ExportError(
            f"the actor's sizes (obs {len(snapshot.obs_mean)}, goal {len(snapshot.goal_mean)}, "
            f"action {sizes[-1]}) do not fit the task's (obs {e.obs_dim}, goal {e.goal_dim}, "
            f"action {e.action_dim})")


def _write_whole(path: str, data: bytes) -> None:
    """Written to path.tmp and renamed: a file at path is always a whole one."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = path + ".tmp"
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


# ---- reading back ------------------------------------------------------------------------

def read_onnx_metadata(path: str) -> dict[str, str]:
    """An ONNX file's metadata; onnxruntime reads it where onnx is not installed."""
    try:
        import onnx
    except ImportError:
        import onnxruntime

        session = onnxruntime.InferenceSession(path, providers=["CPUExecutionProvider"])
        return dict(session.get_modelmeta().custom_metadata_map)
    model = onnx.load(path, load_external_data=False)
    return {entry.key: entry.value for entry in model.metadata_props}


def load_torchscript(path: str):
    """A TorchScript file written by export_torchscript, as a callable module, and its
    metadata: (module, {key: value})."""
    import torch

    files = {TORCHSCRIPT_EXTRA_FILE: ""}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        module = torch.jit.load(path, map_location="cpu", _extra_files=files)
    return module, json.loads(files[TORCHSCRIPT_EXTRA_FILE] or "{}")


def onnx_actions(path: str, o: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Actions of the ONNX file for (n, obs_dim), (n, goal_dim), by onnxruntime."""
    import onnxruntime

    session = onnxruntime.InferenceSession(path, providers=["CPUExecutionProvider"])
    return session.run([OUTPUT], {"observation": np.asarray(o, np.float32),
                                  "desired_goal": np.asarray(g, np.float32)})[0]


def max_difference(reference: np.ndarray, exported: np.ndarray) -> float:
    """Largest absolute difference between two action arrays of the same shape."""
    if reference.shape != exported.shape:
        raise ExportError(f"exported actions have shape {exported.shape}, the reference "
                          f"{reference.shape}")
    return float(np.max(np.abs(reference.astype(np.float64) - exported.astype(np.float64))))


# ---- from a checkpoint -------------------------------------------------------------------

def load_checkpoint(path: str) -> dict:
    """A learner checkpoint (torch.load, weights_only), or ExportError saying why not, in one
    line (torch's own messages run over many)."""
    import zipfile

    import torch

    if os.path.isdir(path):
        raise ExportError(f"{path} is a directory, not a checkpoint file")
    try:
        size = os.path.getsize(path)
    except FileNotFoundError as err:
        raise ExportError(f"no checkpoint at {path}") from err
    except OSError as err:
        raise ExportError(f"{path} cannot be read: {err.strerror}") from err
    if size == 0:
        raise ExportError(f"{path} is empty (0 bytes): no checkpoint")
    try:
        is_zip = zipfile.is_zipfile(path)
    except OSError as err:
        raise ExportError(f"{path} cannot be read: {err.strerror}") from err
    if not is_zip:  # torch.save writes a zip archive; an ONNX, CSV or torn file is none
        raise ExportError(f"{path} is no learner checkpoint: not a torch archive "
                          f"({_what_file(path)})")
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as err:  # noqa: BLE001 - torch reports a torn or foreign file many ways
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise ExportError(f"{path} is no readable checkpoint: {first}") from err
    missing = [key for key in ("agent", "env_id", "epoch", "version")
               if not isinstance(state, dict) or key not in state]
    if missing:
        raise ExportError(f"{path} is no learner checkpoint: it lacks {', '.join(missing)}")
    return state


def _what_file(path: str) -> str:
    """A guess at what a file that is no checkpoint is, for the refusal."""
    with open(path, "rb") as f:
        head = f.read(512)
    if path.endswith(".onnx") or b"pytorch" in head[:64] and b"\x12" in head[:8]:
        return "an ONNX file? export reads the learner's .pt checkpoints"
    if head.isascii() and b"," in head:
        return "a text file, e.g. progress.csv; the checkpoints are RUN_DIR/checkpoints/*.pt"
    return f"it starts with {head[:8]!r}"


def checkpoint_policy(state: dict) -> tuple[PolicySnapshot, str]:
    """(the checkpoint's deterministic actor as a snapshot, its learner's algorithm), through
    the learner's own Agent, on the CPU; ExportError with the reason when it cannot be."""
    from .agent import Agent
    from .config import AgentConfig

    agent_state = state["agent"]
    try:
        spec = EpisodeSpec(**agent_state["spec"])
        saved = agent_state["config"]
        config = AgentConfig(**{k: v for k, v in saved.items()
                                if k in AgentConfig.__dataclass_fields__})
        config.device = "cpu"  # a GPU-trained checkpoint exports here too
        agent = Agent(spec, config)
        agent.load_state_dict(agent_state)
        snapshot = agent.snapshot(int(state["version"]))
        snapshot.validate()
    except (KeyError, TypeError, ValueError, RuntimeError) as err:
        raise ExportError(f"the checkpoint's actor cannot be rebuilt: {err!r}") from err
    return snapshot, config.algorithm


def checkpoint_info(state: dict, algorithm: str, task: TaskSpec | None = None) -> PolicyInfo:
    """The PolicyInfo of a checkpoint: its task as saved (checkpoints written since
    2026-12-22 keep it), else `task` (the caller's, from the run's env); ExportError when
    there is neither."""
    if "task" in state:
        try:
            task = TaskSpec.from_dict(state["task"])
        except (KeyError, TypeError, ValueError) as err:
            raise ExportError(f"the checkpoint's task is not valid: {err}") from err
    if task is None:
        raise ExportError("the checkpoint keeps no task (written before 2026-12-22) and "
                          "none was given")
    return PolicyInfo(task=task, version=int(state["version"]), epoch=int(state["epoch"]),
                      algorithm=algorithm,
                      test_success=float(state.get("best_success", math.nan)))


def check_inputs(snapshot: PolicySnapshot, n: int = 2048, seed: int = 0
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Inputs that exercise the whole graph: around the normalizers' means at up to 8 of
    their stds, so that a part lies beyond the clipping."""
    rng = np.random.default_rng(seed)

    def draw(mean, std):
        mean, std = np.asarray(mean, np.float32), np.asarray(std, np.float32)
        scale = rng.uniform(0.0, 8.0, size=(n, 1)).astype(np.float32)
        return (mean + std * scale * rng.standard_normal((n, len(mean)))).astype(np.float32)

    return draw(snapshot.obs_mean, snapshot.obs_std), draw(snapshot.goal_mean, snapshot.goal_std)
