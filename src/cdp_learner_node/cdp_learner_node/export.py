"""Export a checkpoint's actor to run anywhere: ONNX (onnxruntime, C++, ros2_control) or
TorchScript, the normalizers, clipping and action bound inside and the task in the metadata.

    ros2 run cdp_learner_node export CHECKPOINT [--onnx FILE] [--torchscript FILE]
        [--params RUN_DIR/params/env_node_0.yaml] [--tolerance 1e-4]

Each file written is run on 2048 inputs (some beyond the normalizers' clipping) and compared
with the stack's own numpy actor, the one the env nodes act with; a file that differs by more
than --tolerance (1e-4: float32 rounding) is removed and the command fails. Every learner exports (ddpg, td3, sac: a
stochastic actor as its deterministic mean action). A checkpoint written before the task was
kept in it takes the task from the run's env node params (as evaluate does), which needs the
env installed. Exit status: 0 written and checked, 1 refused (the reason on stderr), 2 usage.
Format and metadata: cdp_core.export, docs/deploy.md.
"""
from __future__ import annotations

import argparse
import os
import sys


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="export", description="export a CDP learner checkpoint's actor (ONNX, TorchScript)")
    ap.add_argument("checkpoint", help="a learner checkpoint (RUN_DIR/checkpoints/best.pt)")
    ap.add_argument("--onnx", default=None, metavar="FILE", help="write the ONNX file here")
    ap.add_argument("--torchscript", default=None, metavar="FILE",
                    help="write the TorchScript file here")
    ap.add_argument("--params", default=None,
                    help="an env node's params file, for the task of a checkpoint that keeps "
                         "none (default: the checkpoint's run's RUN_DIR/params/env_node_0.yaml)")
    ap.add_argument("--tolerance", type=float, default=None,
                    help="largest action difference from the stack's actor a file may have "
                         "(default: cdp_core.export.TOLERANCE, 1e-4)")
    args = ap.parse_args(argv)
    if not (args.onnx or args.torchscript):
        ap.print_usage(sys.stderr)
        print("export: name at least one of --onnx FILE, --torchscript FILE", file=sys.stderr)
        return 2

    from cdp_core.export import (TOLERANCE, ExportError, check_inputs, checkpoint_info,
                                 checkpoint_policy, load_checkpoint)

    tolerance = TOLERANCE if args.tolerance is None else args.tolerance

    try:
        state = load_checkpoint(args.checkpoint)
        snapshot, algorithm = checkpoint_policy(state)
        task = None if "task" in state else task_from_run(state["env_id"], args.params,
                                                          args.checkpoint)
        info = checkpoint_info(state, algorithm, task)
    except ExportError as err:
        print(f"export: refused: {err}", file=sys.stderr)
        return 1
    o, g = check_inputs(snapshot)
    sizes = "x".join(str(s) for s in snapshot.layer_sizes)
    for kind, path in (("onnx", args.onnx), ("torchscript", args.torchscript)):
        if path is None:
            continue
        try:
            difference = write_and_check(kind, snapshot, info, path, o, g)
        except ExportError as err:
            print(f"export: refused: {err}", file=sys.stderr)
            return 1
        if difference > tolerance:
            os.remove(path)
            print(f"export: refused: {path} differs from the stack's actor by {difference:.3g} "
                  f"(more than the tolerance {tolerance:g}); the file is removed",
                  file=sys.stderr)
            return 1
        print(f"wrote {path} ({os.path.getsize(path) / 1e3:.1f} kB, {kind}): {info.task.task_id} "
              f"{algorithm} actor {sizes} {snapshot.activation}"
              f"{' LayerNorm' if snapshot.layer_norm else ''}, policy version {info.version}, "
              f"epoch {info.epoch}; its actions match the stack's actor to {difference:.2g} on "
              f"{len(o)} inputs")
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
