"""The whole stack as users run it: real node processes started by scripts/run.sh.

Each replay method is run through the nodes and checked for its own effect (uniform: plain
HER; PER: importance weights in the loss, priorities changed on the replay node; CDP: refits
through the service, density statistics, complementary densities, the density/TD
correlation), and each is resumed and checked for what was restored.
"""
import json
import math
import os
import re
import signal
import subprocess
import time

import numpy as np
import pytest
from cdp_msgs.msg import DensityStats, EpochStats

from cdp_core.auth import ensure_run_key, namespace_of
from cdp_core.replay import read_held
from cdp_core.training import read_csv
from cdp_bridge.convert import sample_request
from conftest import RESENDS, ROOT, RUN_HER, assert_reach_learned, wait_until

RUN = os.path.join(ROOT, "scripts", "run.sh")
REACH = os.path.join(ROOT, "config", "FetchReach-v4.yaml")
CDP = os.path.join(ROOT, "config", "methods", "cdp.yaml")
PER = os.path.join(ROOT, "config", "methods", "per.yaml")
CYCLES = 10  # n_cycles of the FetchReach configs
pytestmark = [pytest.mark.integration, pytest.mark.timeout(900)]


def run_script(processes, run_dir, *args, configs=(REACH,), timeout=600):
    return processes.run([RUN, *configs, "--run-dir", str(run_dir), *args], timeout=timeout)


def run_namespace(run_dir) -> str:
    """The ROS namespace of the run that will be started in run_dir: its key is made now
    (as a resumed run's already is), so a test can subscribe before the run starts."""
    os.makedirs(run_dir, exist_ok=True)
    return namespace_of(ensure_run_key(str(run_dir)))


def pids_of(run_dir) -> dict[str, int]:
    with open(os.path.join(run_dir, "pids")) as f:
        return {name: int(pid) for name, pid in (line.split() for line in f if line.strip())}


def alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie still answers kill(0); it has exited though.
    with open(f"/proc/{pid}/stat") as f:
        return f.read().split(")")[-1].split()[0] != "Z"


def assert_all_stopped(run_dir, names):
    pids = pids_of(run_dir)
    assert sorted(pids) == sorted(names)
    wait_until(lambda: not any(alive(p) for p in pids.values()), 15, what="every node gone")


def episodes_per_epoch(rows):
    totals = [0] + [int(r["episodes"]) for r in rows]
    return [b - a for a, b in zip(totals, totals[1:])]


def replay_meta(path):
    with np.load(path) as f:
        return json.loads(str(f["meta"])), (f["per_priorities"] if "per_priorities" in f.files
                                            else None)


def test_fetch_reach_trains_to_90_percent_and_resumes(processes, tmp_path):
    run_dir = tmp_path / "reach"
    first = run_script(processes, run_dir, "--set", "learner_node.n_epochs=2")
    assert first.returncode == 0, first.stdout + first.stderr
    assert "training finished" in first.stdout
    # Every node closed cleanly: none ended its stop with a signal (a segfault) or an error.
    assert "ended its stop" not in first.stderr, first.stderr
    rows = read_csv(run_dir / "progress.csv")
    assert [r["epoch"] for r in rows] == [0, 1]
    assert (run_dir / "checkpoints" / "latest.pt").exists()
    assert rows[-1]["env_steps"] == 2 * CYCLES * 2 * 50  # epochs x cycles x episodes x T
    assert all(r["mean_importance_weight"] == 1.0 for r in rows)  # uniform: no weights
    assert all(math.isnan(r["density_td_correlation"]) for r in rows)
    assert_all_stopped(run_dir, ["replay_node", "learner_node", "env_node_0"])
    replay_checkpoint = run_dir / "checkpoints" / "replay.npz"
    saved, _ = replay_meta(replay_checkpoint)
    assert saved["epoch"] == 1 and saved["size"] >= rows[-1]["buffer_episodes"]

    # Resume: continues at epoch 2 with the saved networks and replay buffer, until 90%.
    second = run_script(processes, run_dir, "--resume", "--set", "learner_node.n_epochs=10",
                        "--set", "learner_node.stop_success=0.9")
    assert second.returncode == 0, second.stdout + second.stderr
    assert "ended its stop" not in second.stderr, second.stderr
    replay_log = (run_dir / "logs" / "replay_node.log").read_text()
    restored = re.search(r"resume: (\d+) episodes from .*replay.npz \(saved at epoch 1\)",
                         replay_log)
    assert restored and int(restored.group(1)) == saved["size"], replay_log[-2000:]
    learner_log = (run_dir / "logs" / "learner_node.log").read_text()
    assert f"epoch 2, policy version {int(rows[1]['policy_version'])}" in learner_log
    rows = read_csv(run_dir / "progress.csv")
    assert rows[2]["buffer_episodes"] > saved["size"]  # kept, then grew
    assert [r["epoch"] for r in rows] == list(range(len(rows)))
    assert len(rows) >= 3 and rows[2]["env_steps"] > rows[1]["env_steps"]
    # The update-to-data ratio holds after the resume: each epoch takes in its cycles'
    # episodes, within one cycle's worth (2), not the env node running ahead.
    assert all(abs(n - CYCLES * 2) <= 2 for n in episodes_per_epoch(rows)), rows
    assert rows[-1]["test_success_rate"] >= 0.9, [r["test_success_rate"] for r in rows]
    assert rows[-1]["test_episodes"] >= 10


