"""Every message fresh: a recorded message of the run, sent again, is never acted on (no ROS
import).

A tag (cdp_core.auth) proves that a message is the run's, not that it is new, and anyone on
the domain can record the run's traffic. Each message type is therefore bound to its moment:

- Episodes: (source, incarnation, sequence) is admitted once (cdp_core.episode), by the
  replay node and the learner, and both keep what they admitted across their restarts.
- PolicyParams: a follower (env node, robot driver, policy node) takes a policy only if its
  (learner incarnation, sequence) is above every one it took before (PolicyFollower), and, in
  a process that has just started and remembers nothing, not below the floor the learner
  confirmed to it over a signed challenge (srv/CurrentPolicy: a fresh nonce; the answer's tag
  covers the request's tag, so no recorded answer fits). Learner incarnations only rise
  (next_incarnation), so a restarted learner's first policy is above every policy of the one
  it replaces, and no clock needs to be trusted or synchronised.
- Test requests are policies, so each is taken once; a TestResult names the request it
  answers (learner incarnation, policy sequence) and the learner counts one per source for
  its open test only (TestLedger). A request lost on the way (a flood of recorded policies
  can push it out of a follower's queue) is asked again as a new publication; an env node
  that answered already sends its result again instead of running the test twice.
- Service requests carry a random nonce, refused when seen before.
- TaskSpec repeats are harmless: the first spec of a sender is its spec, another is refused.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass

Order = tuple[int, int]  # (incarnation, sequence)


def next_incarnation(path: str, now_ns: int | None = None) -> int:
    """A new incarnation for the process whose last one is stored in `path`: its start time
    in ns, or one above the stored one when the clock says less (a clock set back, a
    restart within the same ns). Written to `path` (replaced atomically, fsynced) before the
    caller signs anything with it, so each incarnation is above every earlier one."""
    now = time.time_ns() if now_ns is None else int(now_ns)
    last = 0
    try:
        with open(path) as f:
            last = int(f.read().strip() or 0)
    except FileNotFoundError:
        pass
    except (OSError, ValueError) as err:
        raise ValueError(f"cannot read the incarnation file {path}: {err}; a restarted "
                         "process must know its predecessor's incarnation to be told newer "
                         "(remove the file only for a new run)") from None
    incarnation = max(now, last + 1)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp"
    try:
        with open(tmp, "w") as f:
            f.write(f"{incarnation}\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:  # a full disk: no partial file left
        try:
            os.remove(tmp)
        except OSError:
            pass
        raise
    return incarnation


def describe(order: Order) -> str:
    return f"incarnation {order[0]}, publication {order[1]}"


class PolicyFollower:
    """The rule every follower of a run's policy applies.

    `judge` a verified PolicyParams by its (incarnation, sequence):
    - TAKE: above every policy taken and not below the confirmed floor: act with it;
    - HOLD: no floor confirmed yet (this process has not heard the learner's answer to its
      challenge): `hold` it; `confirm` gives back the newest held one if it is not below the
      floor then;
    - otherwise the reason it is refused (a repeat, or older than what is current).
    """

    TAKE = ""
    HOLD = "hold"

    def __init__(self):
        self.floor: Order | None = None
        self.newest: Order | None = None
        self.held: tuple[Order, object] | None = None

    @property
    def confirmed(self) -> bool:
        return self.floor is not None

    def judge(self, order: Order) -> str:
        order = (int(order[0]), int(order[1]))
        if self.newest is not None and order <= self.newest:
            what = "a repeat of" if order == self.newest else "older than"
            return (f"stale: {describe(order)} is {what} the newest policy taken "
                    f"({describe(self.newest)}): a recorded policy sent again")
        if self.floor is None:
            return self.HOLD
        if order < self.floor:
            return (f"stale: {describe(order)} is older than the learner's current policy "
                    f"({describe(self.floor)}, confirmed by its signed answer): one it has "
                    "replaced (a late joiner gets the topic's last two) or a recorded policy "
                    "sent again")
        return self.TAKE

    def take(self, order: Order) -> None:
        self.newest = (int(order[0]), int(order[1]))

    def hold(self, order: Order, item) -> None:
        """Keep the newest of the policies seen before the floor is known."""
        order = (int(order[0]), int(order[1]))
        if self.held is None or order > self.held[0]:
            self.held = (order, item)

    def confirm(self, floor: Order):
        """The learner's signed answer: take nothing below `floor` from now on. Returns the
        held policy if it is at or above the floor (to act with now), else None."""
        floor = (int(floor[0]), int(floor[1]))
        if self.floor is None or floor > self.floor:
            self.floor = floor
        held, self.held = self.held, None
        if held is not None and self.judge(held[0]) == self.TAKE:
            self.take(held[0])
            return held[1]
        return None


@dataclass(frozen=True)
class TestRequest:
    """A test the learner asked for: the epoch, the tested policy's version and the
    (incarnation, sequence) of the PolicyParams that asked."""

    __test__ = False  # not a pytest class

    epoch: int
    version: int
    incarnation: int
    sequence: int


class TestLedger:
    """Test results count once, for the test they answer: a result is counted only for the
    learner's open test (same learner incarnation, epoch and version, and the sequence of one
    of the PolicyParams that asked for it: the first request or one asking again), and one per
    source (a restarted env node that runs the test again, an env node that answers each time
    it is asked, or a recorded result sent again, is not counted twice)."""

    __test__ = False

    def __init__(self):
        self.open: TestRequest | None = None
        self.sequences: set[int] = set()  # of the PolicyParams that asked for the open test
        self.results: dict[str, tuple[int, float]] = {}

    def ask(self, request: TestRequest) -> None:
        """Opens the request's test; the same test asked again (a new publication of the same
        epoch's policy by the same learner) keeps the results it has."""
        r = self.open
        if r is not None and (r.epoch, r.version, r.incarnation) == (
                request.epoch, request.version, request.incarnation):
            self.sequences.add(int(request.sequence))
            return
        self.open, self.sequences, self.results = request, {int(request.sequence)}, {}

    def offer(self, source: str, epoch: int, version: int, learner_incarnation: int,
              sequence: int, episodes: int, success_rate: float) -> str:
        """'' when counted, else why not."""
        r = self.open
        if r is None or (epoch, version, learner_incarnation) != (
                r.epoch, r.version, r.incarnation) or int(sequence) not in self.sequences:
            want = ("no test is open" if r is None else
                    f"the open request is epoch {r.epoch}, version {r.version}, "
                    f"{describe((r.incarnation, r.sequence))}"
                    + (f" (asked again: publications {sorted(self.sequences)})"
                       if len(self.sequences) > 1 else ""))
            return (f"stale: answers epoch {epoch}, version {version}, "
                    f"{describe((learner_incarnation, sequence))}, but {want}")
        if source in self.results:
            return (f"duplicate: {source!r} already reported epoch {epoch} "
                    f"({self.results[source][0]} episodes)")
        self.results[source] = (int(episodes), float(success_rate))
        return ""

    def sources(self) -> list[str]:
        """Who has answered the open test."""
        return sorted(self.results)

    def episodes(self) -> int:
        return sum(n for n, _ in self.results.values())

    def close(self) -> tuple[float, int]:
        """(success rate, episodes) of the counted results; the request is closed."""
        total = self.episodes()
        rate = (sum(n * s for n, s in self.results.values()) / total) if total else float("nan")
        self.open, self.sequences, self.results = None, set(), {}
        return rate, total


