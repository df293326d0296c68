"""ROS 2 message types for Cyclone DDS (Python) peers, as IDL structs named the way ROS 2 names
them on DDS (`pkg::msg::dds_::Type_`), plus a loopback-only Cyclone configuration.

Used by dds_peer.py, markers_peer.py, hostile_peer.py (the fuzz test) and scripts/soak.py; import it before cyclonedds creates
a participant (it sets CYCLONEDDS_URI).
"""
import os
from dataclasses import dataclass

os.environ.setdefault(
    "CYCLONEDDS_URI",
    "<CycloneDDS><Domain id='any'><General><Interfaces><NetworkInterface name='lo'/></Interfaces>"
    "<AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</ParticipantIndex>"
    "<MaxAutoParticipantIndex>50</MaxAutoParticipantIndex>"
    "<Peers><Peer address='127.0.0.1'/></Peers></Discovery></Domain></CycloneDDS>",
)

import cyclonedds.idl.annotations as annotate  # noqa: E402
from cyclonedds.core import Policy, Qos  # noqa: E402
from cyclonedds.idl import IdlStruct  # noqa: E402
from cyclonedds.idl.types import array, float32, float64, int32, sequence, uint8, uint32, uint64  # noqa: E402
from cyclonedds.util import duration  # noqa: E402


def ros(name):
    """The DDS type name of ROS 2 type `pkg/Type`."""
    pkg, typ = name.split("/")
    return f"{pkg}::msg::dds_::{typ}_"


@dataclass
@annotate.final
class Time(IdlStruct, typename=ros("builtin_interfaces/Time")):
    sec: int32
    nanosec: uint32


@dataclass
@annotate.final
class Duration(IdlStruct, typename=ros("builtin_interfaces/Duration")):
    sec: int32
    nanosec: uint32


@dataclass
@annotate.final
class Header(IdlStruct, typename=ros("std_msgs/Header")):
    stamp: Time
    frame_id: str


@dataclass
@annotate.final
class String(IdlStruct, typename=ros("std_msgs/String")):
    data: str


@dataclass
@annotate.final
class Image(IdlStruct, typename=ros("sensor_msgs/Image")):
    header: Header
    height: uint32
    width: uint32
    encoding: str
    is_bigendian: uint8
    step: uint32
    data: sequence[uint8]


@dataclass
@annotate.final
class CompressedImage(IdlStruct, typename=ros("sensor_msgs/CompressedImage")):
    header: Header
    format: str
    data: sequence[uint8]


@dataclass
@annotate.final
class Point(IdlStruct, typename=ros("geometry_msgs/Point")):
    x: float64
    y: float64
    z: float64


@dataclass
@annotate.final
class Quaternion(IdlStruct, typename=ros("geometry_msgs/Quaternion")):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
@annotate.final
class Pose(IdlStruct, typename=ros("geometry_msgs/Pose")):
    position: Point
    orientation: Quaternion


@dataclass
@annotate.final
class PoseStamped(IdlStruct, typename=ros("geometry_msgs/PoseStamped")):
    header: Header
    pose: Pose


@dataclass
@annotate.final
class PoseWithCovariance(IdlStruct, typename=ros("geometry_msgs/PoseWithCovariance")):
    pose: Pose
    covariance: array[float64, 36]


@dataclass
@annotate.final
class Point2D(IdlStruct, typename=ros("vision_msgs/Point2D")):
    x: float64
    y: float64


@dataclass
@annotate.final
class Pose2D(IdlStruct, typename=ros("vision_msgs/Pose2D")):
    position: Point2D
    theta: float64


@dataclass
@annotate.final
class BoundingBox2D(IdlStruct, typename=ros("vision_msgs/BoundingBox2D")):
    center: Pose2D
    size_x: float64
    size_y: float64


@dataclass
@annotate.final
class ObjectHypothesis(IdlStruct, typename=ros("vision_msgs/ObjectHypothesis")):
    class_id: str
    score: float64


@dataclass
@annotate.final
class ObjectHypothesisWithPose(IdlStruct, typename=ros("vision_msgs/ObjectHypothesisWithPose")):
    hypothesis: ObjectHypothesis
    pose: PoseWithCovariance


@dataclass
@annotate.final
class Detection2D(IdlStruct, typename=ros("vision_msgs/Detection2D")):
    header: Header
    results: sequence[ObjectHypothesisWithPose]
    bbox: BoundingBox2D
    id: str


@dataclass
@annotate.final
class Detection2DArray(IdlStruct, typename=ros("vision_msgs/Detection2DArray")):
    header: Header
    detections: sequence[Detection2D]


@dataclass
@annotate.final
class HandTrajectory(IdlStruct, typename=ros("sight_msgs/HandTrajectory")):
    side: str
    wrist: sequence[Pose]
    joint_rotations: sequence[Quaternion]
    joints: sequence[Point]
    betas: sequence[float32]


@dataclass
@annotate.final
class ObjectTrajectory(IdlStruct, typename=ros("sight_msgs/ObjectTrajectory")):
    base: sequence[Pose]
    moving: sequence[Pose]
    mesh_id: str
    mesh_uri: str
    category: str
    retrieval_score: float32


@dataclass
@annotate.final
class HoiSample(IdlStruct, typename=ros("sight_msgs/HoiSample")):
    hands: sequence[HandTrajectory]
    object: ObjectTrajectory
    max_penetration: float32


@dataclass
@annotate.final
class InferenceInfo(IdlStruct, typename=ros("sight_msgs/InferenceInfo")):
    sampler: str
    steps: uint32
    cfg_scale: float32
    guidance: str
    guidance_scale: float32
    latency: float32
    dropped_images: uint64
    anchor: str
    matched_task: str
    task_score: float32