def test_td3_with_cdp_trains_through_the_nodes_at_its_ratio_and_resumes(processes, tmp_path):
    # The env node acts with a LayerNorm actor from PolicyParams (activation, layer_norm),
    # the learner paces TD3's updates at 0.25 per env step and reports what they cost.
    run_dir = tmp_path / "td3"
    td3 = (REACH, os.path.join(ROOT, "config", "learners", "td3.yaml"),
           os.path.join(ROOT, "config", "methods", "cdp.yaml"))
    first = run_script(processes, run_dir, "--set", "learner_node.n_epochs=4",
                       "--set", "learner_node.batch_size=256",
                       "--set", "learner_node.stop_success=0.9", configs=td3)
    assert first.returncode == 0, first.stdout + first.stderr
    rows = read_csv(run_dir / "progress.csv")
    # Through the nodes the data depends on timing (the policy an env node acts with): on a
    # loaded machine a run read 0.0 0.3 0.8 after 3 epochs, so 4 are allowed.
    assert_reach_learned(rows)
    assert all(r["updates"] == 0.25 * r["env_steps"] for r in rows), rows
    assert all(r["sample_gradients_per_step"] == 64 and r["learner_cpu_s_per_step"] > 0
               for r in rows)
    assert "learner: td3, 3x128 LayerNorm relu" in (run_dir / "logs" / "learner_node.log").read_text()
    second = run_script(processes, run_dir, "--resume", "--set", f"learner_node.n_epochs={len(rows) + 1}",
                        "--set", "learner_node.batch_size=256", configs=td3)
    assert second.returncode == 0, second.stdout + second.stderr
    after = read_csv(run_dir / "progress.csv")
    assert len(after) == len(rows) + 1 and after[-1]["updates"] == 0.25 * after[-1]["env_steps"]
    assert after[-1]["test_success_rate"] >= 0.7


def test_cdp_with_two_env_nodes_refits_reports_and_resumes(processes, ros_client, tmp_path):
    run_dir = tmp_path / "cdp"
    ns = run_namespace(run_dir)
    density = ros_client.subscribe(DensityStats, f"{ns}/density_stats")
    epoch_stats = ros_client.subscribe(EpochStats, f"{ns}/epoch_stats")
    first = run_script(processes, run_dir, "--workers", "2", "--set", "learner_node.n_epochs=2",
                       configs=(REACH, CDP))
    assert first.returncode == 0, first.stdout + first.stderr
    assert_all_stopped(run_dir, ["replay_node", "learner_node", "env_node_0", "env_node_1"])
    rows = read_csv(run_dir / "progress.csv")
    assert [r["epoch"] for r in rows] == [0, 1]
    episodes = 2 * 2  # 2 env nodes x 2 envs each
    assert all(abs(n - CYCLES * episodes) <= episodes for n in episodes_per_epoch(rows)), rows
    # Test episodes split over both env nodes (ceil(10 / 2) each).
    for i in range(2):
        log = (run_dir / "logs" / f"env_node_{i}.log").read_text()
        assert "epoch 1 test: success" in log and "over 5" in log
    assert all(r["test_episodes"] == 10 for r in rows)

    # The epoch-end refit went through the RefitDensity service: logged, published, and
    # the complementary densities it produced reached the learner during epoch 1.
    replay_log = (run_dir / "logs" / "replay_node.log").read_text()
    assert "epoch 0: fitted on" in replay_log and "epoch 1: fitted on" in replay_log
    wait_until(lambda: len(density) >= 2, 10, what="DensityStats of both epochs")
    assert [d.epoch for d in density] == [0, 1]
    # Fitted on every trajectory stored when the fit began (max_fit_samples 0); the refit
    # runs beside training, so more may be stored by the time its priorities are swapped in.
    fits = [(d.epoch, d.fit_samples, d.stored_episodes, d.effective_components) for d in density]
    assert all(0 < fit <= stored and components >= 1 for _, fit, stored, components in fits), fits
    assert all(f"epoch {e}: fitted on {fit} trajectories" in replay_log
               for e, fit, _, _ in fits), (fits, replay_log[-2000:])
    assert math.isnan(rows[0]["density_td_correlation"])  # no model during epoch 0
    assert -1.0 <= rows[1]["density_td_correlation"] <= 1.0
    assert rows[1]["refit_time_s"] > 0 and rows[1]["mean_importance_weight"] == 1.0

    # The EpochStats topic and the TensorBoard events carry the CSV's figures.
    wait_until(lambda: len(epoch_stats) >= 2, 10, what="EpochStats of both epochs")
    for msg, row in zip(epoch_stats, rows):
        assert (msg.epoch, msg.env_steps, msg.updates) == (row["epoch"], row["env_steps"],
                                                           row["updates"])
        assert msg.test_success_rate == pytest.approx(row["test_success_rate"])
        assert msg.sample_gradients_per_step == pytest.approx(row["sample_gradients_per_step"])
        assert msg.learner_cpu_s_per_step == pytest.approx(row["learner_cpu_s_per_step"])
    # Where the run is: its epochs, and the time left at the measured rates (none at the end).
    assert [m.n_epochs for m in epoch_stats] == [2, 2]
    assert epoch_stats[0].run_eta_s > 0 and epoch_stats[1].run_eta_s == 0
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir / "tensorboard"))
    events.Reload()
    scalars = events.Scalars("cdp/test_success_rate")
    assert [(e.step, round(e.value, 6)) for e in scalars] == [
        (int(r["env_steps"]), round(r["test_success_rate"], 6)) for r in rows]

    # Resume: the buffer is restored and refitted at once, so epoch 2 trains on
    # complementary densities from its start.
    second = run_script(processes, run_dir, "--resume", "--workers", "2",
                        "--set", "learner_node.n_epochs=3", configs=(REACH, CDP))
    assert second.returncode == 0, second.stdout + second.stderr
    assert "ended its stop" not in second.stderr, second.stderr
    replay_log = (run_dir / "logs" / "replay_node.log").read_text()
    assert re.search(r"resume: \d+ episodes from .*\(saved at epoch 1\)", replay_log)
    assert re.search(r"resume: epoch 1: fitted on \d+ trajectories", replay_log), replay_log
    rows = read_csv(run_dir / "progress.csv")
    assert [r["epoch"] for r in rows] == [0, 1, 2]
    # (Epoch 2's correlation is not checked: with ~100 trajectories of 153 dimensions one
    # trajectory often holds nearly all the density, every other complementary density is
    # 1.0 in float32, and that one has rank 0, i.e. is never drawn: no spread, NaN.)
    assert all(abs(n - CYCLES * episodes) <= episodes for n in episodes_per_epoch(rows)), rows


