"""TF, the planner's message and late subscribers against a running sight node: Eclipse Cyclone
DDS (Python), on loopback only, with tf2_ros's QoS.

    tf_peer.py DOMAIN

Publishes on /tf_static (reliable, transient local, as tf2_ros's StaticBroadcasterQoS) the camera's
optical frame and a `tracker` frame, both children of `base_link`; listens on /tf (reliable,
volatile, keep last 100: tf2_ros's DynamicListenerQoS) and /sight/joint_trajectory.

1. A hand detection at pixel (96, 40) of a 128 x 128 image, then the image, with no wrist pose:
   the answer is unanchored (and no CameraInfo has been sent yet).
2. The same after a CameraInfo (fx = fy = 100, cx = 60, cy = 70) on /camera/camera_info.
3. A wrist pose in `tracker` (connected to the camera only through /tf_static), then an image.
4. A wrist pose in `hand_cam`, which a best-effort /tf writer moves: two samples 0.5 s apart
   around the pose's stamp (x 0 -> 0.2 m, yaw 0 -> 90 deg), then an image.
5. After the last answer, new transient-local readers of /sight/trajectories and
   /sight/markers: they must get the last answer's messages although it was published before
   they existed.

Prints one JSON object with what arrived (the checks are in tests/ros_tf.rs).
"""
import json
import math
import sys
import time

DOMAIN = int(sys.argv[1])
from ros_types import *  # noqa: E402,F401,F403  (the ROS 2 types, named as on DDS)

from cyclonedds.core import Policy, Qos  # noqa: E402
from cyclonedds.domain import DomainParticipant  # noqa: E402
from cyclonedds.pub import DataWriter  # noqa: E402
from cyclonedds.sub import DataReader  # noqa: E402
from cyclonedds.topic import Topic  # noqa: E402
from cyclonedds.util import duration  # noqa: E402

reliable = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(10), Policy.Durability.Volatile)
best_effort = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(1), Policy.Durability.Volatile)
tf_listener = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(100), Policy.Durability.Volatile)
static_broadcaster = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(1), Policy.Durability.TransientLocal)
late = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(1), Policy.Durability.TransientLocal)

CAMERA = "camera_color_optical_frame"
SIZE = 128

dp = DomainParticipant(DOMAIN)
T = lambda name, ty: Topic(dp, name, ty)  # noqa: E731
task_w = DataWriter(dp, T("rt/sight/task", String), qos=reliable)
image_w = DataWriter(dp, T("rt/camera/image_raw", Image), qos=best_effort)
det_w = DataWriter(dp, T("rt/hand_detections", Detection2DArray), qos=reliable)
wrist_w = DataWriter(dp, T("rt/hand/wrist_pose", PoseStamped), qos=reliable)
info_w = DataWriter(dp, T("rt/camera/camera_info", CameraInfo), qos=reliable)
static_w = DataWriter(dp, T("rt/tf_static", TFMessage), qos=static_broadcaster)
tf_w = DataWriter(dp, T("rt/tf", TFMessage), qos=Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(100), Policy.Durability.Volatile))
traj_t = T("rt/sight/trajectories", HoiTrajectories)
marker_t = T("rt/sight/markers", MarkerArray)
traj_r = DataReader(dp, traj_t, qos=reliable)
tf_r = DataReader(dp, T("rt/tf", TFMessage), qos=tf_listener)
joint_r = DataReader(dp, T("rt/sight/joint_trajectory", MultiDOFJointTrajectory), qos=reliable)
path_r = DataReader(dp, T("rt/sight/paths/right_wrist", Path), qos=reliable)

for e, what in [(task_w, "task writer"), (image_w, "image writer"), (det_w, "detection writer"), (wrist_w, "wrist writer"), (info_w, "camera info writer"),
                (static_w, "/tf_static writer"), (tf_w, "best-effort /tf writer"), (traj_r, "trajectory reader"), (tf_r, "/tf reader"), (joint_r, "joint trajectory reader"),
                (path_r, "path reader")]:
    wait_matched(e, what, 60.0)


