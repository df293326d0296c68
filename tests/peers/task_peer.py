"""Task matching through a running sight node: Eclipse Cyclone DDS (Python), on loopback only.

    task_peer.py DOMAIN KNOWN UNKNOWN

Publishes the task KNOWN and an image, and waits for the answer; then publishes the task UNKNOWN
(which the node should refuse), waits a second so the node has taken it, publishes a second image
and waits for its answer. Prints one JSON object: per answer its task, matched task and score,
and the diagnostics' counters after the second answer.
"""
import json
import sys
import time

DOMAIN = int(sys.argv[1])
KNOWN, UNKNOWN = sys.argv[2], sys.argv[3]
# Importing ros_types first sets the loopback-only Cyclone configuration before cyclonedds loads.
from ros_types import *  # noqa: E402,F401,F403  (the ROS 2 types, named as on DDS)

from cyclonedds.core import Policy, Qos  # noqa: E402
from cyclonedds.domain import DomainParticipant  # noqa: E402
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
diag_r = DataReader(dp, Topic(dp, "rt/diagnostics", DiagnosticArray), qos=reliable)


def wait_matched(entity, what, timeout=30.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        st = entity.get_publication_matched_status() if hasattr(entity, "get_publication_matched_status") else entity.get_subscription_matched_status()
        if st.current_count > 0:
            return
        time.sleep(0.1)
    sys.exit(f"no match for {what} within {timeout} s")


for e, what in [(task_w, "the task writer"), (image_w, "the image writer"), (traj_r, "the trajectory reader"), (diag_r, "the diagnostics reader")]:
    wait_matched(e, what)

W, H = 64, 64
pixels = list(bytes(x * 4 % 256 if c == 0 else y * 4 % 256 if c == 1 else 128 for y in range(H) for x in range(W) for c in range(3)))
diag = {}


def take_diag():
    global diag
    for d in diag_r.take(10):
        if isinstance(d, DiagnosticArray):
            for s in d.status:
                diag = {kv.key: kv.value for kv in s.values}


def answer_to(nanosec, timeout=120.0):
    """Publishes an image stamped (1700000000, nanosec) until its answer arrives; returns it."""
    header = Header(stamp=Time(sec=1700000000, nanosec=nanosec), frame_id="camera_color_optical_frame")
    t0, last_send = time.time(), 0.0
    while time.time() - t0 < timeout:
        if time.time() - last_send > 10:
            image_w.write(Image(header=header, height=H, width=W, encoding="rgb8", is_bigendian=0, step=W * 3, data=pixels))
            last_send = time.time()
        for m in traj_r.take(10):
            if isinstance(m, HoiTrajectories) and m.header.stamp.nanosec == nanosec:
                return m
        take_diag()
        time.sleep(0.05)
    sys.exit(f"no answer to image {nanosec} within {timeout} s")


def summary(m):
    return {"task": m.task, "matched_task": m.info.matched_task, "task_score": m.info.task_score, "frames": m.frames}


task_w.write(String(data=KNOWN))
time.sleep(0.5)
first = answer_to(1)
task_w.write(String(data=UNKNOWN))
time.sleep(1.0)
second = answer_to(2)
# The diagnostics of the second answer follow it.
t0 = time.time()
while time.time() - t0 < 5.0 and int(diag.get("answered", "0")) < 2:
    take_diag()
    time.sleep(0.05)
print(json.dumps({"first": summary(first), "second": summary(second), "diagnostics": diag}))