def test_per_weights_reach_the_loss_priorities_change_and_resume(processes, tmp_path):
    run_dir = tmp_path / "per"
    first = run_script(processes, run_dir, "--set", "learner_node.n_epochs=1",
                       configs=(REACH, PER))
    assert first.returncode == 0, first.stdout + first.stderr
    rows = read_csv(run_dir / "progress.csv")
    # The learner scaled its critic loss by the served weights (max-normalised, so their
    # mean is below 1 once priorities differ; exactly 1 if the weights were dropped).
    assert 0.0 < rows[0]["mean_importance_weight"] < 0.99, rows[0]
    meta, priorities = replay_meta(run_dir / "checkpoints" / "replay.npz")
    # The learner's |TD| feedback reached the replay node: priorities differ per transition.
    assert priorities.shape == (meta["size"] * 50,)
    assert len(np.unique(priorities)) > 100 and priorities.std() > 0
    batches = CYCLES * 20  # n_cycles x n_batches
    assert meta["per_steps"] >= batches  # beta anneals with every batch served

    second = run_script(processes, run_dir, "--resume", "--set", "learner_node.n_epochs=2",
                        configs=(REACH, PER))
    assert second.returncode == 0, second.stdout + second.stderr
    resumed, _ = replay_meta(run_dir / "checkpoints" / "replay.npz")
    # The sampler state carried over: beta's annealing continued, nothing restarted at 0.
    assert resumed["per_steps"] >= meta["per_steps"] + batches
    assert resumed["batches_served"] >= meta["batches_served"] + batches
    rows = read_csv(run_dir / "progress.csv")
    assert len(rows) == 2 and rows[1]["mean_importance_weight"] < 0.99


def test_ctrl_c_stops_every_node(processes, tmp_path):
    run_dir = tmp_path / "ctrl_c"
    proc = processes.popen([RUN, REACH, "--run-dir", str(run_dir),
                            "--set", "learner_node.n_epochs=1000"],
                           stdout=open(tmp_path / "run.out", "w"), stderr=-2)  # -2: STDOUT
    learner_log = run_dir / "logs" / "learner_node.log"
    wait_until(lambda: learner_log.exists() and "cycle 4/10" in learner_log.read_text(), 240,
               what="training under way")
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does: the whole group
    assert proc.wait(timeout=60) == 130
    assert "interrupted; stopping all nodes" in (tmp_path / "run.out").read_text()
    assert_all_stopped(run_dir, ["replay_node", "learner_node", "env_node_0"])
    for name in ("replay_node", "learner_node", "env_node_0"):
        assert "Traceback" not in (run_dir / "logs" / f"{name}.log").read_text(), name


