//! Rust mirrors of the ROS 2 message types the node speaks, with their ROS field lists.
//!
//! Every struct is declared with [`ros_msg!`], which derives serde (ROS 2's CDR is serde's field
//! order) and [`RosMessage`], whose field list is computed from the Rust field types through
//! [`RosType`]; a test compares it with the `.msg` files, so the two cannot drift apart.
//! Standard types follow ROS 2 Jazzy (visualization_msgs/Marker's Iron+ fields included).

use serde::{Deserialize, Serialize};

/// A Rust type that maps to one ROS 2 interface type name.
pub trait RosType {
    /// The ROS type as written in a .msg file (`float64`, `geometry_msgs/Pose`, `uint8[]`, `float64[36]`).
    fn ros_type() -> String;
}

/// A message type: its full name and its fields in order.
pub trait RosMessage: RosType {
    /// `package/msg/Name`.
    const NAME: &'static str;
    /// `(field name, ROS type)` in declaration order.
    fn fields() -> Vec<(&'static str, String)>;
}

macro_rules! prim {
    ($($t:ty => $n:literal),* $(,)?) => { $(impl RosType for $t { fn ros_type() -> String { $n.to_string() } })* };
}
prim!(bool => "bool", u8 => "uint8", i8 => "int8", u16 => "uint16", i16 => "int16", u32 => "uint32", i32 => "int32",
      u64 => "uint64", i64 => "int64", f32 => "float32", f64 => "float64", String => "string");

impl<T: RosType> RosType for Vec<T> {
    fn ros_type() -> String {
        format!("{}[]", T::ros_type())
    }
}

/// A fixed-size float64 array (`float64[N]`), serialised as CDR arrays are: N values, no length.
#[derive(Clone, Debug, PartialEq)]
pub struct Fixed<const N: usize>(pub [f64; N]);

impl<const N: usize> Default for Fixed<N> {
    fn default() -> Self {
        Fixed([0.0; N])
    }
}

impl<const N: usize> RosType for Fixed<N> {
    fn ros_type() -> String {
        format!("float64[{N}]")
    }
}

impl<const N: usize> Serialize for Fixed<N> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeTuple;
        let mut t = s.serialize_tuple(N)?;
        for v in &self.0 {
            t.serialize_element(v)?;
        }
        t.end()
    }
}

impl<'de, const N: usize> Deserialize<'de> for Fixed<N> {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V<const N: usize>;
        impl<'de, const N: usize> serde::de::Visitor<'de> for V<N> {
            type Value = Fixed<N>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                write!(f, "{N} float64 values")
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(
                self,
                mut seq: A,
            ) -> Result<Fixed<N>, A::Error> {
                let mut out = [0.0; N];
                for (i, o) in out.iter_mut().enumerate() {
                    *o = seq
                        .next_element()?
                        .ok_or_else(|| serde::de::Error::invalid_length(i, &self))?;
                }
                Ok(Fixed(out))
            }
        }
        d.deserialize_tuple(N, V::<N>)
    }
}