def quat_yaw(a):
    return Quaternion(x=0.0, y=0.0, z=math.sin(a / 2), w=math.cos(a / 2))


def tf(parent, child, xyz, q, stamp=(0, 0)):
    return TransformStamped(header=Header(stamp=Time(sec=stamp[0], nanosec=stamp[1]), frame_id=parent), child_frame_id=child,
                            transform=Transform(translation=Vector3(x=xyz[0], y=xyz[1], z=xyz[2]), rotation=q))


# REP-103 camera: the optical frame (z forward, x right, y down) of a camera looking along base_link's x.
optical = Quaternion(x=-0.5, y=0.5, z=-0.5, w=0.5)
statics = [tf("base_link", CAMERA, (0.10, 0.02, 0.50), optical), tf("base_link", "tracker", (0.30, -0.20, 0.10), quat_yaw(math.pi / 2))]
static_w.write(TFMessage(transforms=statics))
task_w.write(String(data="pour kettle"))
time.sleep(1.0)

pixels = list(bytes((x * 2 % 256) if c == 0 else (y * 2 % 256) if c == 1 else 128 for y in range(SIZE) for x in range(SIZE) for c in range(3)))
got = {"tf": [], "joint": {}, "paths": {}, "answers": {}}


def drain():
    for m in traj_r.take(10):
        if isinstance(m, HoiTrajectories):
            s0 = m.samples[0]
            got["answers"][m.header.stamp.sec] = {
                "frame_id": m.header.frame_id, "anchor": m.info.anchor, "frames": m.frames,
                "period_ns": m.frame_period.sec * 10**9 + m.frame_period.nanosec,
                "wrist0": [s0.hands[0].wrist[0].position.x, s0.hands[0].wrist[0].position.y, s0.hands[0].wrist[0].position.z],
                "base0": [s0.object.base[0].position.x, s0.object.base[0].position.y, s0.object.base[0].position.z],
            }
    for m in tf_r.take(100):
        if isinstance(m, TFMessage):
            for t in m.transforms:
                v, q = t.transform.translation, t.transform.rotation
                got["tf"].append({"parent": t.header.frame_id, "child": t.child_frame_id, "stamp": [t.header.stamp.sec, t.header.stamp.nanosec],
                                  "translation": [v.x, v.y, v.z], "rotation": [q.x, q.y, q.z, q.w]})
    for m in joint_r.take(10):
        if isinstance(m, MultiDOFJointTrajectory):
            got["joint"][m.header.stamp.sec] = {
                "frame_id": m.header.frame_id, "joint_names": list(m.joint_names), "points": len(m.points),
                "transforms_per_point": sorted({len(p.transforms) for p in m.points}),
                "time_from_start_ns": [p.time_from_start.sec * 10**9 + p.time_from_start.nanosec for p in m.points],
                "first": [[t.translation.x, t.translation.y, t.translation.z] for t in m.points[0].transforms] if m.points else [],
            }
    for m in path_r.take(10):
        if isinstance(m, Path):
            got["paths"][m.header.stamp.sec] = {"frame_id": m.header.frame_id, "poses": len(m.poses),
                                                "first": [m.poses[0].pose.position.x, m.poses[0].pose.position.y, m.poses[0].pose.position.z] if m.poses else None}


def request(sec):
    stamp = Time(sec=sec, nanosec=250_000_000)
    img = Image(header=Header(stamp=stamp, frame_id=CAMERA), height=SIZE, width=SIZE, encoding="rgb8", is_bigendian=0, step=SIZE * 3, data=pixels)
    image_w.write(img)
    t0 = resent = time.time()
    while time.time() - t0 < 120:
        drain()
        if sec in got["answers"] and sec in got["joint"] and sec in got["paths"]:
            break
        if sec not in got["answers"] and time.time() - resent > 20:
            image_w.write(img)  # images are best effort
            resent = time.time()
        time.sleep(0.01)
    # /tf and the rest may trail the answer by a moment.
    t1 = time.time()
    while time.time() - t1 < 1.0:
        drain()
        time.sleep(0.01)