def test_sigterm_to_the_run_script_alone_stops_every_node(processes, tmp_path):
    run_dir = tmp_path / "sigterm"
    proc = processes.popen([RUN, REACH, "--run-dir", str(run_dir),
                            "--set", "learner_node.n_epochs=1000"],
                           stdout=open(tmp_path / "run.out", "w"), stderr=-2)
    learner_log = run_dir / "logs" / "learner_node.log"
    wait_until(lambda: learner_log.exists() and "cycle 2/10" in learner_log.read_text(), 240,
               what="training under way")
    proc.terminate()  # e.g. a job scheduler: only the script gets the signal
    assert proc.wait(timeout=60) == 130
    assert "interrupted; stopping all nodes" in (tmp_path / "run.out").read_text()
    assert_all_stopped(run_dir, ["replay_node", "learner_node", "env_node_0"])


def test_a_killed_node_of_each_kind_is_restarted_and_the_run_finishes(processes, ros_client,
                                                                      tmp_path, measured):
    from cdp_msgs.msg import ReplayStats

    run_dir = tmp_path / "faults"
    stats = ros_client.subscribe(ReplayStats, f"{run_namespace(run_dir)}/replay_stats")
    out = tmp_path / "run.out"
    proc = processes.popen([RUN, REACH, "--run-dir", str(run_dir),
                            "--set", "learner_node.n_epochs=4"],
                           stdout=open(out, "w"), stderr=-2)
    csv_path = run_dir / "progress.csv"

    def epochs():
        return len(read_csv(csv_path)) if csv_path.exists() else 0

    for node, after_epochs in (("env_node_0", 1), ("learner_node", 2), ("replay_node", 3)):
        wait_until(lambda: epochs() >= after_epochs, 300, what=f"{after_epochs} epochs")
        victim = pids_of(run_dir)[node]
        if node == "replay_node":
            wait_until(lambda: stats, 30, what="ReplayStats")
            stored_before, seen = stats[-1].stored_episodes, len(stats)
        os.kill(victim, signal.SIGKILL)
        wait_until(lambda: pids_of(run_dir)[node] != victim, 60, what=f"{node} restarted")
        log = (run_dir / "logs" / f"{node}.log").read_text()
        assert f"restart 1 of {node}" in log
    # Nothing the replay node had accepted was lost: its epoch snapshot plus its episode log.
    wait_until(lambda: len(stats) > seen, 60, what="ReplayStats of the restarted replay node")
    assert stats[seen].stored_episodes >= stored_before > 0
    replay_log = (run_dir / "logs" / "replay_node.log").read_text()
    assert re.search(r"resume: \d+ episodes from the episode log", replay_log)
    assert proc.wait(timeout=600) == 0, out.read_text()[-3000:]
    text = out.read_text()
    for node in ("env_node_0", "learner_node", "replay_node"):
        assert f"{node} exited with code -9; restarting it" in text
    assert "training finished" in text
    learner_log = (run_dir / "logs" / "learner_node.log").read_text()
    assert "resumed from" in learner_log  # the restarted learner took up its checkpoint
    assert re.search(r"resume: \d+ episodes from", (run_dir / "logs" / "replay_node.log").read_text())
    env_log = (run_dir / "logs" / "env_node_0.log").read_text()
    assert "seed:=" in env_log.split("restart 1 of env_node_0")[1].splitlines()[0]
    rows = read_csv(csv_path)
    assert [r["epoch"] for r in rows] == [0, 1, 2, 3]
    assert_reach_learned(rows)
    assert all(abs(n - CYCLES * 2) <= 2 for n in episodes_per_epoch(rows)), rows
    assert_all_stopped(run_dir, ["replay_node", "learner_node", "env_node_0"])
    # Nothing published was lost either: the episodes the env node sent while the replay
    # node was down (to its dead subscription) were sent again to the restarted one. Each
    # env node incarnation's episodes are held without a gap, and the last one's all of them.
    _, admission = read_held(str(run_dir / "checkpoints" / "replay.npz"), "FetchReach-v4")
    held = {key: (seen.prefix, seen.above) for key, seen in admission.seen.items()}
    assert len(held) == 2 and all(not above for _, above in held.values()), held
    resends = RESENDS.findall(env_log.split("restart 1 of env_node_0")[1])
    assert resends, env_log[-3000:]
    measured("after the replay node's restart: " + "; ".join(resends))
    last_published = re.findall(r"stopping: published (\d+) episodes \(incarnation (\d+)\)",
                                env_log)[-1]
    published, incarnation = int(last_published[0]), int(last_published[1])
    assert 0 <= published - held[("env_node_0", incarnation)][0] <= 2, (published, held)


