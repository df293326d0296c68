"""Independent writers of the bags sight's integrity tests then damage.

    bag_damage_peer.py rosbag2 DIR N   a rosbag2 MCAP bag (metadata.yaml + .mcap) written by
                                       `rosbags`: N task strings and N 360 x 360 bgr8 images, so
                                       its 1 MiB chunks hold 3 images each (rosbags writes no
                                       chunk CRCs)
    bag_damage_peer.py mcap FILE N     one .mcap written by the `mcap` library with chunk CRCs
                                       and 2 KiB chunks: N std_msgs/String messages on each of
                                       /sight/task and /chatter, 1 KiB each
"""
import sys
from pathlib import Path

import numpy as np


def rosbag2(path, n):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    with Writer(path, version=8, storage_plugin=StoragePlugin.MCAP) as w:
        c_task = w.add_connection("/sight/task", "std_msgs/msg/String", typestore=ts)
        c_img = w.add_connection("/camera/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        for i in range(n):
            t = 1_700_000_000_000_000_000 + i * 100_000_000
            stamp = T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9)
            header = T["std_msgs/msg/Header"](stamp=stamp, frame_id="cam")
            data = np.full(360 * 360 * 3, i, dtype=np.uint8)
            img = T["sensor_msgs/msg/Image"](header=header, height=360, width=360, encoding="bgr8",
                                             is_bigendian=0, step=360 * 3, data=data)
            w.write(c_task, t, ts.serialize_cdr(T["std_msgs/msg/String"](data=f"pour kettle {i}"), "std_msgs/msg/String"))
            w.write(c_img, t + 1, ts.serialize_cdr(img, "sensor_msgs/msg/Image"))


def mcap(path, n):
    from mcap_ros2.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f, chunk_size=2048)
        schema = w.register_msgdef("std_msgs/msg/String", "string data\n")
        for i in range(n):
            for k, topic in enumerate(["/sight/task", "/chatter"]):
                w.write_message(topic, schema, {"data": f"{topic} {i} " + "x" * 1024},
                                log_time=1_000 + 10 * i + k, publish_time=1_000 + 10 * i + k)
        w.finish()


if __name__ == "__main__":
    {"rosbag2": rosbag2, "mcap": mcap}[sys.argv[1]](Path(sys.argv[2]), int(sys.argv[3]))
