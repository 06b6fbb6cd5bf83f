"""The ROS side of cdp_core.bag: record the replay node's accepted episodes as CDR."""
from __future__ import annotations

import os

from ament_index_python.packages import get_package_share_directory
from rclpy.serialization import serialize_message

from cdp_core.bag import BagWriter

EPISODE_TYPE = "cdp_msgs/msg/Episode"
CHUNK_BYTES = 128 << 10


def message_definition(type_name: str) -> str:
    """The .msg text of a cdp_msgs type (what a bag embeds so that any reader decodes it)."""
    package, _, name = type_name.split("/")
    with open(os.path.join(get_package_share_directory(package), "msg", name + ".msg")) as f:
        return f.read()


def free_bag_path(path: str) -> str:
    """path if it is new (or empty), else the first `<path>_<k>` that is."""
    candidate, k = path, 1
    while os.path.exists(candidate) and os.listdir(candidate):
        candidate, k = f"{path}_{k}", k + 1
    return candidate


class EpisodeRecorder:
    def __init__(self, path: str, split_bytes: int, topic: str):
        self.path = free_bag_path(path)
        self.topic = topic
        # A kill -9 loses at most what came after the last flush (10 s, one chunk, an epoch).
        self.bag = BagWriter(self.path, split_bytes=split_bytes, chunk_bytes=CHUNK_BYTES)
        self.bag.add_topic(topic, EPISODE_TYPE, message_definition(EPISODE_TYPE))

    def write(self, msg) -> None:
        self.bag.write(self.topic, serialize_message(msg))

    def close(self) -> None:
        self.bag.close()