def test_a_node_that_keeps_failing_ends_the_run_with_the_reason(processes, tmp_path):
    """A failure only the node's machine can tell (no CUDA device here) is retried, then
    ends the run with the reason."""
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device: device=cuda would not fail")
    run_dir = tmp_path / "failing"
    result = run_script(processes, run_dir, "--set", "learner_node.device=cuda",
                        "--max-restarts", "1", timeout=300)
    assert result.returncode == 1
    assert "learner_node exited with code 1; restarting it in 1 s" in result.stderr
    assert "learner_node exited with code 1 and has failed 2 times" in result.stderr
    assert "torch.cuda.is_available() is False" in result.stderr  # the log's tail is shown
    assert_all_stopped(run_dir, ["replay_node", "learner_node", "env_node_0"])


def test_a_careless_config_is_refused_once_before_any_node_starts(processes, tmp_path):
    for override, reason in (("all.env_id=FetchNope-v4", "unknown env id 'FetchNope-v4'"),
                             ("learner_node.batchsize=256", "did you mean batch_size?"),
                             ("learner_node.batch_size=-256", "batch_size must be >= 1")):
        run_dir = tmp_path / override.split("=")[0]
        result = run_script(processes, run_dir, "--set", override, timeout=120)
        assert result.returncode == 2 and "config refused" in result.stderr, result.stderr
        assert reason in result.stderr
        assert not (run_dir / "pids").exists()  # no node was started


def test_run_script_refuses_a_used_run_folder_without_resume(processes, tmp_path):
    run_dir = tmp_path / "used"
    run_dir.mkdir()
    (run_dir / "progress.csv").write_text("epoch,test_success_rate\n0,0.5\n")
    out = run_script(processes, run_dir, timeout=60)
    assert out.returncode == 2
    assert "add --resume" in out.stderr
    assert (run_dir / "progress.csv").read_text() == "epoch,test_success_rate\n0,0.5\n"


