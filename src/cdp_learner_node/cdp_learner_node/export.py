"""Export a checkpoint's actor to run anywhere: ONNX (onnxruntime, C++, ros2_control) or
TorchScript, the normalizers, clipping and action bound inside and the task in the metadata.

    ros2 run cdp_learner_node export CHECKPOINT [--onnx FILE] [--torchscript FILE]
        [--params RUN_DIR/params/env_node_0.yaml] [--tolerance 1e-4]

Each file written is run on 2048 inputs (some beyond the normalizers' clipping) and compared
with the stack's own numpy actor, the one the env nodes act with; a file that differs by more
than --tolerance (1e-4: float32 rounding) is removed and the command fails. Every learner exports (ddpg, td3, sac: a
stochastic actor as its deterministic mean action). A checkpoint written before the task was
kept in it takes the task from the run's env node params (as evaluate does), which needs the
env installed. The graph maps an input row that is not finite to the hold action (zeros, or
--hold-action) unless --no-nonfinite-guard. Exit status: 0 written and checked, 1 refused,
2 usage; either way the reason is one line on stderr and no file is left half written: every
file is written and checked under a temporary name first, and only then renamed into place.
Format and metadata: cdp_core.export, docs/deploy.md.
"""
from __future__ import annotations

import argparse
import os
import sys


class UsageError(Exception):
    """A command line that names no valid export (exit 2)."""


class OneLineParser(argparse.ArgumentParser):
    """argparse whose usage errors are one line, as the command's other errors."""

    def error(self, message):
        self.exit(2, f"{self.prog}: {message} (export --help for the usage)\n")


def main(argv=None) -> int:
    ap = OneLineParser(
        prog="export", description="export a CDP learner checkpoint's actor (ONNX, TorchScript)")
    ap.add_argument("checkpoint", help="a learner checkpoint (RUN_DIR/checkpoints/best.pt)")
    ap.add_argument("--onnx", default=None, metavar="FILE", help="write the ONNX file here")
    ap.add_argument("--torchscript", default=None, metavar="FILE",
                    help="write the TorchScript file here")
    ap.add_argument("--params", default=None,
                    help="an env node's params file, for the task of a checkpoint that keeps "
                         "none (default: the checkpoint's run's RUN_DIR/params/env_node_0.yaml)")
    ap.add_argument("--tolerance", type=str, default=None,
                    help="largest action difference from the stack's actor a file may have, a "
                         "finite number >= 0 (default: cdp_core.export.TOLERANCE, 1e-4)")
    ap.add_argument("--hold-action", default=None, metavar="V[,V...]",
                    help="the action the graph gives for an input that is not finite: one "
                         "value for every component or action_dim values (default: zeros)")
    ap.add_argument("--no-nonfinite-guard", action="store_true",
                    help="leave the guard out: a NaN input then gives NaN actions")
    args = ap.parse_args(argv)
    try:
        outputs, tolerance, hold = check_arguments(args)
    except UsageError as err:
        print(f"export: {err} (export --help for the usage)", file=sys.stderr)
        return 2
    try:
        return export(args, outputs, tolerance, hold)
    except Exception as err:  # noqa: BLE001 - whatever failed, one line and no partial file
        from cdp_core.export import ExportError

        text = str(err) if isinstance(err, ExportError) else one_line(err)
        print(f"export: refused: {text}", file=sys.stderr)
        return 1


def one_line(err: BaseException) -> str:
    if isinstance(err, OSError) and err.strerror:
        return f"{err.strerror}: {err.filename}" if err.filename else err.strerror
    return (str(err).strip().splitlines() or [type(err).__name__])[0]


def check_arguments(args):
    """([(kind, path)], tolerance, hold action values or None): the outputs checked before
    anything is loaded or written; UsageError with the reason."""
    import math

    from cdp_core.export import TOLERANCE

    outputs = [(kind, path) for kind, path in (("onnx", args.onnx),
                                               ("torchscript", args.torchscript)) if path]
    if not outputs:
        raise UsageError("name at least one of --onnx FILE, --torchscript FILE")
    if len(outputs) == 2 and os.path.realpath(outputs[0][1]) == os.path.realpath(outputs[1][1]):
        raise UsageError(f"--onnx and --torchscript name the same file ({args.onnx}): one would "
                         "overwrite the other")
    for kind, path in outputs:
        if os.path.realpath(path) == os.path.realpath(args.checkpoint):
            raise UsageError(f"--{kind} {path} is the checkpoint itself")
        if os.path.isdir(path):
            raise UsageError(f"--{kind} {path} is a directory; name the file to write")
        folder = os.path.dirname(os.path.abspath(path))
        existing = folder
        while not os.path.exists(existing):
            existing = os.path.dirname(existing)
        if not os.path.isdir(existing):
            raise UsageError(f"--{kind} {path}: {existing} is a file, not a directory")
        if not os.access(existing, os.W_OK | os.X_OK):
            raise UsageError(f"--{kind} {path}: no permission to write in {existing}")
    tolerance = TOLERANCE
    if args.tolerance is not None:
        try:
            tolerance = float(args.tolerance)
        except ValueError:
            tolerance = math.nan
        if not (math.isfinite(tolerance) and tolerance >= 0):
            raise UsageError(f"--tolerance must be a finite number >= 0, not {args.tolerance}")
    hold = None
    if args.hold_action is not None:
        try:
            hold = tuple(float(v) for v in args.hold_action.split(","))
        except ValueError:
            raise UsageError(f"--hold-action must be numbers separated by commas, not "
                             f"{args.hold_action!r}") from None
        if not all(math.isfinite(v) for v in hold):
            raise UsageError(f"--hold-action must be finite, not {args.hold_action}")
        if args.no_nonfinite_guard:
            raise UsageError("--hold-action is the guard's action; --no-nonfinite-guard has none")
    return outputs, tolerance, hold


