"""Two "hosts" on this machine: network namespaces joined by a veth pair, with a link that
can be cut or made lossy. Used by the namespace tests and bench/bench_hosts.py to run a
stack split over hosts without other machines (needs root: `ip netns`, `tc`).

The kernel here has no netem qdisc, so frame loss is made with an htb qdisc whose
classic-BPF filter (`ld rand`) sends a random share of the frames to a class that queues
nothing (pfifo limit 0), on both ends of the link.
"""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys

MULTICAST = "224.0.0.0/4"  # DDS discovery is multicast: routed over the veth


def episodes_published(diagnostics_echo: str) -> int | None:
    """An env node's episodes_published from `ros2 topic echo /diagnostics --once` output
    (None when the echo holds none: no env node answered)."""
    found = re.search(r"key: episodes_published\s+value: '(\d+)'", diagnostics_echo)
    return int(found.group(1)) if found else None


class NamespacesUnavailable(RuntimeError):
    """`ip netns` is not permitted here (not root, or no network namespaces)."""


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


def tc(ns: str, *args: str) -> None:
    out = subprocess.run(["ip", "netns", "exec", ns, "tc", *args], capture_output=True,
                         text=True)
    if out.returncode != 0:
        raise RuntimeError(f"tc {' '.join(args)} in {ns}: {out.stderr.strip()}")


def loss_filter(fraction: float) -> str:
    """Classic BPF bytecode: match (drop) a frame with probability `fraction`."""
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"loss fraction must be in [0, 1), not {fraction}")
    threshold = int(fraction * 2**32)
    random_load = 2**32 - 4096 + 56  # SKF_AD_OFF + SKF_AD_RANDOM, as an unsigned k
    # ld rand; if rand >= threshold: return 0 (no match: the default class); else match.
    return f"4,32 0 0 {random_load},53 0 1 {threshold},6 0 0 0,6 0 0 4294967295"


class TwoHosts:
    """Namespaces A (10.<subnet>.0.1) and B (.2) on one link; removed, with every process
    this object started, on exit. `exec(host)` is the prefix that runs a command on a host.

    delay_s > 0: the link goes through a third namespace whose forwarder (`forward`) holds
    every frame for delay_s each way; otherwise A and B are one veth pair."""

    def __init__(self, tag: str | None = None, subnet: int = 231, delay_s: float = 0.0):
        tag = tag or str(os.getpid() % 100000)
        self.names = {"A": f"cdp{tag}a", "B": f"cdp{tag}b"}
        self.devices = {"A": f"cdp{tag}va", "B": f"cdp{tag}vb"}
        self.addresses = {"A": f"10.{subnet}.0.1", "B": f"10.{subnet}.0.2"}
        self.delay_s = delay_s
        self.middle = f"cdp{tag}m" if delay_s > 0 else None
        self.forwarder: subprocess.Popen | None = None

    def __enter__(self) -> "TwoHosts":
        try:
            ip("netns", "add", self.names["A"])
        except (OSError, subprocess.CalledProcessError) as err:
            raise NamespacesUnavailable(
                f"cannot create a network namespace here: {getattr(err, 'stderr', err)}")
        try:
            self._build()
        except BaseException:
            self.remove()
            raise
        return self

    def _build(self) -> None:
        ip("netns", "add", self.names["B"])
        if self.middle is None:
            ip("link", "add", self.devices["A"], "netns", self.names["A"], "type", "veth",
               "peer", "name", self.devices["B"], "netns", self.names["B"])
        else:
            ip("netns", "add", self.middle)
            ends = []
            for host in ("A", "B"):
                end = self.devices[host] + "m"
                ip("link", "add", self.devices[host], "netns", self.names[host], "type", "veth",
                   "peer", "name", end, "netns", self.middle)
                ip("-n", self.middle, "link", "set", end, "promisc", "on", "up")
                ends.append(end)
            self.forwarder = subprocess.Popen(
                ["ip", "netns", "exec", self.middle, sys.executable, os.path.abspath(__file__),
                 "forward", *ends, str(self.delay_s)], start_new_session=True)
        for host in ("A", "B"):
            ns, dev = self.names[host], self.devices[host]
            ip("-n", ns, "addr", "add", f"{self.addresses[host]}/24", "dev", dev)
            ip("-n", ns, "link", "set", "lo", "up")
            ip("-n", ns, "link", "set", dev, "up")
            ip("-n", ns, "route", "add", MULTICAST, "dev", dev)

    def __exit__(self, *exc) -> None:
        self.remove()

    def remove(self) -> None:
        if self.forwarder is not None and self.forwarder.poll() is None:
            os.killpg(self.forwarder.pid, signal.SIGKILL)
            self.forwarder.wait()
        ours = [*self.names.values(), *([self.middle] if self.middle else [])]
        for ns in ours:
            ip("netns", "del", ns, check=False)
        left = set(ours) & set(ip("netns", "list").stdout.split())
        if left:
            raise RuntimeError(f"namespaces left behind: {sorted(left)}")

    def exec(self, host: str) -> list[str]:
        return ["ip", "netns", "exec", self.names[host]]

    def set_loss(self, fraction: float) -> None:
        """Drop this share of the frames leaving each end of the link (0: a clean link)."""
        for host in ("A", "B"):
            ns, dev = self.names[host], self.devices[host]
            subprocess.run(["ip", "netns", "exec", ns, "tc", "qdisc", "del", "dev", dev, "root"],
                           capture_output=True)
            if fraction == 0.0:
                continue
            tc(ns, "qdisc", "add", "dev", dev, "root", "handle", "1:", "htb", "default", "10")
            for cls in ("1:10", "1:20"):
                tc(ns, "class", "add", "dev", dev, "parent", "1:", "classid", cls, "htb",
                   "rate", "10gbit")
            tc(ns, "qdisc", "add", "dev", dev, "parent", "1:20", "pfifo", "limit", "0")
            tc(ns, "filter", "add", "dev", dev, "parent", "1:", "protocol", "all", "prio", "1",
               "bpf", "bytecode", loss_filter(fraction), "flowid", "1:20")

    def dropped(self) -> int:
        """Frames dropped so far by set_loss on both ends."""
        total = 0
        for host in ("A", "B"):
            out = subprocess.run(["ip", "netns", "exec", self.names[host], "tc", "-s", "qdisc",
                                  "show", "dev", self.devices[host]], capture_output=True,
                                 text=True).stdout
            for block in out.split("qdisc ")[1:]:
                if block.startswith("pfifo"):
                    total += int(block.split("dropped ")[1].split(",")[0])
        return total

    def cut(self) -> None:
        ip("-n", self.names["A"], "link", "set", self.devices["A"], "down")

    def reconnect(self) -> None:
        ip("-n", self.names["A"], "link", "set", self.devices["A"], "up")
        ip("-n", self.names["A"], "route", "replace", MULTICAST, "dev", self.devices["A"])