def test_strangers_on_the_domain_change_nothing_that_is_learned(processes, ros_client,
                                                                tmp_path):
    """Attacks from another process on the domain, into a live run: in-bound
    extreme episodes from an "intruder", episodes spoofing env_node_0 (its real incarnation,
    sequences 1000-1099) with a tag made without the run's key, episodes of another run, a
    forged policy and forged service requests, besides a poisoned and a duplicated episode
    made with the run's own key (a faulty node of the run). Every one is refused with its
    reason, logged in full once per kind (then in summaries), counted in ReplayStats; the run learns
    as a clean one, each epoch taking exactly its own episodes."""
    from cdp_msgs.msg import Episode, PolicyParams, ReplayStats
    from cdp_msgs.srv import RefitDensity, SampleBatch
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from cdp_bridge.auth import MessageAuth
    from cdp_bridge.convert import POLICY_QOS
    from cdp_core.auth import new_run_key

    run_dir = tmp_path / "strangers"
    ns = run_namespace(run_dir)
    run_auth = MessageAuth(ensure_run_key(str(run_dir)))  # what the run's own nodes hold
    seen = ros_client.subscribe(Episode, f"{ns}/episodes")
    stats = ros_client.subscribe(ReplayStats, f"{ns}/replay_stats")
    qos = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)
    pub = ros_client.node.create_publisher(Episode, f"{ns}/episodes", qos)
    policy_pub = ros_client.node.create_publisher(PolicyParams, f"{ns}/policy", POLICY_QOS)
    proc = processes.popen([RUN, REACH, "--run-dir", str(run_dir),
                            "--set", "learner_node.n_epochs=4"],
                           stdout=open(tmp_path / "run.out", "w"), stderr=-2)
    wait_until(lambda: len(seen) >= 4 and pub.get_subscription_count() >= 3, 240,
               what="episodes flowing and the replay node and learner subscribed")
    real = seen[1]

    def copy(**change):
        msg = Episode(**{f: getattr(real, f) for f in real.get_fields_and_field_types()})
        for name, value in change.items():
            setattr(msg, name, value)
        return msg

    n_obs, n_goal, n_act = len(real.observations), len(real.achieved_goals), len(real.actions)
    extreme = dict(observations=[99.0] * n_obs, achieved_goals=[9.9] * n_goal,
                   desired_goals=[9.9] * n_goal, actions=[0.99] * n_act)
    for k in range(20):  # in-bound extremes, unsigned
        pub.publish(copy(source="intruder", sequence=k, run_id="", auth=[], **extreme))
    forger = MessageAuth(new_run_key())

    def spoof(msg):  # this run's id, a tag made without its key
        forger.sign(msg).run_id = run_auth.run_id
        return msg

    for k in range(1000, 1100):  # env_node_0 spoofed
        pub.publish(spoof(copy(sequence=k, **extreme)))
    for k in range(5):  # another run's episodes (its own key and id)
        pub.publish(forger.sign(copy(sequence=2000 + k)))
    pub.publish(run_auth.sign(copy(sequence=3000, source="intruder")))  # not an env node
    pub.publish(run_auth.sign(copy(sequence=10_000, achieved_goals=[1e30] * n_goal)))
    pub.publish(real)  # the same (source, incarnation, sequence) once more
    policy_pub.publish(forger.sign(PolicyParams(version=999, env_id="FetchReach-v4")))
    refit = ros_client.node.create_client(RefitDensity, f"{ns}/refit_density")
    sample = ros_client.node.create_client(SampleBatch, f"{ns}/sample_batch")
    assert refit.wait_for_service(timeout_sec=30) and sample.wait_for_service(timeout_sec=30)
    answers = [ros_client.call(refit, RefitDensity.Request(epoch=-2 ** 63)),
               ros_client.call(sample, spoof(sample_request(64, RUN_HER)))]
    assert [a.success for a in answers] == [False, False]
    assert "no run id" in answers[0].message and "forged" in answers[1].message
    # An answer from the replay node, made for a request of the run, verifies for it only.
    request = run_auth.sign(sample_request(64, RUN_HER))
    answer = ros_client.call(sample, request)
    assert answer.success and run_auth.problem(answer, bytes(request.auth)) == ""
    again = ros_client.call(sample, request)  # recorded and sent again
    assert not again.success and "a repeat of an earlier request" in again.message

    assert proc.wait(timeout=600) == 0, (tmp_path / "run.out").read_text()[-3000:]
    replay_log = (run_dir / "logs" / "replay_node.log").read_text()
    assert "refused episode 0 from 'intruder': not authenticated (no run id" in replay_log
    assert "refused episode 1000 from 'env_node_0': forged or altered" in replay_log
    # The first of each kind in full, the others in one summary line per 10 s.
    assert replay_log.count("from 'env_node_0': forged or altered") == 1
    summaries = re.findall(r"refused (\d+) messages in the last \d+ s \(\d+ in all\): (.*)",
                           replay_log)
    assert summaries and any("episode: forged or altered" in kinds
                             and "'env_node_0 of run" in kinds for _, kinds in summaries), \
        summaries
    assert "from another run (run id" in replay_log
    assert "source 'intruder' is not one of this run's env nodes (env_node_0)" in replay_log
    assert "achieved_goals holds 1e+30, outside this task's bound" in replay_log
    assert f"duplicate: episode {real.sequence} of 'env_node_0'" in replay_log
    final = stats[-1]
    assert final.refused_not_this_run == 20 + 100 + 5 + 2 + 1, final  # + RefitDensity, sample
    assert final.rejected_episodes == 3, final  # intruder-named, poisoned, duplicate
    learner_log = (run_dir / "logs" / "learner_node.log").read_text()
    # One line in full of each kind (unsigned, forged, another run's; not a sender of the
    # run, out of bounds, duplicate), the rest in summaries: the replay node's verdicts.
    assert learner_log.count("refused episode") == 3 + 3, learner_log[-3000:]
    for reason in ("source 'intruder' is not one of this run's env nodes",
                   "achieved_goals holds 1e+30", f"duplicate: episode {real.sequence} of"):
        assert reason in learner_log, reason
    env_log = (run_dir / "logs" / "env_node_0.log").read_text()
    assert "refused PolicyParams version 999" in env_log and "from another run" in env_log
    rows = read_csv(run_dir / "progress.csv")
    assert_reach_learned(rows)
    assert all(abs(n - CYCLES * 2) <= 2 for n in episodes_per_epoch(rows)), rows


