"""Independent peer: decodes an MCAP file with `mcap-ros2-support`, which builds its decoders from
the ros2msg schemas embedded in the file (as Foxglove does), not from any .msg file of ours.

    mcap_peer.py FILE.mcap    print {"counts": {topic: n}, "tasks": [...], "joints": [...]}
"""
import json
import sys

from mcap_ros2.reader import read_ros2_messages

counts, tasks, joints = {}, [], []
for m in read_ros2_messages(sys.argv[1]):
    counts[m.channel.topic] = counts.get(m.channel.topic, 0) + 1
    if m.schema.name == "sight_msgs/msg/HoiTrajectories":
        tasks.append(m.ros_msg.task)
        joints.append(len(m.ros_msg.samples[0].hands[0].joints))
print(json.dumps({"counts": counts, "tasks": tasks, "joints": joints}))