/// Declares a message struct with serde and [`RosMessage`].
macro_rules! ros_msg {
    ($(#[doc = $doc:literal])* $name:ident = $full:literal { $($(#[doc = $fdoc:literal])* $field:ident : $ty:ty),* $(,)? }) => {
        $(#[doc = $doc])*
        #[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq)]
        pub struct $name { $($(#[doc = $fdoc])* pub $field: $ty),* }
        impl RosType for $name {
            fn ros_type() -> String { $full.replace("/msg/", "/") }
        }
        impl ros2_client::Message for $name {}
        impl RosMessage for $name {
            const NAME: &'static str = $full;
            fn fields() -> Vec<(&'static str, String)> { vec![$((stringify!($field).trim_start_matches("r#"), <$ty as RosType>::ros_type())),*] }
        }
    };
}

ros_msg! { /// builtin_interfaces/Time.
Time = "builtin_interfaces/msg/Time" { /// Seconds.
sec: i32, /// Nanoseconds.
nanosec: u32 } }
ros_msg! { /// builtin_interfaces/Duration.
Duration = "builtin_interfaces/msg/Duration" { /// Seconds.
sec: i32, /// Nanoseconds.
nanosec: u32 } }
ros_msg! { /// std_msgs/Header.
Header = "std_msgs/msg/Header" { /// Acquisition time.
stamp: Time, /// Coordinate frame.
frame_id: String } }
ros_msg! { /// std_msgs/String.
StringMsg = "std_msgs/msg/String" { /// The text.
data: String } }
ros_msg! { /// std_msgs/ColorRGBA.
ColorRgba = "std_msgs/msg/ColorRGBA" { /// Red.
r: f32, /// Green.
g: f32, /// Blue.
b: f32, /// Alpha.
a: f32 } }
ros_msg! { /// geometry_msgs/Point, metres.
Point = "geometry_msgs/msg/Point" { /// x.
x: f64, /// y.
y: f64, /// z.
z: f64 } }
ros_msg! { /// geometry_msgs/Vector3.
Vector3 = "geometry_msgs/msg/Vector3" { /// x.
x: f64, /// y.
y: f64, /// z.
z: f64 } }
ros_msg! { /// geometry_msgs/Quaternion (x, y, z, w).
Quaternion = "geometry_msgs/msg/Quaternion" { /// x.
x: f64, /// y.
y: f64, /// z.
z: f64, /// w.
w: f64 } }
ros_msg! { /// geometry_msgs/Pose.
Pose = "geometry_msgs/msg/Pose" { /// Position, metres.
position: Point, /// Orientation.
orientation: Quaternion } }
impl From<&nalgebra::Isometry3<f64>> for Pose {
    fn from(p: &nalgebra::Isometry3<f64>) -> Pose {
        let (v, q) = (
            p.translation.vector,
            crate::motion::rotation::quat_xyzw(&p.rotation),
        );
        Pose {
            position: Point {
                x: v.x,
                y: v.y,
                z: v.z,
            },
            orientation: Quaternion {
                x: q[0],
                y: q[1],
                z: q[2],
                w: q[3],
            },
        }
    }
}

impl From<&Pose> for nalgebra::Isometry3<f64> {
    fn from(p: &Pose) -> nalgebra::Isometry3<f64> {
        let (t, q) = (&p.position, &p.orientation);
        nalgebra::Isometry3::from_parts(
            nalgebra::Translation3::new(t.x, t.y, t.z),
            nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                q.w, q.x, q.y, q.z,
            )),
        )
    }
}

ros_msg! { /// geometry_msgs/PoseStamped.
PoseStamped = "geometry_msgs/msg/PoseStamped" { /// Stamp and frame.
header: Header, /// The pose.
pose: Pose } }
ros_msg! { /// geometry_msgs/PoseWithCovariance.
PoseWithCovariance = "geometry_msgs/msg/PoseWithCovariance" { /// The pose.
pose: Pose, /// Row-major 6x6 covariance.
covariance: Fixed<36> } }
ros_msg! { /// sensor_msgs/Image.
Image = "sensor_msgs/msg/Image" { /// Stamp and camera frame.
header: Header, /// Rows.
height: u32, /// Columns.
width: u32, /// Pixel encoding (rgb8, bgr8, ...).
encoding: String, /// Whether multi-byte values are big-endian.
is_bigendian: u8, /// Bytes per row.
step: u32, /// Pixel bytes.
data: Vec<u8> } }
ros_msg! { /// sensor_msgs/CompressedImage.
CompressedImage = "sensor_msgs/msg/CompressedImage" { /// Stamp and camera frame.
header: Header, /// "jpeg" or "png" (possibly with a prefix such as "rgb8; jpeg compressed bgr8").
format: String, /// Compressed bytes.
data: Vec<u8> } }
ros_msg! { /// vision_msgs/Point2D.
Point2D = "vision_msgs/msg/Point2D" { /// x, pixels.
x: f64, /// y, pixels.
y: f64 } }
ros_msg! { /// vision_msgs/Pose2D.
Pose2D = "vision_msgs/msg/Pose2D" { /// Position, pixels.
position: Point2D, /// Angle, radians.
theta: f64 } }
ros_msg! { /// vision_msgs/BoundingBox2D.
BoundingBox2D = "vision_msgs/msg/BoundingBox2D" { /// Centre.
center: Pose2D, /// Width, pixels.
size_x: f64, /// Height, pixels.
size_y: f64 } }
ros_msg! { /// vision_msgs/ObjectHypothesis.
ObjectHypothesis = "vision_msgs/msg/ObjectHypothesis" { /// Class label.
class_id: String, /// Confidence.
score: f64 } }
ros_msg! { /// vision_msgs/ObjectHypothesisWithPose.
ObjectHypothesisWithPose = "vision_msgs/msg/ObjectHypothesisWithPose" { /// Class and score.
hypothesis: ObjectHypothesis, /// Pose (unused here).
pose: PoseWithCovariance } }
ros_msg! { /// vision_msgs/Detection2D.
Detection2D = "vision_msgs/msg/Detection2D" { /// Stamp and frame.
header: Header, /// Class hypotheses.
results: Vec<ObjectHypothesisWithPose>, /// Box in pixels.
bbox: BoundingBox2D, /// Tracking id.
id: String } }
ros_msg! { /// vision_msgs/Detection2DArray.
Detection2DArray = "vision_msgs/msg/Detection2DArray" { /// Stamp and frame.
header: Header, /// Detections.
detections: Vec<Detection2D> } }
ros_msg! { /// visualization_msgs/UVCoordinate.
UvCoordinate = "visualization_msgs/msg/UVCoordinate" { /// u.
u: f32, /// v.
v: f32 } }
ros_msg! { /// visualization_msgs/MeshFile.
MeshFile = "visualization_msgs/msg/MeshFile" { /// File name.
filename: String, /// File bytes.
data: Vec<u8> } }
ros_msg! { /// visualization_msgs/Marker (Jazzy layout).
Marker = "visualization_msgs/msg/Marker" { /// Stamp and frame.
header: Header, /// Namespace.
ns: String, /// Id within the namespace.
id: i32, /// Shape (LINE_LIST 5, SPHERE_LIST 7, TRIANGLE_LIST 11, ...).
r#type: i32, /// ADD 0, DELETE 2, DELETEALL 3.
action: i32, /// Pose of the marker.
pose: Pose, /// Scale.
scale: Vector3, /// Colour.
color: ColorRgba, /// How long the marker lives (0: forever).
lifetime: Duration, /// Whether it follows its frame.
frame_locked: bool, /// Points.
points: Vec<Point>, /// Per-point colours.
colors: Vec<ColorRgba>, /// Texture URI.
texture_resource: String, /// Texture.
texture: CompressedImage, /// Texture coordinates.
uv_coordinates: Vec<UvCoordinate>, /// Text.
text: String, /// Mesh URI.
mesh_resource: String, /// Embedded mesh.
mesh_file: MeshFile, /// Whether to use the mesh's materials.
mesh_use_embedded_materials: bool } }
ros_msg! { /// visualization_msgs/MarkerArray.
MarkerArray = "visualization_msgs/msg/MarkerArray" { /// Markers.
markers: Vec<Marker> } }
ros_msg! { /// diagnostic_msgs/KeyValue.
KeyValue = "diagnostic_msgs/msg/KeyValue" { /// Key.
key: String, /// Value.
value: String } }
ros_msg! { /// diagnostic_msgs/DiagnosticStatus.
DiagnosticStatus = "diagnostic_msgs/msg/DiagnosticStatus" { /// OK 0, WARN 1, ERROR 2, STALE 3.
level: u8, /// Component name.
name: String, /// Summary.
message: String, /// Hardware id.
hardware_id: String, /// Values.
values: Vec<KeyValue> } }
ros_msg! { /// diagnostic_msgs/DiagnosticArray.
DiagnosticArray = "diagnostic_msgs/msg/DiagnosticArray" { /// Stamp.
header: Header, /// Statuses.
status: Vec<DiagnosticStatus> } }

ros_msg! { /// rosgraph_msgs/Clock: the simulated time (`/clock`) nodes with `use_sim_time` follow.
ClockMsg = "rosgraph_msgs/msg/Clock" { /// The current time.
clock: Time } }
ros_msg! { /// sight_msgs/HandTrajectory: one hand over the frames.
HandTrajectory = "sight_msgs/msg/HandTrajectory" { /// "right" or "left".
side: String, /// Per frame: wrist joint position and global hand orientation.
wrist: Vec<Pose>, /// Frame-major `[f * 15 + j]`: local rotation of MANO joint j+1 relative to its parent.
joint_rotations: Vec<Quaternion>, /// Frame-major `[f * 21 + k]`: the 21 joints, OpenPose order, metres.
joints: Vec<Point>, /// MANO shape coefficients (zeros for the built-in hand).
betas: Vec<f32> } }
ros_msg! { /// sight_msgs/ObjectTrajectory: the object's parts over the frames.
ObjectTrajectory = "sight_msgs/msg/ObjectTrajectory" { /// Per frame: pose of the base part.
base: Vec<Pose>, /// Per frame: pose of the moving part; empty for rigid objects.
moving: Vec<Pose>, /// Retrieved instance id ("" without retrieval).
mesh_id: String, /// URI of the retrieved mesh ("" without retrieval).
mesh_uri: String, /// Category of the retrieved mesh.
category: String, /// Cosine similarity of the retrieval's crop features.
retrieval_score: f32 } }
ros_msg! { /// sight_msgs/HoiSample: one sampled hand-object trajectory.
HoiSample = "sight_msgs/msg/HoiSample" { /// The hands (right first).
hands: Vec<HandTrajectory>, /// The object.
object: ObjectTrajectory, /// Largest penetration of hand vertices into the mesh, metres (0 without a mesh).
max_penetration: f32 } }
ros_msg! { /// sight_msgs/InferenceInfo: how a request was answered.
InferenceInfo = "sight_msgs/msg/InferenceInfo" { /// "ddim" or "ddpm".
sampler: String, /// Denoising steps.
steps: u32, /// Classifier-free guidance scale.
cfg_scale: f32, /// Penetration guidance mesh: "retrieved" or "none".
guidance: String, /// Penetration guidance scale.
guidance_scale: f32, /// Seconds from receiving the image to publishing.
latency: f32, /// Images dropped (superseded before inference) since the node started.
dropped_images: u64, /// "camera" (a wrist pose anchored it) or "nominal_depth" (no wrist pose: /tf places its frame on the wrist pixel's ray at a nominal depth).
anchor: String, /// The known (training) task the task text matched; the model was asked for it.
matched_task: String, /// The match score in [0, 1] (1: the known task's exact words).
task_score: f32 } }
ros_msg! { /// sight_msgs/HoiTrajectories: the K samples answering one image and task.
HoiTrajectories = "sight_msgs/msg/HoiTrajectories" { /// Stamp of the source image; frame of every pose.
header: Header, /// The task text.
task: String, /// Time between frames.
frame_period: Duration, /// Frames per sample.
frames: u32, /// The samples.
samples: Vec<HoiSample>, /// How they were made.
info: InferenceInfo } }

ros_msg! { /// geometry_msgs/Transform.
Transform = "geometry_msgs/msg/Transform" { /// Translation, metres.
translation: Vector3, /// Rotation.
rotation: Quaternion } }
ros_msg! { /// geometry_msgs/TransformStamped: `child_frame_id` expressed in `header.frame_id`.
TransformStamped = "geometry_msgs/msg/TransformStamped" { /// Stamp and parent frame.
header: Header, /// Child frame.
child_frame_id: String, /// Pose of the child in the parent.
transform: Transform } }
ros_msg! { /// tf2_msgs/TFMessage, on /tf and /tf_static.
TfMessage = "tf2_msgs/msg/TFMessage" { /// The transforms.
transforms: Vec<TransformStamped> } }
ros_msg! { /// geometry_msgs/Twist.
Twist = "geometry_msgs/msg/Twist" { /// Linear velocity, m/s.
linear: Vector3, /// Angular velocity, rad/s.
angular: Vector3 } }
ros_msg! { /// trajectory_msgs/MultiDOFJointTrajectoryPoint.
MultiDofJointTrajectoryPoint = "trajectory_msgs/msg/MultiDOFJointTrajectoryPoint" { /// One transform per joint name.
transforms: Vec<Transform>, /// Velocities (empty: not given).
velocities: Vec<Twist>, /// Accelerations (empty: not given).
accelerations: Vec<Twist>, /// Time since the trajectory's header stamp.
time_from_start: Duration } }
ros_msg! { /// trajectory_msgs/MultiDOFJointTrajectory.
MultiDofJointTrajectory = "trajectory_msgs/msg/MultiDOFJointTrajectory" { /// Stamp (the start) and frame of every transform.
header: Header, /// One name per transform of each point.
joint_names: Vec<String>, /// The points, in time order.
points: Vec<MultiDofJointTrajectoryPoint> } }
ros_msg! { /// nav_msgs/Path.
NavPath = "nav_msgs/msg/Path" { /// Stamp and frame.
header: Header, /// The poses, in time order.
poses: Vec<PoseStamped> } }

impl From<&nalgebra::Isometry3<f64>> for Transform {
    fn from(p: &nalgebra::Isometry3<f64>) -> Transform {
        let pose = Pose::from(p);
        Transform {
            translation: Vector3 {
                x: pose.position.x,
                y: pose.position.y,
                z: pose.position.z,
            },
            rotation: pose.orientation,
        }
    }
}

impl From<&Transform> for nalgebra::Isometry3<f64> {
    fn from(t: &Transform) -> nalgebra::Isometry3<f64> {
        let (v, q) = (&t.translation, &t.rotation);
        nalgebra::Isometry3::from_parts(
            nalgebra::Translation3::new(v.x, v.y, v.z),
            nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                q.w, q.x, q.y, q.z,
            )),
        )
    }
}
ros_msg! { /// sensor_msgs/RegionOfInterest.
RegionOfInterest = "sensor_msgs/msg/RegionOfInterest" { /// Left edge, pixels.
x_offset: u32, /// Top edge, pixels.
y_offset: u32, /// Height, pixels.
height: u32, /// Width, pixels.
width: u32, /// Whether to rectify the region.
do_rectify: bool } }
ros_msg! { /// sensor_msgs/CameraInfo: a camera's calibration.
CameraInfo = "sensor_msgs/msg/CameraInfo" { /// Stamp and camera optical frame.
header: Header, /// Image rows.
height: u32, /// Image columns.
width: u32, /// Distortion model name.
distortion_model: String, /// Distortion coefficients.
d: Vec<f64>, /// Row-major 3x3 intrinsics K (fx 0 cx, 0 fy cy, 0 0 1).
k: Fixed<9>, /// Rectification rotation.
r: Fixed<9>, /// Row-major 3x4 projection.
p: Fixed<12>, /// Horizontal binning.
binning_x: u32, /// Vertical binning.
binning_y: u32, /// Region of interest.
roi: RegionOfInterest } }