def test_a_handful_of_in_bound_extreme_episodes_of_the_run_itself_changes_nothing_learned(
        processes, ros_client, tmp_path):
    """Bounded influence: five episodes made with the run's own key (what a faulty env node
    or a preloaded bag could bring), every value at the edge of the task's bounds, sent after
    the first epoch. They are authentic and in bounds, so both nodes take them (untrimmed,
    one such episode gave test success 0.0 for good); the learner's normalizers trim
    them, and the run learns as a clean one. Run with learner_node.norm_trim_episodes=0 this
    test fails (docs/testing.md)."""
    import torch
    from cdp_msgs.msg import Episode
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from cdp_bridge.auth import MessageAuth
    from cdp_core.agent import Agent
    from cdp_core.normalizer import RunningNormalizer

    run_dir = tmp_path / "handful"
    ns = run_namespace(run_dir)
    run_auth = MessageAuth(ensure_run_key(str(run_dir)))
    seen = ros_client.subscribe(Episode, f"{ns}/episodes")
    pub = ros_client.node.create_publisher(Episode, f"{ns}/episodes", QoSProfile(
        depth=50, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE))
    extra = os.environ.get("CDP_TEST_TRIM")  # to show the test fails without trimming
    # Source screening off: this tests the normalizers' own guarantee (screening would
    # refuse the five first: tests/integration/test_faulty_node.py).
    proc = processes.popen([RUN, REACH, "--run-dir", str(run_dir), "--set",
                            "learner_node.n_epochs=4", "--set", "all.outlier_threshold=0",
                            *(["--set", f"learner_node.norm_trim_episodes={extra}"]
                              if extra else [])],
                           stdout=open(tmp_path / "run.out", "w"), stderr=-2)
    csv = run_dir / "progress.csv"
    wait_until(lambda: csv.exists() and len(read_csv(csv)) >= 1 and
               pub.get_subscription_count() >= 2, 300, what="the first epoch done")
    real = seen[-1]
    n_obs, n_goal, n_act = len(real.observations), len(real.achieved_goals), len(real.actions)
    for k in range(5):
        msg = Episode(**{f: getattr(real, f) for f in real.get_fields_and_field_types()})
        msg.sequence = 20_000 + k
        msg.observations, msg.actions = [99.0] * n_obs, [0.99] * n_act
        msg.achieved_goals, msg.desired_goals = [9.9] * n_goal, [9.9] * len(real.desired_goals)
        pub.publish(run_auth.sign(msg))
    assert proc.wait(timeout=600) == 0, (tmp_path / "run.out").read_text()[-3000:]
    replay_log = (run_dir / "logs" / "replay_node.log").read_text()
    learner_log = (run_dir / "logs" / "learner_node.log").read_text()
    assert "refused episode" not in replay_log + learner_log  # taken: authentic, in bounds
    memory, _ = read_held(str(run_dir / "checkpoints" / "replay.npz"), "FetchReach-v4")
    o = memory.buffer.o[:memory.buffer.size]
    assert int((o.max(axis=(1, 2)) == np.float32(99.0)).sum()) == 5  # all five held
    agent = torch.load(run_dir / "checkpoints" / "latest.pt", weights_only=True)["agent"]
    norm = RunningNormalizer(real.obs_dim)
    Agent._load_normalizer(norm, agent["obs_normalizer"])
    assert norm.std.max() < 1.0 and np.abs(norm.mean).max() < 5.0, (norm.mean, norm.std)
    assert_reach_learned(read_csv(csv))


def test_every_node_reports_on_diagnostics_and_a_stopped_env_node_is_restarted(
        processes, ros_client, tmp_path):
    """SIGSTOP of an env node mid-run: the supervisor sees it go silent on /diagnostics, kills
    it and starts it again, the other env node keeps training going, and the run finishes."""
    import socket

    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

    diagnostics = ros_client.subscribe(DiagnosticArray, "/diagnostics")
    run_dir = tmp_path / "hang"
    out = tmp_path / "run.out"
    proc = processes.popen([RUN, REACH, "--run-dir", str(run_dir), "--workers", "2",
                            "--hang-timeout-s", "20", "--set", "learner_node.n_epochs=4",
                            # 20 test episodes: a stopped env node costs the run seeds and
                            # time, and 10 tests of a 3-epoch policy once showed 0.3/0.8/0.7
                            "--set", "learner_node.test_episodes=20"],
                           stdout=open(out, "w"), stderr=-2)
    names = ["replay_node", "learner_node", "env_node_0", "env_node_1"]

    ns = run_namespace(run_dir)

    def latest():  # this run's nodes (another test's run may share the domain)
        return {s.name[len(ns) + 1:]: s for m in list(diagnostics) for s in m.status
                if s.name.startswith(ns + "/")}

    wait_until(lambda: set(names) <= set(latest()), 120, what="a report of every node")
    pids = pids_of(run_dir)
    for name, status in latest().items():
        values = {kv.key: kv.value for kv in status.values}
        assert status.level == DiagnosticStatus.OK, (name, status.message)
        assert status.hardware_id == socket.gethostname()
        assert int(values["pid"]) == pids[name]
        assert float(values["loop_age_s"]) < 20
    assert "episodes_published" in {kv.key for kv in latest()["env_node_0"].values}
    assert "rejected_episodes" in {kv.key for kv in latest()["replay_node"].values}

    csv_path = run_dir / "progress.csv"
    wait_until(lambda: csv_path.exists() and len(read_csv(csv_path)) >= 1, 300, what="epoch 0")
    victim = pids["env_node_1"]
    os.kill(victim, signal.SIGSTOP)
    wait_until(lambda: pids_of(run_dir)["env_node_1"] != victim, 60, what="env_node_1 restarted")
    assert not alive(victim)
    assert proc.wait(timeout=600) == 0, out.read_text()[-3000:]
    text = out.read_text()
    assert re.search(rf"env_node_1 \(pid {victim}\) is hung: no progress on /diagnostics", text)
    assert "env_node_1 was killed as hung" in text and "training finished" in text
    rows = read_csv(csv_path)
    assert [r["epoch"] for r in rows] == [0, 1, 2, 3]
    assert_reach_learned(rows)
    # The update-to-data ratio held through the stop: each epoch took its cycles' episodes.
    assert all(abs(n - CYCLES * 4) <= 4 for n in episodes_per_epoch(rows)), rows
    assert_all_stopped(run_dir, names)


