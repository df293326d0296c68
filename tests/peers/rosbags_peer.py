"""Independent peer for the bag tests: the Python `rosbags` library.

    rosbags_peer.py read BAG        print every message of BAG as JSON lines, deserialised with
                                    rosbags' own CDR code and types built from the .msg text
                                    (ROS 2 Jazzy standard types + msg/sight_msgs/msg/*.msg)
    rosbags_peer.py write BAG FMT   write a small bag (FMT: mcap or sqlite3) with known messages
"""
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

ROOT = Path(__file__).resolve().parents[2]


# vision_msgs (4.x, as in Humble and Jazzy) is not in rosbags' stores: its official definitions.
VISION_MSGS = {
    "vision_msgs/msg/Point2D": "float64 x\nfloat64 y\n",
    "vision_msgs/msg/Pose2D": "vision_msgs/Point2D position\nfloat64 theta\n",
    "vision_msgs/msg/BoundingBox2D": "vision_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y\n",
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": "vision_msgs/ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n",
    "vision_msgs/msg/Detection2D": "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\nvision_msgs/BoundingBox2D bbox\nstring id\n",
    "vision_msgs/msg/Detection2DArray": "std_msgs/Header header\nvision_msgs/Detection2D[] detections\n",
}


def typestore():
    ts = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name, text in VISION_MSGS.items():
        types.update(get_types_from_msg(text, name))
    for f in sorted((ROOT / "msg" / "sight_msgs" / "msg").glob("*.msg")):
        types.update(get_types_from_msg(f.read_text(), f"sight_msgs/msg/{f.stem}"))
    ts.register(types)
    return ts


def plain(v):
    if dataclasses.is_dataclass(v):
        return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v) if not f.name.startswith("__") and not f.name.isupper()}
    if isinstance(v, np.ndarray):
        return [plain(x) for x in v.tolist()]
    if isinstance(v, (list, tuple)):
        return [plain(x) for x in v]
    if isinstance(v, (np.floating,)):
        return float(v)
    if isinstance(v, (np.integer,)):
        return int(v)
    return v


def read(path):
    ts = typestore()
    with Reader(path) as r:
        for conn, stamp, raw in r.messages():
            msg = ts.deserialize_cdr(raw, conn.msgtype)
            print(json.dumps({"topic": conn.topic, "type": conn.msgtype, "time": stamp, "msg": plain(msg)}))


def write(path, fmt):
    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
    stamp = T["builtin_interfaces/msg/Time"](sec=1700000000, nanosec=5)
    header = T["std_msgs/msg/Header"](stamp=stamp, frame_id="cam")
    # 3 x 2 bgr8 image, rows padded to 12 bytes: pixel (x, y) = (b, g, r) = (10x+y, 100+x, 200+y)
    data = np.zeros(12 * 2, dtype=np.uint8)
    for y in range(2):
        for x in range(3):
            data[y * 12 + x * 3: y * 12 + x * 3 + 3] = [10 * x + y, 100 + x, 200 + y]
    img = T["sensor_msgs/msg/Image"](header=header, height=2, width=3, encoding="bgr8", is_bigendian=0, step=12, data=data)
    task = T["std_msgs/msg/String"](data="pour kettle")
    with Writer(path, version=9, storage_plugin=plugin) as w:
        c_task = w.add_connection("/sight/task", "std_msgs/msg/String", typestore=ts)
        c_img = w.add_connection("/camera/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        w.write(c_task, 1_000, ts.serialize_cdr(task, "std_msgs/msg/String"))
        w.write(c_img, 2_000, ts.serialize_cdr(img, "sensor_msgs/msg/Image"))
        w.write(c_task, 3_000, ts.serialize_cdr(T["std_msgs/msg/String"](data="open laptop"), "std_msgs/msg/String"))


if __name__ == "__main__":
    if sys.argv[1] == "read":
        read(Path(sys.argv[2]))
    elif sys.argv[1] == "write":
        write(Path(sys.argv[2]), sys.argv[3])
    else:
        sys.exit(f"unknown command {sys.argv[1]}")
