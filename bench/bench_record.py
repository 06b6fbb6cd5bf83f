"""What recording costs the replay node: CPU time per accepted episode and bag bytes per
million environment steps, from real episodes (a recorded run's bag) written again through
the replay node's own recorder (cdp_bridge.bag.EpisodeRecorder: CDR, zstd MCAP chunks).

    scripts/bench.sh record --bag RUN_DIR/bag [--epoch-s 200] [--out bench/results/record.json]

--epoch-s: the wall time of the epoch to compare with (a FetchPush stack epoch: 800
episodes); the share printed is the recorder's CPU time for one epoch's episodes over it.
The A/B of whole stack epochs with and without --record is `scripts/bench.sh ab --baseline
. --this-args=--record`.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

from rclpy.serialization import deserialize_message

from cdp_bridge.bag import EPISODE_TYPE, STANDALONE_EPISODE_TOPIC, EpisodeRecorder
from cdp_core.bag import SPLIT_BYTES, read_messages, read_metadata
from cdp_msgs.msg import Episode
from cdp_tools.results import write_result

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bag", required=True, help="a recorded run's bag")
    ap.add_argument("--limit", type=int, default=4000, help="episodes to write (default 4000)")
    ap.add_argument("--epoch-s", type=float, default=0.0,
                    help="an epoch's wall time to compare with (s)")
    ap.add_argument("--out", default=os.path.join(ROOT, "bench", "results", "record.json"))
    args = ap.parse_args(argv)
    episodes = []
    for _topic, type_name, data, _t in read_messages(args.bag):
        if type_name == EPISODE_TYPE:
            episodes.append(deserialize_message(data, Episode))
            if len(episodes) == args.limit:
                break
    if not episodes:
        print(f"{args.bag} holds no Episode", file=sys.stderr)
        return 1
    horizon = episodes[0].horizon
    with tempfile.TemporaryDirectory() as tmp:
        recorder = EpisodeRecorder(os.path.join(tmp, "bag"), SPLIT_BYTES, STANDALONE_EPISODE_TOPIC)
        cpu, wall = time.process_time(), time.perf_counter()
        for msg in episodes:
            recorder.write(msg)
        recorder.close()
        cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
        size = sum(os.path.getsize(os.path.join(tmp, "bag", n))
                   for n in os.listdir(os.path.join(tmp, "bag")))
    n = len(episodes)
    per_episode_us = cpu / n * 1e6
    bytes_per_million_steps = size / (n * horizon) * 1e6
    raw = read_metadata(args.bag)
    result = {"bag": os.path.abspath(args.bag), "env_id": episodes[0].env_id,
              "episodes": n, "horizon": horizon, "cpu_s": cpu, "wall_s": wall,
              "cpu_us_per_episode": per_episode_us, "bag_bytes": size,
              "bag_mib_per_million_steps": bytes_per_million_steps / 2**20,
              "source_bag_messages": raw.message_count}
    print(f"[record] {n} {episodes[0].env_id} episodes (T={horizon}): {per_episode_us:.0f} us "
          f"CPU each, {size / n / 1024:.1f} KiB each in the bag, "
          f"{bytes_per_million_steps / 2**20:.1f} MiB per million steps")
    if args.epoch_s > 0:
        per_epoch = per_episode_us * 800 / 1e6
        result["share_of_epoch"] = per_epoch / args.epoch_s
        print(f"[record] 800 episodes (a FetchPush epoch): {per_epoch:.2f} s CPU, "
              f"{100 * per_epoch / args.epoch_s:.2f}% of a {args.epoch_s:.0f} s epoch")
    write_result(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
