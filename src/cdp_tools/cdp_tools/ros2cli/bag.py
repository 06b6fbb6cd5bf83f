"""ros2 bag info | reindex, for the rosbag2 (MCAP) folders of cdp_core.bag."""
from __future__ import annotations

import os
import time

from cdp_core.bag import BagError, read_metadata, reindex

from .common import CliError


def _size(path: str) -> str:
    total = sum(os.path.getsize(os.path.join(path, n)) for n in os.listdir(path))
    for unit in ("B", "KiB", "MiB", "GiB"):
        if total < 1024 or unit == "GiB":
            return f"{total:.1f} {unit}" if unit != "B" else f"{total} B"
        total /= 1024
    return ""


def _stamp(ns: int) -> str:
    seconds = ns / 1e9
    return (time.strftime("%b %e %Y %H:%M:%S", time.gmtime(seconds))
            + f".{int(ns % 1_000_000_000) // 1_000_000:03d} ({seconds:.9f})")


def cmd_bag_info(args) -> int:
    try:
        info = read_metadata(args.bag)
    except BagError as err:
        raise CliError(str(err)) from None
    lines = [
        "Files:             " + ("\n                   ".join(f.path for f in info.files)),
        f"Bag size:          {_size(args.bag)}",
        "Storage id:        mcap",
        "ROS Distro:        jazzy",
        f"Duration:          {(info.end_ns - info.start_ns) / 1e9:.9f}s",
        f"Start:             {_stamp(info.start_ns)}",
        f"End:               {_stamp(info.end_ns)}",
        f"Messages:          {info.message_count}",
    ]
    topics = list(info.topics.values())
    for i, t in enumerate(topics):
        head = "Topic information: " if i == 0 else "                   "
        lines.append(f"{head}Topic: {t.name} | Type: {t.type} | Count: {t.count} | "
                     "Serialization Format: cdr")
    if not topics:
        lines.append("Topic information: ")
    print("\n".join(lines))
    return 0


def cmd_bag_reindex(args) -> int:
    try:
        info = reindex(args.bag)
    except BagError as err:
        raise CliError(str(err)) from None
    print(f"reindexed {args.bag}: {len(info.files)} file(s), {info.message_count} messages")
    return 0
