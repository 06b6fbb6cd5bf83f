"""A run split over two "hosts": network namespaces joined by a veth pair that this test
creates (the replay node and the learner in one, the env node in the other, DDS over UDP
between them), started with scripts/run.sh --nodes as docs/networking.md says. FetchReach
trains across them through a 30 s link cut, and under 5% frame loss: no deadlock, and every
episode the env node published is held. Skipped, with the reason, where `ip netns` is not
permitted. Every namespace is removed at the end (cdp_tools.netns checks)."""
import os
import re
import signal
import subprocess
import time

import pytest

from cdp_core.replay import read_held
from cdp_core.training import read_csv
from cdp_tools.netns import NamespacesUnavailable, TwoHosts, episodes_published
from conftest import RESENDS, ROOT, assert_reach_learned, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(900)]
RUN = os.path.join(ROOT, "scripts", "run.sh")
REACH = os.path.join(ROOT, "config", "FetchReach-v4.yaml")


@pytest.fixture
def two_hosts():
    """Host A (10.231.0.1) and host B (10.231.0.2) on one veth link (cdp_tools.netns)."""
    try:
        with TwoHosts(subnet=231) as hosts:
            yield hosts
    except NamespacesUnavailable as err:
        pytest.skip(str(err))


def host_dirs(tmp_path):
    """Host A's and host B's run folders, B given A's run key as docs/networking.md says (the
    key made on A, copied owner-only to B): both parts are one run, in one namespace."""
    import shutil

    from cdp_core.auth import KEY_FILE, ensure_run_key

    learner_dir, env_dir = tmp_path / "host_a", tmp_path / "host_b"
    learner_dir.mkdir()
    env_dir.mkdir()
    ensure_run_key(str(learner_dir))
    shutil.copy2(learner_dir / KEY_FILE, env_dir / KEY_FILE)
    return learner_dir, env_dir


def start_part(processes, hosts, host, run_dir, nodes, out, *args, profile=None):
    env = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET",
           **({"FASTRTPS_DEFAULT_PROFILES_FILE": str(profile)} if profile else {})}
    return processes.popen(hosts.exec(host) + [RUN, REACH, "--workers", "1", "--nodes", nodes,
                                               "--run-dir", str(run_dir),
                                               "--set", "learner_node.test_episodes=20", *args],
                           env=env, stdout=open(out, "w"), stderr=subprocess.STDOUT)


def stop_host_b(proc, limit_s: float = 60.0) -> str:
    """Ctrl-C to host B's part (it ends that way, README): SIGINT to its whole process group,
    as a terminal sends it. (SIGINT to run.sh alone is no stop: a test run started in the
    background hands its children SIGINT ignored, which bash cannot trap.) Fails, listing the
    part's processes, if the part has not stopped within limit_s; else says how long it took."""
    pgid = os.getpgid(proc.pid)
    sent = time.monotonic()
    os.killpg(pgid, signal.SIGINT)
    try:
        proc.wait(timeout=limit_s)
    except subprocess.TimeoutExpired:
        group = subprocess.run(["ps", "-o", "pid,stat,wchan:24,etime,args", "-g", str(pgid)],
                               capture_output=True, text=True)
        raise AssertionError(f"host B not stopped {limit_s:.0f} s after Ctrl-C; its group:\n"
                             f"{group.stdout}") from None
    return f"host B stopped {time.monotonic() - sent:.1f} s after Ctrl-C"


def stored_sequences(run_dir) -> dict:
    """{(source, incarnation): (count below which all are held, the numbers held above it)}
    of the episodes the replay node holds, read back the way its restart reads them."""
    memory, admission = read_held(os.path.join(run_dir, "checkpoints", "replay.npz"),
                                  "FetchReach-v4")
    assert memory.buffer.stored_total == sum(
        s.prefix + len(s.above) for s in admission.seen.values())
    return {key: (s.prefix, s.above) for key, s in admission.seen.items()}


def published_on_b(processes, hosts) -> int:
    """What host B's env node has published, from its own /diagnostics, read on host B (it
    is idle once host A's part has ended: its lead is spent and no new policy comes)."""
    echo = processes.run(hosts.exec("B") + ["ros2", "topic", "echo", "/diagnostics", "--once"],
                         timeout=120, env={"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"})
    published = episodes_published(echo.stdout)
    assert published is not None, echo.stdout[-2000:] + echo.stderr[-2000:]
    return published


def check_nothing_lost(learner_dir, published):
    """Every episode host B published is held, with no gap; none was written off."""
    learner_log = (learner_dir / "logs" / "learner_node.log").read_text()
    written_off = sum(int(n) for n in re.findall(
        r"(\d+) episodes of this cycle have not arrived", learner_log))
    stored = stored_sequences(learner_dir)
    assert len(stored) == 1, stored  # one env node, one incarnation
    (held, holes), = stored.values()
    replay_log = (learner_dir / "logs" / "replay_node.log").read_text()
    assert "have not arrived" not in replay_log and not holes
    # At most the env node's last batch, sent as the run ended, came after the replay node
    # had stopped.
    assert 0 <= published - held <= 2 and written_off == 0, (published, held, written_off)
    return held


