"""Python Cyclone DDS peer that measures the node's answers and markers, on loopback only.

    markers_peer.py DOMAIN REQUESTS [IMAGE_SIZE]

Publishes a task, then REQUESTS images (IMAGE_SIZE x IMAGE_SIZE rgb8, default 256), one at a
time, each after the previous answer and its markers arrived (or 60 s passed). Subscribes to
/sight/trajectories, /sight/markers and /diagnostics. Prints one JSON object: per request the
answer's sample count and frames, its serialized size, the MarkerArray's serialized size and
marker types, and the time from the answer's arrival to its markers' arrival.
"""
import json
import os
import sys
import time
from dataclasses import dataclass

DOMAIN = int(sys.argv[1])
REQUESTS = int(sys.argv[2])
SIZE = int(sys.argv[3]) if len(sys.argv) > 3 else 256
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
task_w = DataWriter(dp, Topic(dp, "rt/sight/task", String), qos=reliable)
image_w = DataWriter(dp, Topic(dp, "rt/camera/image_raw", Image), qos=best_effort)
traj_r = DataReader(dp, Topic(dp, "rt/sight/trajectories", HoiTrajectories), qos=reliable)
marker_r = DataReader(dp, Topic(dp, "rt/sight/markers", MarkerArray), qos=reliable)


def wait_matched(entity, what, timeout=60.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        st = entity.get_publication_matched_status() if hasattr(entity, "get_publication_matched_status") else entity.get_subscription_matched_status()
        if st.current_count > 0:
            return
        time.sleep(0.1)
    sys.exit(f"no match for {what} on domain {DOMAIN} within {timeout} s")


for e, what in [(task_w, "the task writer"), (image_w, "the image writer"), (traj_r, "the trajectory reader"), (marker_r, "the marker reader")]:
    wait_matched(e, what)

pixels = bytes((x % 256) if c == 0 else (y % 256) if c == 1 else 128 for y in range(SIZE) for x in range(SIZE) for c in range(3))
task_w.write(String(data="pour kettle"))
time.sleep(0.5)

results = []
for i in range(REQUESTS):
    stamp = Time(sec=1700000000 + i, nanosec=7)
    image_w.write(Image(header=Header(stamp=stamp, frame_id="camera_color_optical_frame"), height=SIZE, width=SIZE, encoding="rgb8", is_bigendian=0, step=SIZE * 3, data=list(pixels)))
    sent = time.time()
    answer = markers = None
    t_answer = t_markers = None
    resent = sent
    while time.time() - sent < 120 and (answer is None or markers is None):
        for m in traj_r.take(10):
            if isinstance(m, HoiTrajectories) and [m.header.stamp.sec, m.header.stamp.nanosec] == [stamp.sec, stamp.nanosec]:
                answer, t_answer = m, time.time()
        for m in marker_r.take(10):
            if isinstance(m, MarkerArray) and m.markers and [m.markers[0].header.stamp.sec, m.markers[0].header.stamp.nanosec] == [stamp.sec, stamp.nanosec]:
                markers, t_markers = m, time.time()
        # Images are best effort: resend if nothing came back for a while.
        if answer is None and time.time() - resent > 20:
            image_w.write(Image(header=Header(stamp=stamp, frame_id="camera_color_optical_frame"), height=SIZE, width=SIZE, encoding="rgb8", is_bigendian=0, step=SIZE * 3, data=list(pixels)))
            resent = time.time()
        time.sleep(0.002)
    results.append({
        "answer": answer is not None,
        "samples": len(answer.samples) if answer else 0,
        "frames": answer.frames if answer else 0,
        "answer_bytes": len(answer.serialize()) if answer else 0,
        "markers": markers is not None,
        "marker_bytes": len(markers.serialize()) if markers else 0,
        "marker_types": sorted({mk.type for mk in markers.markers}) if markers else [],
        "mesh_resources": sorted({mk.mesh_resource for mk in markers.markers if mk.mesh_resource}) if markers else [],
        "marker_after_answer_s": (t_markers - t_answer) if (answer and markers) else None,
    })

print(json.dumps({"domain": DOMAIN, "requests": results}))
