"""Independent DDS peer for the node test: Eclipse Cyclone DDS (Python), on loopback only.

    dds_peer.py DOMAIN [TASK_TOPIC]

Publishes a task, two malformed images (unknown encoding, short data) and then a valid 256 x 256
rgb8 image to the sight node, then a burst of six images; subscribes to its trajectories, markers
and diagnostics. Prints one JSON object: the decoded first answer, its markers, the answers to the
burst, how many of each message arrived, and the diagnostics' counters. At this image size and
K >= 2 the image and every answer are fragmented (DATA_FRAG) on the wire.
"""
import json
import os
import sys
import time
from dataclasses import dataclass

DOMAIN = int(sys.argv[1])
TASK_TOPIC = sys.argv[2] if len(sys.argv) > 2 else "/sight/task"
# The ROS 2 types as named on DDS; importing ros_types first also sets the loopback-only
# Cyclone configuration (CYCLONEDDS_URI) before cyclonedds loads.
from ros_types import *  # noqa: E402,F401,F403  (the ROS 2 types, named as on DDS)

import cyclonedds.idl.annotations as annotate  # noqa: E402
from cyclonedds.core import Policy, Qos  # noqa: E402
from cyclonedds.domain import DomainParticipant  # noqa: E402
from cyclonedds.idl import IdlStruct  # noqa: E402
from cyclonedds.idl.types import float32, float64, int32, sequence, uint8, uint32, uint64  # noqa: E402
from cyclonedds.pub import DataWriter  # noqa: E402
from cyclonedds.sub import DataReader  # noqa: E402
from cyclonedds.topic import Topic  # noqa: E402
from cyclonedds.util import duration  # noqa: E402


reliable = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(10), Policy.Durability.Volatile)
best_effort = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(1), Policy.Durability.Volatile)

dp = DomainParticipant(DOMAIN)
task_w = DataWriter(dp, Topic(dp, "rt" + TASK_TOPIC, String), qos=reliable)
image_w = DataWriter(dp, Topic(dp, "rt/camera/image_raw", Image), qos=best_effort)
traj_r = DataReader(dp, Topic(dp, "rt/sight/trajectories", HoiTrajectories), qos=reliable)
diag_r = DataReader(dp, Topic(dp, "rt/diagnostics", DiagnosticArray), qos=reliable)
marker_r = DataReader(dp, Topic(dp, "rt/sight/markers", MarkerArray), qos=reliable)


