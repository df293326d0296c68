"""Python Cyclone DDS peer that drives a node running with use_sim_time: it publishes /clock
(rosgraph_msgs/Clock, reliable, as `ros2 bag play --clock` does) and checks that a wrist-pose
hint's age is measured on /clock, not on the wall clock. Loopback only.

    clock_peer.py DOMAIN

The node runs with hint_max_age 1.0 s. Three requests, each a wrist pose then an image, and the
answer's frame says whether the pose anchored it (the image's frame) or not (sight_wrist_origin):
  fresh:        /clock 100.0 at the pose, still 100.0 at the image          -> anchored
  sim_stale:    pose at /clock 101.0, /clock 105.0 at the image (0.3 s wall) -> not anchored
  wall_stale:   pose at /clock 105.5, image 1.5 s of wall time later, /clock unchanged -> anchored
Prints one JSON object: the answers' frame ids and stamps by request.
"""
import json
import sys
import time
from dataclasses import dataclass

DOMAIN = int(sys.argv[1])
from ros_types import *  # noqa: E402,F401,F403  (sets the loopback-only CYCLONEDDS_URI first)

import cyclonedds.idl.annotations as annotate  # noqa: E402
from cyclonedds.domain import DomainParticipant  # noqa: E402
from cyclonedds.idl import IdlStruct  # noqa: E402
from cyclonedds.pub import DataWriter  # noqa: E402
from cyclonedds.sub import DataReader  # noqa: E402
from cyclonedds.topic import Topic  # noqa: E402


@dataclass
@annotate.final
class Clock(IdlStruct, typename=ros("rosgraph_msgs/Clock")):
    clock: Time


dp = DomainParticipant(DOMAIN)
clock_w = DataWriter(dp, Topic(dp, "rt/clock", Clock), qos=RELIABLE)
task_w = DataWriter(dp, Topic(dp, "rt/sight/task", String), qos=RELIABLE)
pose_w = DataWriter(dp, Topic(dp, "rt/hand/wrist_pose", PoseStamped), qos=RELIABLE)
image_w = DataWriter(dp, Topic(dp, "rt/camera/image_raw", Image), qos=BEST_EFFORT)
traj_r = DataReader(dp, Topic(dp, "rt/sight/trajectories", HoiTrajectories), qos=RELIABLE)
for e, what in [(clock_w, "/clock"), (task_w, "the task"), (pose_w, "the wrist pose"), (image_w, "the image"), (traj_r, "the answers")]:
    wait_matched(e, what)

FRAME = "camera_optical"
SIZE = 128
pixels = bytes((x * 2) % 256 if c == 0 else (y * 2) % 256 if c == 1 else 90 for y in range(SIZE) for x in range(SIZE) for c in range(3))


def clock(t):
    clock_w.write(Clock(clock=Time(sec=int(t), nanosec=int(round((t % 1) * 1e9)))))


def pose():
    pose_w.write(PoseStamped(
        header=Header(stamp=Time(sec=0, nanosec=0), frame_id=FRAME),
        pose=Pose(position=Point(x=0.05, y=0.02, z=0.5), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
    ))


def ask(n):
    image_w.write(Image(
        header=Header(stamp=Time(sec=1700000000, nanosec=n), frame_id=FRAME),
        height=SIZE, width=SIZE, encoding="rgb8", is_bigendian=0, step=SIZE * 3, data=pixels,
    ))
    t0 = time.time()
    while time.time() - t0 < 120:
        for a in traj_r.take(N=10):
            if a.header.stamp.nanosec == n:
                return {"frame_id": a.header.frame_id, "anchor": a.info.anchor}
        time.sleep(0.02)
    sys.exit(f"no answer to request {n} within 120 s")


clock(100.0)
task_w.write(String(data="pour kettle"))
time.sleep(0.5)
out = {}
pose()
time.sleep(0.3)
out["fresh"] = ask(1)
clock(101.0)
time.sleep(0.2)
pose()
time.sleep(0.2)
clock(105.0)
time.sleep(0.3)
out["sim_stale"] = ask(2)
clock(105.5)
time.sleep(0.2)
pose()
time.sleep(1.5)
out["wall_stale"] = ask(3)
print(json.dumps(out))