def export(args, outputs, tolerance: float, hold) -> int:
    """Every file written to a temporary name and checked, then all renamed into place; on
    any failure the temporary files (and those already renamed) are removed."""
    import dataclasses

    from cdp_core.export import (ExportError, check_inputs, checkpoint_info, checkpoint_policy,
                                 load_checkpoint)

    state = load_checkpoint(args.checkpoint)
    snapshot, algorithm = checkpoint_policy(state)
    task = None if "task" in state else task_from_run(state["env_id"], args.params,
                                                      args.checkpoint)
    info = dataclasses.replace(checkpoint_info(state, algorithm, task),
                               nonfinite_guard=not args.no_nonfinite_guard,
                               hold_action=hold or ())
    info.hold()  # the hold action fits the task, before anything is written
    o, g = check_inputs(snapshot)
    sizes = "x".join(str(s) for s in snapshot.layer_sizes)
    nonfinite = (f"the hold action {info.hold().tolist()}" if info.nonfinite_guard
                 else "unguarded (NaN in, NaN out)")
    written, placed, lines = [], [], []
    try:
        for kind, path in outputs:
            os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
            staged = f"{path}.partial-{os.getpid()}"
            written.append(staged)
            difference = write_and_check(kind, snapshot, info, staged, o, g)
            if difference > tolerance:
                raise ExportError(f"{path} would differ from the stack's actor by "
                                  f"{difference:.3g} (more than the tolerance {tolerance:g}); "
                                  "nothing is written")
            lines.append(
                f"wrote {path} ({os.path.getsize(staged) / 1e3:.1f} kB, {kind}): "
                f"{info.task.task_id} {algorithm} actor {sizes} {snapshot.activation}"
                f"{' LayerNorm' if snapshot.layer_norm else ''}, policy version {info.version}, "
                f"epoch {info.epoch}; its actions match the stack's actor to {difference:.2g} "
                f"on {len(o)} inputs; a non-finite input gives {nonfinite}")
        for (kind, path), staged in zip(outputs, written):
            os.replace(staged, path)
            placed.append(path)
    except BaseException:
        for path in written + placed:
            if os.path.exists(path):
                os.remove(path)
        raise
    for line in lines:
        print(line)
    return 0


def write_and_check(kind: str, snapshot, info, path: str, o, g) -> float:
    """Writes the file and returns its largest action difference from the numpy actor."""
    from cdp_core.export import (export_onnx, export_torchscript, load_torchscript,
                                 max_difference, onnx_actions)
    from cdp_core.policy import NumpyActor

    reference = NumpyActor(snapshot).act(o, g)
    if kind == "onnx":
        export_onnx(snapshot, info, path)
        return max_difference(reference, onnx_actions(path, o, g))
    import torch

    export_torchscript(snapshot, info, path)
    module, _ = load_torchscript(path)
    with torch.no_grad():
        actions = module(torch.from_numpy(o), torch.from_numpy(g)).numpy()
    return max_difference(reference, actions)


def task_from_run(env_id: str, params: str | None, checkpoint: str):
    """The task as the run's env node made it (its task.* parameters), for checkpoints that
    keep no task."""
    from cdp_core.export import ExportError
    from cdp_core.rollout import RolloutWorker

    from .evaluate import task_config_of

    try:
        task_config, _ = task_config_of(params, checkpoint)
        worker = RolloutWorker(env_id, 1, 0, 0.0, 0.0, task_config=task_config)
    except Exception as err:  # noqa: BLE001 - gymnasium and the params file fail many ways
        raise ExportError(f"the checkpoint keeps no task and {env_id}'s could not be made: "
                          f"{err!r}") from err
    task = worker.task
    worker.close()
    return task


if __name__ == "__main__":
    sys.exit(main())