class RequestWindow:
    """A service request is taken once, and only while fresh: made (by the client's clock,
    `sent_ns`) after this server process started and within the last `window_s`, and with a
    nonce not seen in that window. Both clocks must agree within `skew_s` (one host: the
    same clock); a recorded request is then refused whenever it comes, also by a restarted
    server, which remembers nothing of its predecessor's requests: it needs not, since each
    of those was made before it started. Memory: the nonces of the last window_s + skew_s."""

    def __init__(self, started_ns: int, window_s: float = 60.0, skew_s: float = 1.0,
                 clock=time.time_ns):
        self.started_ns = int(started_ns)
        self.window_ns = int(window_s * 1e9)
        self.skew_ns = int(skew_s * 1e9)
        self.clock = clock
        self.seen: dict[int, int] = {}  # nonce -> sent_ns, in arrival order

    def problem(self, nonce: int, sent_ns: int) -> str:
        """'' when the request is fresh (it is then remembered), else why not."""
        now = self.clock()
        self._forget(now)
        nonce, sent_ns = int(nonce), int(sent_ns)
        if sent_ns < self.started_ns - self.skew_ns:
            return (f"stale: made {(self.started_ns - sent_ns) / 1e9:.3f} s before this node "
                    "started: a recorded request sent again (or a clock more than "
                    f"{self.skew_ns / 1e9:g} s behind this host's)")
        if sent_ns < now - self.window_ns:
            return (f"stale: made {(now - sent_ns) / 1e9:.1f} s ago, more than the "
                    f"{self.window_ns / 1e9:g} s a request is good for: a recorded request")
        if sent_ns > now + self.skew_ns:
            return (f"made {(sent_ns - now) / 1e9:.3f} s in this host's future: the clocks "
                    f"differ by more than {self.skew_ns / 1e9:g} s")
        if nonce in self.seen:
            return f"a repeat of an earlier request (nonce {nonce}): replayed"
        self.seen[nonce] = sent_ns
        return ""

    def _forget(self, now: int) -> None:
        oldest = now - self.window_ns - self.skew_ns
        while self.seen:
            nonce = next(iter(self.seen))
            if self.seen[nonce] >= oldest:
                break
            del self.seen[nonce]
