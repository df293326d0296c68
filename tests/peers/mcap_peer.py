"""Independent peer: decodes an MCAP file with `mcap-ros2-support`, which builds its decoders from
the ros2msg schemas embedded in the file (as Foxglove does), not from any .msg file of ours.

    mcap_peer.py FILE.mcap    print {"counts": {topic: n}, "tasks": [...], "joints": [...],
                              "qos": {topic: [profile, ...]}, "rosbag2": {...}}: the channels'
                              offered_qos_profiles metadata and the `rosbag2` metadata record's
                              serialized_metadata, as YAML (what rosbag2's MCAP plugin reads)
"""
import json
import sys

from mcap.reader import make_reader
from mcap_ros2.reader import read_ros2_messages
from ruamel.yaml import YAML

counts, tasks, joints = {}, [], []
for m in read_ros2_messages(sys.argv[1]):
    counts[m.channel.topic] = counts.get(m.channel.topic, 0) + 1
    if m.schema.name == "sight_msgs/msg/HoiTrajectories":
        tasks.append(m.ros_msg.task)
        joints.append(len(m.ros_msg.samples[0].hands[0].joints))
yaml = YAML(typ="safe")
qos, rosbag2 = {}, None
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f)
    for c in reader.get_summary().channels.values():
        text = c.metadata.get("offered_qos_profiles", "")
        qos[c.topic] = yaml.load(text) if text else []
    for m in reader.iter_metadata():
        if m.name == "rosbag2":
            rosbag2 = yaml.load(m.metadata["serialized_metadata"])
print(json.dumps({"counts": counts, "tasks": tasks, "joints": joints, "qos": qos, "rosbag2": rosbag2}))