# 1. Unanchored: a detection places the crop, no wrist pose, no CameraInfo.
def detection(sec):
    det = Detection2D(header=Header(stamp=Time(sec=sec, nanosec=0), frame_id=CAMERA),
                      results=[ObjectHypothesisWithPose(hypothesis=ObjectHypothesis(class_id="hand", score=0.9),
                                                        pose=PoseWithCovariance(pose=Pose(position=Point(x=0.0, y=0.0, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)), covariance=[0.0] * 36))],
                      bbox=BoundingBox2D(center=Pose2D(position=Point2D(x=96.0, y=40.0), theta=0.0), size_x=20.0, size_y=20.0), id="")
    det_w.write(Detection2DArray(header=det.header, detections=[det]))
    time.sleep(0.3)


detection(1700000001)
request(1700000001)

# 2. The same with the camera's calibration.
info_w.write(CameraInfo(header=Header(stamp=Time(sec=1700000002, nanosec=0), frame_id=CAMERA), height=SIZE, width=SIZE,
                        distortion_model="plumb_bob", d=[0.0] * 5, k=[100.0, 0.0, 60.0, 0.0, 100.0, 70.0, 0.0, 0.0, 1.0],
                        r=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], p=[100.0, 0.0, 60.0, 0.0, 0.0, 100.0, 70.0, 0.0, 0.0, 0.0, 1.0, 0.0],
                        binning_x=0, binning_y=0, roi=RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)))
detection(1700000002)
request(1700000002)

# 3. A wrist pose in `tracker`, which only /tf_static connects to the camera.
wrist_w.write(PoseStamped(header=Header(stamp=Time(sec=1700000003, nanosec=0), frame_id="tracker"),
                          pose=Pose(position=Point(x=0.05, y=0.02, z=0.30), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))))
time.sleep(0.3)
request(1700000003)

# 4. A wrist pose in `hand_cam`, which a best-effort /tf writer moves around the pose's stamp.
moving = [tf("base_link", "hand_cam", (0.0, 0.0, 0.0), quat_yaw(0.0), (1700000004, 0)),
          tf("base_link", "hand_cam", (0.2, 0.0, 0.0), quat_yaw(math.pi / 2), (1700000004, 500_000_000))]
for _ in range(3):  # best effort: say it more than once
    tf_w.write(TFMessage(transforms=moving))
    time.sleep(0.05)
wrist_w.write(PoseStamped(header=Header(stamp=Time(sec=1700000004, nanosec=250_000_000), frame_id="hand_cam"),
                          pose=Pose(position=Point(x=0.10, y=0.0, z=0.30), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))))
time.sleep(0.3)
request(1700000004)

# 5. Late joiners: created now, after the last answer was published.
late_traj = DataReader(dp, traj_t, qos=late)
late_markers = DataReader(dp, marker_t, qos=late)
late_got = {}
t0 = time.time()
while time.time() - t0 < 20 and len(late_got) < 2:
    for m in late_traj.take(10):
        if isinstance(m, HoiTrajectories):
            late_got["trajectories"] = [m.header.stamp.sec, m.header.stamp.nanosec]
    for m in late_markers.take(10):
        if isinstance(m, MarkerArray) and m.markers:
            late_got["markers"] = [m.markers[0].header.stamp.sec, m.markers[0].header.stamp.nanosec]
    time.sleep(0.05)

print(json.dumps({"statics": [{"parent": t.header.frame_id, "child": t.child_frame_id,
                               "translation": [t.transform.translation.x, t.transform.translation.y, t.transform.translation.z],
                               "rotation": [t.transform.rotation.x, t.transform.rotation.y, t.transform.rotation.z, t.transform.rotation.w]} for t in statics],
                  "got": got, "late": late_got}))