@dataclass
@annotate.final
class HoiTrajectories(IdlStruct, typename=ros("sight_msgs/HoiTrajectories")):
    header: Header
    task: str
    frame_period: Duration
    frames: uint32
    samples: sequence[HoiSample]
    info: InferenceInfo


@dataclass
@annotate.final
class KeyValue(IdlStruct, typename=ros("diagnostic_msgs/KeyValue")):
    key: str
    value: str


@dataclass
@annotate.final
class DiagnosticStatus(IdlStruct, typename=ros("diagnostic_msgs/DiagnosticStatus")):
    level: uint8
    name: str
    message: str
    hardware_id: str
    values: sequence[KeyValue]


@dataclass
@annotate.final
class DiagnosticArray(IdlStruct, typename=ros("diagnostic_msgs/DiagnosticArray")):
    header: Header
    status: sequence[DiagnosticStatus]


# --- visualization_msgs (the node's markers) ---
@dataclass
@annotate.final
class Vector3(IdlStruct, typename=ros("geometry_msgs/Vector3")):
    x: float64
    y: float64
    z: float64


@dataclass
@annotate.final
class ColorRGBA(IdlStruct, typename=ros("std_msgs/ColorRGBA")):
    r: float32
    g: float32
    b: float32
    a: float32


@dataclass
@annotate.final
class UVCoordinate(IdlStruct, typename=ros("visualization_msgs/UVCoordinate")):
    u: float32
    v: float32


@dataclass
@annotate.final
class MeshFile(IdlStruct, typename=ros("visualization_msgs/MeshFile")):
    filename: str
    data: sequence[uint8]


@dataclass
@annotate.final
class Marker(IdlStruct, typename=ros("visualization_msgs/Marker")):
    header: Header
    ns: str
    id: int32
    type: int32
    action: int32
    pose: Pose
    scale: Vector3
    color: ColorRGBA
    lifetime: Duration
    frame_locked: bool
    points: sequence[Point]
    colors: sequence[ColorRGBA]
    texture_resource: str
    texture: CompressedImage
    uv_coordinates: sequence[UVCoordinate]
    text: str
    mesh_resource: str
    mesh_file: MeshFile
    mesh_use_embedded_materials: bool


@dataclass
@annotate.final
class MarkerArray(IdlStruct, typename=ros("visualization_msgs/MarkerArray")):
    markers: sequence[Marker]


# --- TF and the planner's standard messages ---
@dataclass
@annotate.final
class Transform(IdlStruct, typename=ros("geometry_msgs/Transform")):
    translation: Vector3
    rotation: Quaternion


@dataclass
@annotate.final
class TransformStamped(IdlStruct, typename=ros("geometry_msgs/TransformStamped")):
    header: Header
    child_frame_id: str
    transform: Transform


@dataclass
@annotate.final
class TFMessage(IdlStruct, typename=ros("tf2_msgs/TFMessage")):
    transforms: sequence[TransformStamped]


@dataclass
@annotate.final
class Twist(IdlStruct, typename=ros("geometry_msgs/Twist")):
    linear: Vector3
    angular: Vector3


@dataclass
@annotate.final
class MultiDOFJointTrajectoryPoint(IdlStruct, typename=ros("trajectory_msgs/MultiDOFJointTrajectoryPoint")):
    transforms: sequence[Transform]
    velocities: sequence[Twist]
    accelerations: sequence[Twist]
    time_from_start: Duration


@dataclass
@annotate.final
class MultiDOFJointTrajectory(IdlStruct, typename=ros("trajectory_msgs/MultiDOFJointTrajectory")):
    header: Header
    joint_names: sequence[str]
    points: sequence[MultiDOFJointTrajectoryPoint]


@dataclass
@annotate.final
class Path(IdlStruct, typename=ros("nav_msgs/Path")):
    header: Header
    poses: sequence[PoseStamped]


@dataclass
@annotate.final
class RegionOfInterest(IdlStruct, typename=ros("sensor_msgs/RegionOfInterest")):
    x_offset: uint32
    y_offset: uint32
    height: uint32
    width: uint32
    do_rectify: bool


@dataclass
@annotate.final
class CameraInfo(IdlStruct, typename=ros("sensor_msgs/CameraInfo")):
    header: Header
    height: uint32
    width: uint32
    distortion_model: str
    d: sequence[float64]
    k: array[float64, 9]
    r: array[float64, 9]
    p: array[float64, 12]
    binning_x: uint32
    binning_y: uint32
    roi: RegionOfInterest


def blob_type(ros_name):
    """A struct of one byte sequence under ROS type `ros_name`'s DDS name: written to the node's
    topic it arrives as arbitrary CDR bytes (after a length word) where the real type is expected."""

    @dataclass
    @annotate.final
    class Blob(IdlStruct, typename=ros(ros_name)):
        data: sequence[uint8]

    return Blob


RELIABLE = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(10), Policy.Durability.Volatile)
BEST_EFFORT = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(1), Policy.Durability.Volatile)


def wait_matched(entity, what, timeout=30.0):
    """Waits until `entity` (a writer or reader) has matched the node."""
    import sys
    import time

    t0 = time.time()
    while time.time() - t0 < timeout:
        st = entity.get_publication_matched_status() if hasattr(entity, "get_publication_matched_status") else entity.get_subscription_matched_status()
        if st.current_count > 0:
            return
        time.sleep(0.1)
    sys.exit(f"no match for {what} within {timeout} s")


def counters(diag):
    """The node's counters from a DiagnosticArray, as ints (latency as float)."""
    out = {}
    for s in diag.status:
        for kv in s.values:
            try:
                out[kv.key] = float(kv.value) if "." in kv.value else int(kv.value)
            except ValueError:
                out[kv.key] = kv.value
    return out
