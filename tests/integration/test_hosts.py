"""A run split over two "hosts": network namespaces joined by a veth pair that this test
creates (the replay node and the learner in one, the env node in the other, DDS over UDP
between them), started with scripts/run.sh --nodes as README "Networking" says. FetchReach
trains across them on a clean link, then through a 30 s link cut: no deadlock, and every
episode the replay node accepted is held. Skipped, with the reason, where `ip netns` is not
permitted. Every namespace is removed at the end."""
import os
import re
import signal
import subprocess
import time

import pytest

from cdp_core.training import read_csv
from conftest import ROOT, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(900)]
RUN = os.path.join(ROOT, "scripts", "run.sh")
REACH = os.path.join(ROOT, "config", "FetchReach-v4.yaml")


def ip(*args, check=True):
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


@pytest.fixture
def two_hosts():
    """(namespace of host A, of host B, veth device in A): 10.231.0.1 and 10.231.0.2."""
    tag = f"{os.getpid() % 100000}"
    a, b, dev_a, dev_b = f"cdp{tag}a", f"cdp{tag}b", f"cdp{tag}va", f"cdp{tag}vb"
    try:
        ip("netns", "add", a)
    except (OSError, subprocess.CalledProcessError) as err:
        pytest.skip(f"cannot create a network namespace here: {getattr(err, 'stderr', err)}")
    try:
        ip("netns", "add", b)
        ip("link", "add", dev_a, "netns", a, "type", "veth", "peer", "name", dev_b, "netns", b)
        for ns, dev, addr in ((a, dev_a, "10.231.0.1/24"), (b, dev_b, "10.231.0.2/24")):
            ip("-n", ns, "addr", "add", addr, "dev", dev)
            ip("-n", ns, "link", "set", "lo", "up")
            ip("-n", ns, "link", "set", dev, "up")
            # DDS discovery is multicast: route it over the veth.
            ip("-n", ns, "route", "add", "224.0.0.0/4", "dev", dev)
        yield a, b, dev_a
    finally:
        for ns in (a, b):
            ip("netns", "del", ns, check=False)
        assert not {a, b} & set(ip("netns", "list").stdout.split()), "namespaces left behind"


def start_part(processes, ns, run_dir, nodes, out, *args):
    env = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"}
    return processes.popen(["ip", "netns", "exec", ns, RUN, REACH, "--workers", "1",
                            "--nodes", nodes, "--run-dir", str(run_dir), *args],
                           env=env, stdout=open(out, "w"), stderr=subprocess.STDOUT)


def stored_sequences(run_dir) -> dict:
    """{(source, incarnation): (count below which all are held, the numbers held above it)}
    of the episodes the replay node holds: its last snapshot's duplicate filter plus its
    episode log's keys, read back the way its restart reads them."""
    from cdp_core.envs import make_env, spec_of
    from cdp_core.episode import EpisodeAdmission
    from cdp_core.episode_log import EpisodeLog
    from cdp_core.replay import ReplayConfig, ReplayMemory
    from cdp_core.rewards import GoalReward

    env = make_env("FetchReach-v4")
    spec = spec_of(env, "FetchReach-v4")
    memory = ReplayMemory(spec, GoalReward.from_env(env), ReplayConfig())
    env.close()
    path = os.path.join(run_dir, "checkpoints", "replay.npz")
    memory.attach_log(EpisodeLog(path + ".episodes", spec))
    meta, _ = memory.recover(path)
    admission = EpisodeAdmission(spec)
    admission.restore((meta or {}).get("extra", {}).get("admission", []))
    for _, source, incarnation, sequence in memory.log.keys():
        admission.mark(source, incarnation, sequence)
    assert memory.buffer.stored_total == sum(
        s.prefix + len(s.above) for s in admission.seen.values())
    return {key: (s.prefix, s.above) for key, s in admission.seen.items()}


def test_a_run_over_two_hosts_trains_and_survives_a_30_s_link_cut(processes, two_hosts,
                                                                 tmp_path):
    a, b, dev_a = two_hosts
    learner_dir, env_dir = tmp_path / "host_a", tmp_path / "host_b"
    out_a, out_b = tmp_path / "a.out", tmp_path / "b.out"
    host_a = start_part(processes, a, learner_dir, "replay_node,learner_node", out_a,
                        "--set", "learner_node.n_epochs=4")
    host_b = start_part(processes, b, env_dir, "env_node_0", out_b)
    csv_path = learner_dir / "progress.csv"

    def epochs():
        return len(read_csv(csv_path)) if csv_path.exists() else 0

    wait_until(lambda: epochs() >= 1, 300, what="epoch 0 across the link")
    ip("-n", a, "link", "set", dev_a, "down")
    cut_at = time.monotonic()
    time.sleep(30)
    ip("-n", a, "link", "set", dev_a, "up")
    ip("-n", a, "route", "replace", "224.0.0.0/4", "dev", dev_a)
    assert host_a.wait(timeout=600) == 0, out_a.read_text()[-3000:]
    finished = time.monotonic()
    # What host B's env node has published, from its own /diagnostics, read on host B (it
    # is idle now: its lead is spent and no new policy comes).
    echo = processes.run(["ip", "netns", "exec", b, "ros2", "topic", "echo", "/diagnostics",
                          "--once"], timeout=120, env={"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"})
    found = re.search(r"key: episodes_published\s+value: '(\d+)'", echo.stdout)
    assert found, echo.stdout[-2000:] + echo.stderr[-2000:]
    published = [int(found.group(1))]
    host_b.send_signal(signal.SIGINT)  # host B's part ends with Ctrl-C (README); teardown
    # stops what is left of it (its stop has taken from seconds to minutes, not understood)

    rows = read_csv(csv_path)
    assert [r["epoch"] for r in rows] == [0, 1, 2, 3]
    assert rows[-1]["test_success_rate"] >= 0.9, [r["test_success_rate"] for r in rows]
    learner_log = (learner_dir / "logs" / "learner_node.log").read_text()
    written_off = sum(int(n) for n in re.findall(
        r"(\d+) episodes of this cycle have not arrived", learner_log))
    stored = stored_sequences(learner_dir)
    assert len(stored) == 1, stored  # one env node, one incarnation
    (held, holes), = stored.values()
    print(f"finished {finished - cut_at:.0f} s after the cut began; published {published[0]}, "
          f"held {held}, written off by the learner {written_off}")
    # Reliable delivery bridged the cut (the participants' lease outlasts it): no episode
    # is missing from what the replay node holds; at most the env node's last batch, sent
    # as the run ended, came after the replay node had stopped.
    replay_log = (learner_dir / "logs" / "replay_node.log").read_text()
    assert "have not arrived" not in replay_log and not holes
    assert 0 <= published[0] - held <= 2 and written_off == 0