def wait_matched(entity, what, timeout=30.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        st = entity.get_publication_matched_status() if hasattr(entity, "get_publication_matched_status") else entity.get_subscription_matched_status()
        if st.current_count > 0:
            return
        time.sleep(0.1)
    sys.exit(f"no match for {what} within {timeout} s")


wait_matched(task_w, "the task writer")
wait_matched(image_w, "the image writer")
wait_matched(traj_r, "the trajectory reader")
wait_matched(marker_r, "the marker reader")
wait_matched(diag_r, "the diagnostics reader")

W, H = 256, 256
header = Header(stamp=Time(sec=1700000000, nanosec=42), frame_id="camera_color_optical_frame")
pixels = bytes(x % 256 if c == 0 else y % 256 if c == 1 else 128 for y in range(H) for x in range(W) for c in range(3))
received = {"trajectories": 0, "markers": 0, "diagnostics": 0}
markers = {}  # image stamp -> summary of its markers


def take_markers():
    for a in marker_r.take(10):
        if isinstance(a, MarkerArray) and a.markers:
            received["markers"] += 1
            st = a.markers[0].header.stamp
            markers[(st.sec, st.nanosec)] = {
                "count": len(a.markers),
                "points": sum(len(m.points) for m in a.markers),
                "deleteall_first": a.markers[0].action == 3,
                "same_stamp": all((m.header.stamp.sec, m.header.stamp.nanosec) == (st.sec, st.nanosec) for m in a.markers),
            }


def take_diag():
    global diag
    for d in diag_r.take(10):
        # The node's 1 Hz status is stamped when sent; an answer's diagnostics carry its image's
        # stamp, which this peer sets in 2023.
        periodic = abs(d.header.stamp.sec - time.time()) < 600 if isinstance(d, DiagnosticArray) else False
        if isinstance(d, DiagnosticArray) and not periodic:
            received["diagnostics"] += 1
            for s in d.status:
                diag = {kv.key: kv.value for kv in s.values}
task_w.write(String(data="pour kettle"))
time.sleep(0.5)
image_w.write(Image(header=header, height=H, width=W, encoding="yuv422_weird", is_bigendian=0, step=W * 2, data=list(pixels[: W * H * 2])))
image_w.write(Image(header=header, height=H, width=W, encoding="rgb8", is_bigendian=0, step=W * 3, data=list(pixels[:100])))
time.sleep(0.5)

result = None
diag = {}
t0 = time.time()
last_send = 0.0
while time.time() - t0 < 120 and result is None:
    if time.time() - last_send > 10:
        image_w.write(Image(header=header, height=H, width=W, encoding="rgb8", is_bigendian=0, step=W * 3, data=list(pixels)))
        last_send = time.time()
    for m in traj_r.take(10):
        if isinstance(m, HoiTrajectories):
            received["trajectories"] += 1
            result = m
    take_diag()
    take_markers()
    time.sleep(0.05)

if result is None:
    sys.exit("no trajectories within 120 s")

# A burst of images while the node is busy: it must answer the newest and count the rest as dropped.
answers_after_burst = 0
for i in range(6):
    image_w.write(Image(header=Header(stamp=Time(sec=1700000001, nanosec=i), frame_id="camera_color_optical_frame"), height=H, width=W, encoding="rgb8", is_bigendian=0, step=W * 3, data=list(pixels)))
    time.sleep(0.002)
t0 = time.time()
last_stamp = None
while time.time() - t0 < 60:
    for m in traj_r.take(10):
        if isinstance(m, HoiTrajectories):
            received["trajectories"] += 1
            answers_after_burst += 1
            last_stamp = [m.header.stamp.sec, m.header.stamp.nanosec]
    take_diag()
    take_markers()
    if last_stamp == [1700000001, 5]:
        break
    time.sleep(0.05)
# Late markers and diagnostics of the last answer still count.
t0 = time.time()
while time.time() - t0 < 5.0 and (received["markers"] < received["trajectories"] or received["diagnostics"] < received["trajectories"]):
    take_diag()
    take_markers()
    time.sleep(0.05)
take_diag()
take_markers()

s0 = result.samples[0]
print(json.dumps({
    "task": result.task,
    "frame_id": result.header.frame_id,
    "stamp": [result.header.stamp.sec, result.header.stamp.nanosec],
    "frames": result.frames,
    "frame_period_ns": result.frame_period.sec * 10**9 + result.frame_period.nanosec,
    "samples": len(result.samples),
    "sides": [h.side for h in s0.hands],
    "wrist": len(s0.hands[0].wrist),
    "joint_rotations": len(s0.hands[0].joint_rotations),
    "joints": len(s0.hands[0].joints),
    "first_joint": [s0.hands[0].joints[0].x, s0.hands[0].joints[0].y, s0.hands[0].joints[0].z],
    "quat_norm": (lambda q: (q.x**2 + q.y**2 + q.z**2 + q.w**2) ** 0.5)(s0.hands[0].wrist[0].orientation),
    "base": len(s0.object.base),
    "mesh_id": s0.object.mesh_id,
    "info": {"sampler": result.info.sampler, "steps": result.info.steps, "guidance": result.info.guidance, "anchor": result.info.anchor, "matched_task": result.info.matched_task, "task_score": result.info.task_score},
    "diagnostics": diag,
    "received": received,
    "first_markers": markers.get((result.header.stamp.sec, result.header.stamp.nanosec)),
    "answers_after_burst": answers_after_burst,
    # Every hand of the first sample in full, for the MANO test (tests/mano.rs).
    "hands": [{
        "side": h.side,
        "wrist": [[w.position.x, w.position.y, w.position.z, w.orientation.x, w.orientation.y, w.orientation.z, w.orientation.w] for w in h.wrist],
        "joint_rotations": [[q.x, q.y, q.z, q.w] for q in h.joint_rotations],
        "joints": [[p.x, p.y, p.z] for p in h.joints],
        "betas": list(h.betas),
    } for h in s0.hands],
    "last_stamp": last_stamp,
}))
