"""`ros2 run cdp_learner_node export` as a careless user meets it: every error is one line
and a non-zero exit with no file (whole or partial) left behind; outputs that would overwrite
each other, a non-finite or negative tolerance, a checkpoint that is no checkpoint are
refused; and the NaN rule: the graph maps a non-finite input row to the hold action (stated
in the metadata), or, exported without the guard, passes the NaN through."""
import math
import os

import numpy as np
import pytest

from cdp_core.agent import Agent
from cdp_core.config import AgentConfig
from cdp_core.export import onnx_actions, read_onnx_metadata
from cdp_core.rewards import GoalReward
from cdp_core.spec import EpisodeSpec, TaskSpec
from cdp_core.training import checkpoint_state, save_checkpoint_file
from conftest import ROOT

pytestmark = [pytest.mark.integration, pytest.mark.timeout(600)]
SPEC = EpisodeSpec("FetchPush-v4", 50, 25, 3, 4, 1.0, 50.0, 50.0)
TASK = TaskSpec(SPEC, GoalReward("distance", 0.05))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    agent = Agent(SPEC, AgentConfig(hidden_size=32), seed=2)
    rng = np.random.default_rng(2)
    agent.update_normalizers(rng.normal(1.0, 2.0, (4, 51, SPEC.obs_dim)).astype(np.float32),
                             rng.normal(0.5, 0.5, (4, 50, SPEC.goal_dim)).astype(np.float32))
    path = str(tmp_path_factory.mktemp("run") / "best.pt")
    save_checkpoint_file(checkpoint_state(agent.state_dict(), env_id=SPEC.env_id, epoch=3,
                                          version=9, best_success=0.5, totals={},
                                          task=TASK.as_dict()), path)
    return path


def export(processes, *args):
    return processes.run(["ros2", "run", "cdp_learner_node", "export", *map(str, args)],
                         timeout=180, cwd=ROOT)


def assert_refused(out, status, *words):
    """One line on stderr, no traceback."""
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert out.returncode == status, out.stdout + out.stderr
    assert "Traceback" not in out.stderr, out.stderr
    errors = [line for line in lines if line.startswith("export:")]
    assert len(errors) == 1 and len(lines) == 1, lines
    assert all(w in errors[0] for w in words), errors[0]
    assert "wrote" not in out.stdout


def files_in(folder):
    return sorted(os.listdir(folder)) if os.path.isdir(folder) else []


def test_every_export_error_is_one_line_and_leaves_no_file(processes, checkpoint, tmp_path):
    out_dir = tmp_path / "out"
    onnx, ts = out_dir / "p.onnx", out_dir / "p.pt"

    # The same file for both outputs: one would overwrite the other.
    assert_refused(export(processes, checkpoint, "--onnx", onnx, "--torchscript", onnx), 2,
                   "name the same file")
    assert_refused(export(processes, checkpoint, "--onnx", checkpoint), 2,
                   "is the checkpoint itself")
    for tolerance in ("nan", "inf", "-1e-4", "lots"):
        assert_refused(export(processes, checkpoint, "--onnx", onnx,
                              f"--tolerance={tolerance}"),
                       2, "--tolerance must be a finite number >= 0", tolerance)
    assert_refused(export(processes, checkpoint, "--onnx", onnx, "--tolerance"), 2,
                   "expected one argument")
    out_dir.mkdir()
    assert_refused(export(processes, checkpoint, "--onnx", out_dir), 2, "is a directory")
    assert_refused(export(processes, checkpoint, "--onnx", onnx, "--hold-action", "0,nan"), 2,
                   "--hold-action must be finite")
    assert_refused(export(processes, checkpoint, "--onnx", onnx, "--hold-action", "0,0"), 1,
                   "the hold action has 2 values")
    assert files_in(out_dir) == []

    # Folders nothing can be written in (as root too): /proc.
    assert_refused(export(processes, checkpoint, "--onnx", "/proc/cdp_export_test/p.onnx"), 1)
    assert_refused(export(processes, checkpoint, "--onnx", "/proc/p.onnx"), 1)
    # A good ONNX output and a TorchScript one that cannot be written: neither is left.
    assert_refused(export(processes, checkpoint, "--onnx", onnx, "--torchscript",
                          "/proc/p.pt"), 1)
    assert files_in(out_dir) == [], "a partial export was left behind"

    # Checkpoints that are none: each named in its own words.
    good = export(processes, checkpoint, "--onnx", onnx)
    assert good.returncode == 0, good.stderr
    empty, csv = tmp_path / "empty.pt", tmp_path / "progress.csv"
    empty.write_bytes(b"")
    csv.write_text("epoch,test_success_rate\n0,0.5\n")
    cases = [(onnx, "not a torch archive (an ONNX file?"), (empty, "is empty (0 bytes)"),
             (csv, "a text file"), (tmp_path / "absent.pt", "no checkpoint at"),
             (out_dir, "is a directory")]
    for path, words in cases:
        assert_refused(export(processes, path, "--torchscript", ts), 1, words)
    assert not ts.exists()


def test_the_nan_rule_the_graph_holds_on_a_non_finite_input_unless_unguarded(
        processes, checkpoint, tmp_path):
    guarded, bare, ts = tmp_path / "g.onnx", tmp_path / "u.onnx", tmp_path / "g.pt"
    out = export(processes, checkpoint, "--onnx", guarded, "--torchscript", ts,
                 "--hold-action", "0.25")
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("a non-finite input gives the hold action [0.25, 0.25, 0.25, "
                            "0.25]") == 2, out.stdout
    out = export(processes, checkpoint, "--onnx", bare, "--no-nonfinite-guard")
    assert out.returncode == 0 and "unguarded (NaN in, NaN out)" in out.stdout, out.stderr
    assert read_onnx_metadata(str(guarded))["policy.nonfinite_input"] == "hold"
    assert read_onnx_metadata(str(guarded))["policy.hold_action"] == "0.25,0.25,0.25,0.25"
    assert read_onnx_metadata(str(bare))["policy.nonfinite_input"] == "unguarded"

    rng = np.random.default_rng(0)
    o = rng.normal(0, 1, (6, SPEC.obs_dim)).astype(np.float32)
    g = rng.normal(0, 1, (6, SPEC.goal_dim)).astype(np.float32)
    o[1, 4], o[2, 0], g[3, 2], g[4, 1] = math.nan, math.inf, -math.inf, math.nan
    held = onnx_actions(str(guarded), o, g)
    unguarded = onnx_actions(str(bare), o, g)
    np.testing.assert_array_equal(held[1:5], np.full((4, 4), 0.25, np.float32))
    # Finite rows are the policy's own, the same with and without the guard.
    np.testing.assert_array_equal(held[[0, 5]], unguarded[[0, 5]])
    assert np.isnan(unguarded[[1, 4]]).all()  # NaN in, NaN out
    assert np.isfinite(unguarded[[2, 3]]).all()  # +-inf is clipped by the normalizer's clip
    assert np.abs(unguarded[[2, 3]]).max() <= 1.0
