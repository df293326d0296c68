"""Independent peer for the bag tests: the Python `rosbags` library.

    rosbags_peer.py read BAG        print every message of BAG as JSON lines, deserialised with
                                    rosbags' own CDR code and types built from the .msg text
                                    (ROS 2 Jazzy standard types + msg/sight_msgs/msg/*.msg)
    rosbags_peer.py write BAG FMT [VERSION]
                                    write a small bag (FMT: mcap or sqlite3; metadata format
                                    VERSION, 9 unless given) with known messages, the image topic
                                    offered as sensor data (best effort, keep last 5)
    rosbags_peer.py qos BAG         print {topic: [offered QoS profile, ...]} as rosbags reads
                                    them from BAG's metadata, policies by rmw's lower-case names
"""
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from ruamel.yaml import YAML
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


INFINITE = QosTime(9223372036, 854775807)
SENSOR_DATA = Qos(QosHistory.KEEP_LAST, 5, QosReliability.BEST_EFFORT, QosDurability.VOLATILE,
                  INFINITE, INFINITE, QosLiveliness.AUTOMATIC, INFINITE, False)


def qos(path):
    with Reader(path) as r:
        out = {}
        for c in r.connections:
            out[c.topic] = [
                {
                    "history": q.history.name.lower(), "depth": q.depth,
                    "reliability": q.reliability.name.lower(), "durability": q.durability.name.lower(),
                    "deadline": list(q.deadline), "lifespan": list(q.lifespan),
                    "liveliness": q.liveliness.name.lower(),
                    "liveliness_lease_duration": list(q.liveliness_lease_duration),
                }
                for q in c.ext.offered_qos_profiles
            ]
    # rosbags refuses formats it does not know (above 9); the version is metadata.yaml's.
    version = YAML(typ="safe").load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]["version"]
    print(json.dumps({"version": version, "topics": out}))


def write(path, fmt, version=9):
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
    with Writer(path, version=version, storage_plugin=plugin) as w:
        c_task = w.add_connection("/sight/task", "std_msgs/msg/String", typestore=ts)
        c_img = w.add_connection("/camera/image_raw", "sensor_msgs/msg/Image", typestore=ts,
                                 offered_qos_profiles=[SENSOR_DATA])
        w.write(c_task, 1_000, ts.serialize_cdr(task, "std_msgs/msg/String"))
        w.write(c_img, 2_000, ts.serialize_cdr(img, "sensor_msgs/msg/Image"))
        w.write(c_task, 3_000, ts.serialize_cdr(T["std_msgs/msg/String"](data="open laptop"), "std_msgs/msg/String"))


if __name__ == "__main__":
    if sys.argv[1] == "read":
        read(Path(sys.argv[2]))
    elif sys.argv[1] == "write":
        write(Path(sys.argv[2]), sys.argv[3], *[int(v) for v in sys.argv[4:5]])
    elif sys.argv[1] == "qos":
        qos(Path(sys.argv[2]))
    else:
        sys.exit(f"unknown command {sys.argv[1]}")