def test_a_hand_cdp_smoke_run_refits_on_707_dim_trajectories_and_finishes(processes, tmp_path):
    """The paper's HandManipulateEgg config with CDP at the paper-smoke suite's sizes."""
    from cdp_tools import suite

    smoke = suite.SUITES["paper-smoke"]
    run_dir = tmp_path / "hand"
    result = run_script(processes, run_dir, *smoke.run_args, "--set", "learner_node.n_epochs=2",
                        configs=smoke.config("HandManipulateEgg-v1", "cdp", ROOT), timeout=600)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    rows = read_csv(run_dir / "progress.csv")
    assert [r["epoch"] for r in rows] == [0, 1]
    # 3 cycles x 4 episodes an epoch, give or take the env node's one batch of lead
    assert all(abs(n - 12) <= 4 for n in episodes_per_epoch(rows)), rows
    learner_log = (run_dir / "logs" / "learner_node.log").read_text()
    fits = re.findall(r"density refit: (\d+) trajectories", learner_log)
    assert fits and int(fits[0]) >= 12, learner_log[-2000:]
    replay_log = (run_dir / "logs" / "replay_node.log").read_text()
    assert "HandManipulateEgg-v1" in replay_log and "method cdp" in replay_log


@pytest.mark.parametrize("task", ["HandReach-v3", "PointMaze_UMaze-v3", "AntMaze_UMaze-v5"])
def test_a_task_beyond_the_paper_trains_with_cdp_at_smoke_sizes(task, processes, tmp_path):
    """The tasks-smoke suite's runs (2 tiny epochs, CDP refits on the task's trajectories)."""
    from cdp_tools import suite

    smoke = suite.SUITES["tasks-smoke"]
    assert task in smoke.tasks
    run_dir = tmp_path / task
    result = run_script(processes, run_dir, *smoke.run_args, "--set", "learner_node.n_epochs=2",
                        configs=smoke.config(task, "cdp", ROOT), timeout=600)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    rows = read_csv(run_dir / "progress.csv")
    assert [r["epoch"] for r in rows] == [0, 1]
    assert all(abs(n - 12) <= 4 for n in episodes_per_epoch(rows)), rows
    replay_log = (run_dir / "logs" / "replay_node.log").read_text()
    assert f"serving {task} as announced by env_node_0" in replay_log
    assert re.search(r"epoch 0: fitted on \d+ trajectories", replay_log), replay_log[-2000:]
    assert "rejected" not in replay_log


def test_two_runs_on_one_domain_both_learn_as_alone_and_one_run_started_twice_is_refused(
        processes, tmp_path):
    """Two runs at once on one ROS domain: each in its own namespace with its own key, each
    epoch takes only its own episodes and both learn. Starting part of a run that is live
    already (its folder again) is refused, naming the live node, and starts no node."""
    dirs = [tmp_path / "first", tmp_path / "second"]

    def start(run_dir):
        # 20 test episodes: a policy of 3 epochs fails some, and 10 would say too little;
        # 4 epochs, as the other short FetchReach runs get (one run read 0.0 0.75 0.75 in 3,
        # below the 0.8 that assert_reach_learned asks)
        return processes.popen([RUN, REACH, "--run-dir", str(run_dir), "--set",
                                "learner_node.n_epochs=4", "--set",
                                "learner_node.test_episodes=20"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)

    runs = [start(dirs[0])]
    log = dirs[0] / "logs" / "learner_node.log"
    wait_until(lambda: log.exists() and "cycle" in log.read_text(), 240, interval=0.5,
               what="the first run training")
    runs.append(start(dirs[1]))  # its start hears the first run, and goes on
    before = (dirs[0] / "pids").read_text()
    twice = run_script(processes, dirs[0], "--nodes", "env_node_0", "--resume", timeout=120)
    assert twice.returncode == 2, twice.stdout[-2000:] + twice.stderr[-2000:]
    assert "is already live on ROS_DOMAIN_ID" in twice.stderr
    assert "env_node_0 (host" in twice.stderr
    assert (dirs[0] / "pids").read_text() == before  # none of its nodes started
    outputs = [run.communicate(timeout=600) for run in runs]
    for run, (out, err), run_dir in zip(runs, outputs, dirs):
        assert run.returncode == 0, out[-2000:] + err[-2000:]
        rows = read_csv(run_dir / "progress.csv")
        assert [r["epoch"] for r in rows] == [0, 1, 2, 3]
        assert_reach_learned(rows)
        assert all(abs(n - CYCLES * 2) <= 2 for n in episodes_per_epoch(rows)), rows
        for name in ("replay_node", "learner_node", "env_node_0"):
            text = (run_dir / "logs" / f"{name}.log").read_text()
            assert "another run" not in text and "restarted learner" not in text, text[-2000:]
    assert "other runs are live on ROS_DOMAIN_ID" in outputs[1][1]