def test_a_run_over_two_hosts_trains_and_survives_a_30_s_link_cut(processes, two_hosts,
                                                                 tmp_path, measured):
    hosts = two_hosts
    learner_dir, env_dir = host_dirs(tmp_path)
    host_a = start_part(processes, hosts, "A", learner_dir, "replay_node,learner_node",
                        tmp_path / "a.out", "--set", "learner_node.n_epochs=4")
    host_b = start_part(processes, hosts, "B", env_dir, "env_node_0", tmp_path / "b.out")
    csv_path = learner_dir / "progress.csv"

    def epochs():
        return len(read_csv(csv_path)) if csv_path.exists() else 0

    wait_until(lambda: epochs() >= 1, 300, what="epoch 0 across the link")
    hosts.cut()
    cut_at = time.monotonic()
    time.sleep(30)
    hosts.reconnect()
    assert host_a.wait(timeout=600) == 0, (tmp_path / "a.out").read_text()[-3000:]
    finished = time.monotonic()
    published = published_on_b(processes, hosts)
    stopped = stop_host_b(host_b)

    rows = read_csv(csv_path)
    assert [r["epoch"] for r in rows] == [0, 1, 2, 3]
    assert_reach_learned(rows)
    # Reliable delivery bridged the cut (the participants' lease outlasts it).
    held = check_nothing_lost(learner_dir, published)
    measured(f"finished {finished - cut_at:.0f} s after the cut began; published {published}, "
             f"held {held}; {stopped}")


def test_a_run_over_two_hosts_trains_through_5_percent_frame_loss(processes, two_hosts,
                                                                  tmp_path, measured):
    """5% of the frames leaving either end of the link dropped, from the start: the shipped
    DDS profile repairs them (one-frame UDP messages, 100 ms heartbeats) and FetchReach
    trains as on a clean link, with every episode delivered."""
    hosts = two_hosts
    hosts.set_loss(0.05)
    learner_dir, env_dir = host_dirs(tmp_path)
    host_a = start_part(processes, hosts, "A", learner_dir, "replay_node,learner_node",
                        tmp_path / "a.out", "--set", "learner_node.n_epochs=4")
    host_b = start_part(processes, hosts, "B", env_dir, "env_node_0", tmp_path / "b.out")
    assert host_a.wait(timeout=600) == 0, (tmp_path / "a.out").read_text()[-3000:]
    published = published_on_b(processes, hosts)
    stopped = stop_host_b(host_b)
    dropped = hosts.dropped()
    assert dropped > 100, dropped  # the loss was real

    rows = read_csv(learner_dir / "progress.csv")
    assert [r["epoch"] for r in rows] == [0, 1, 2, 3]
    assert_reach_learned(rows)
    held = check_nothing_lost(learner_dir, published)
    measured(f"5% loss: {dropped} frames dropped, epochs "
             f"{[round(r['epoch_time_s'], 1) for r in rows]} s; published {published}, "
             f"held {held}; {stopped}")


def test_a_cut_longer_than_the_dds_lease_loses_no_episode(processes, two_hosts, tmp_path,
                                                          measured):
    """With the participant lease shortened to 8 s, a 25 s cut makes each side drop the
    other. When the link is back they find each other again, the env node sees the replay
    node's subscription return and resends its last batches, so the episodes that were in
    flight are held and the learner, which had missed them too, trains on without writing
    any off."""
    hosts = two_hosts
    shipped = open(os.path.join(ROOT, "config", "fastdds.xml")).read()
    assert "<sec>60</sec>" in shipped
    profile = tmp_path / "short_lease.xml"
    profile.write_text(shipped.replace("<sec>60</sec>", "<sec>8</sec>"))
    learner_dir, env_dir = host_dirs(tmp_path)
    host_a = start_part(processes, hosts, "A", learner_dir, "replay_node,learner_node",
                        tmp_path / "a.out", "--set", "learner_node.n_epochs=3",
                        profile=profile)
    host_b = start_part(processes, hosts, "B", env_dir, "env_node_0", tmp_path / "b.out",
                        profile=profile)
    csv_path = learner_dir / "progress.csv"
    wait_until(lambda: csv_path.exists() and len(read_csv(csv_path)) >= 1, 300,
               what="epoch 0 across the link")
    hosts.cut()
    time.sleep(25)
    hosts.reconnect()
    assert host_a.wait(timeout=600) == 0, (tmp_path / "a.out").read_text()[-3000:]
    published = published_on_b(processes, hosts)
    stopped = stop_host_b(host_b)

    rows = read_csv(csv_path)
    assert [r["epoch"] for r in rows] == [0, 1, 2]
    env_log = (env_dir / "logs" / "env_node_0.log").read_text()
    resends = RESENDS.findall(env_log)
    assert resends, env_log[-3000:]
    held = check_nothing_lost(learner_dir, published)
    measured(f"cut beyond the lease: published {published}, held {held}; {'; '.join(resends)}; "
             f"{stopped}")