def without_udp_checksum(frame: bytes) -> bytes:
    """A veth leaves a UDP checksum for the "hardware" to finish, so a frame copied out of
    it carries a wrong one. UDP over IPv4 allows 0 (no checksum): set that."""
    if len(frame) < 34 or frame[12:14] != b"\x08\x00" or frame[23] != 17:
        return frame
    if ((frame[20] << 8) | frame[21]) & 0x1FFF:  # a later IP fragment: no UDP header
        return frame
    at = 14 + (frame[14] & 0x0F) * 4 + 6
    return frame[:at] + b"\x00\x00" + frame[at + 2:]


def forward(dev_a: str, dev_b: str, delay_s: float) -> None:
    """Bridge two interfaces, delaying every frame by delay_s each way (run inside the
    middle namespace; stops when killed). Outgoing copies of its own frames are skipped."""
    import heapq
    import select
    import socket
    import time

    eth_all = 0x0003
    outgoing = 4  # PACKET_OUTGOING
    socks = {}
    for dev in (dev_a, dev_b):
        s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(eth_all))
        s.bind((dev, 0))
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        s.setblocking(False)
        socks[dev] = s
    other = {socks[dev_a]: socks[dev_b], socks[dev_b]: socks[dev_a]}
    queue: list[tuple[float, int, socket.socket, bytes]] = []
    order = 0
    while True:
        timeout = max(0.0, queue[0][0] - time.monotonic()) if queue else 1.0
        ready, _, _ = select.select(list(other), [], [], timeout)
        now = time.monotonic()
        for s in ready:
            while True:
                try:
                    frame, address = s.recvfrom(65536)
                except BlockingIOError:
                    break
                if address[2] == outgoing:
                    continue
                frame = without_udp_checksum(frame)
                order += 1
                heapq.heappush(queue, (now + delay_s, order, other[s], frame))
        while queue and queue[0][0] <= time.monotonic():
            _, _, out, frame = heapq.heappop(queue)
            try:
                out.send(frame)
            except OSError:
                pass  # a full device queue drops the frame, as a switch would


if __name__ == "__main__":
    if len(sys.argv) != 5 or sys.argv[1] != "forward":
        sys.exit("usage: netns.py forward DEV_A DEV_B DELAY_S")
    forward(sys.argv[2], sys.argv[3], float(sys.argv[4]))
