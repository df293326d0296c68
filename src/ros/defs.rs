//! The .msg definitions of every message type the node and the bags use: the standard ones
//! (ROS 2 Jazzy, comments dropped) and sight_msgs from msg/, for MCAP schemas and the
//! type-parity test.

/// `(full name "pkg/msg/Name", .msg text)` of every known type.
pub const DEFINITIONS: &[(&str, &str)] = &[
    ("builtin_interfaces/msg/Time", "int32 sec\nuint32 nanosec\n"),
    (
        "builtin_interfaces/msg/Duration",
        "int32 sec\nuint32 nanosec\n",
    ),
    (
        "std_msgs/msg/Header",
        "builtin_interfaces/Time stamp\nstring frame_id\n",
    ),
    ("std_msgs/msg/String", "string data\n"),
    (
        "std_msgs/msg/ColorRGBA",
        "float32 r\nfloat32 g\nfloat32 b\nfloat32 a\n",
    ),
    (
        "geometry_msgs/msg/Point",
        "float64 x\nfloat64 y\nfloat64 z\n",
    ),
    (
        "geometry_msgs/msg/Vector3",
        "float64 x\nfloat64 y\nfloat64 z\n",
    ),
    (
        "geometry_msgs/msg/Quaternion",
        "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    ),
    (
        "geometry_msgs/msg/Pose",
        "Point position\nQuaternion orientation\n",
    ),
    (
        "geometry_msgs/msg/PoseStamped",
        "std_msgs/Header header\nPose pose\n",
    ),
    (
        "geometry_msgs/msg/PoseWithCovariance",
        "Pose pose\nfloat64[36] covariance\n",
    ),
    (
        "sensor_msgs/msg/Image",
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n",
    ),
    (
        "sensor_msgs/msg/CompressedImage",
        "std_msgs/Header header\nstring format\nuint8[] data\n",
    ),
    ("vision_msgs/msg/Point2D", "float64 x\nfloat64 y\n"),
    (
        "vision_msgs/msg/Pose2D",
        "vision_msgs/Point2D position\nfloat64 theta\n",
    ),
    (
        "vision_msgs/msg/BoundingBox2D",
        "vision_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y\n",
    ),
    (
        "vision_msgs/msg/ObjectHypothesis",
        "string class_id\nfloat64 score\n",
    ),
    (
        "vision_msgs/msg/ObjectHypothesisWithPose",
        "ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n",
    ),
    (
        "vision_msgs/msg/Detection2D",
        "std_msgs/Header header\nObjectHypothesisWithPose[] results\nBoundingBox2D bbox\nstring id\n",
    ),
    (
        "vision_msgs/msg/Detection2DArray",
        "std_msgs/Header header\nDetection2D[] detections\n",
    ),
    (
        "visualization_msgs/msg/UVCoordinate",
        "float32 u\nfloat32 v\n",
    ),
    (
        "visualization_msgs/msg/MeshFile",
        "string filename\nuint8[] data\n",
    ),
    (
        "visualization_msgs/msg/Marker",
        "int32 ARROW=0\nint32 CUBE=1\nint32 SPHERE=2\nint32 CYLINDER=3\nint32 LINE_STRIP=4\nint32 LINE_LIST=5\nint32 CUBE_LIST=6\nint32 SPHERE_LIST=7\nint32 POINTS=8\nint32 TEXT_VIEW_FACING=9\nint32 MESH_RESOURCE=10\nint32 TRIANGLE_LIST=11\nint32 ARROW_STRIP=12\nint32 ADD=0\nint32 MODIFY=0\nint32 DELETE=2\nint32 DELETEALL=3\n\
std_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\ngeometry_msgs/Pose pose\ngeometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\nbuiltin_interfaces/Duration lifetime\nbool frame_locked\ngeometry_msgs/Point[] points\nstd_msgs/ColorRGBA[] colors\nstring texture_resource\nsensor_msgs/CompressedImage texture\nUVCoordinate[] uv_coordinates\nstring text\nstring mesh_resource\nMeshFile mesh_file\nbool mesh_use_embedded_materials\n",
    ),
    ("visualization_msgs/msg/MarkerArray", "Marker[] markers\n"),
    ("diagnostic_msgs/msg/KeyValue", "string key\nstring value\n"),
    (
        "diagnostic_msgs/msg/DiagnosticStatus",
        "byte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\nbyte level\nstring name\nstring message\nstring hardware_id\nKeyValue[] values\n",
    ),
    (
        "diagnostic_msgs/msg/DiagnosticArray",
        "std_msgs/Header header\nDiagnosticStatus[] status\n",
    ),
    ("rosgraph_msgs/msg/Clock", "builtin_interfaces/Time clock\n"),
    (
        "geometry_msgs/msg/Transform",
        "Vector3 translation\nQuaternion rotation\n",
    ),
    (
        "geometry_msgs/msg/TransformStamped",
        "std_msgs/Header header\nstring child_frame_id\nTransform transform\n",
    ),
    (
        "tf2_msgs/msg/TFMessage",
        "geometry_msgs/TransformStamped[] transforms\n",
    ),
    (
        "geometry_msgs/msg/Twist",
        "Vector3 linear\nVector3 angular\n",
    ),
    (
        "trajectory_msgs/msg/MultiDOFJointTrajectoryPoint",
        "geometry_msgs/Transform[] transforms\ngeometry_msgs/Twist[] velocities\ngeometry_msgs/Twist[] accelerations\nbuiltin_interfaces/Duration time_from_start\n",
    ),
    (
        "trajectory_msgs/msg/MultiDOFJointTrajectory",
        "std_msgs/Header header\nstring[] joint_names\nMultiDOFJointTrajectoryPoint[] points\n",
    ),
    (
        "nav_msgs/msg/Path",
        "std_msgs/Header header\ngeometry_msgs/PoseStamped[] poses\n",
    ),
    (
        "sensor_msgs/msg/RegionOfInterest",
        "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n",
    ),
    (
        "sensor_msgs/msg/CameraInfo",
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nRegionOfInterest roi\n",
    ),
    (
        "sight_msgs/msg/HandTrajectory",
        include_str!("../../msg/sight_msgs/msg/HandTrajectory.msg"),
    ),
    (
        "sight_msgs/msg/ObjectTrajectory",
        include_str!("../../msg/sight_msgs/msg/ObjectTrajectory.msg"),
    ),
    (
        "sight_msgs/msg/HoiSample",
        include_str!("../../msg/sight_msgs/msg/HoiSample.msg"),
    ),
    (
        "sight_msgs/msg/InferenceInfo",
        include_str!("../../msg/sight_msgs/msg/InferenceInfo.msg"),
    ),
    (
        "sight_msgs/msg/HoiTrajectories",
        include_str!("../../msg/sight_msgs/msg/HoiTrajectories.msg"),
    ),
];

/// The .msg text of `name` ("pkg/msg/Name" or "pkg/Name").
pub fn definition(name: &str) -> Option<&'static str> {
    let full = full_name(name);
    DEFINITIONS
        .iter()
        .find(|(n, _)| *n == full)
        .map(|(_, t)| *t)
}

/// "pkg/Name" -> "pkg/msg/Name" (unchanged when already full).
pub fn full_name(name: &str) -> String {
    match name.split('/').collect::<Vec<_>>().as_slice() {
        [pkg, ty] => format!("{pkg}/msg/{ty}"),
        _ => name.to_string(),
    }
}

/// One field of a parsed .msg: its name and its type resolved to "pkg/Name" for messages.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Field {
    /// Field name.
    pub name: String,
    /// Type as "float64", "uint8[]", "float64[36]", "geometry_msgs/Pose[]".
    pub ty: String,
}

const PRIMITIVES: &[&str] = &[
    "bool", "byte", "char", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64",
    "uint64", "float32", "float64", "string", "wstring",
];

/// Parses the fields of a .msg text of package `pkg` (comments, constants and defaults skipped;
/// `byte` read as `uint8`, `Header` as `std_msgs/Header`, bare message names prefixed by `pkg`).
pub fn parse_fields(pkg: &str, text: &str) -> Result<Vec<Field>, String> {
    let mut out = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = raw.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let mut words = line.split_whitespace();
        let (Some(ty), Some(name)) = (words.next(), words.next()) else {
            return Err(format!("line {}: '{raw}' is not 'TYPE NAME'", i + 1));
        };
        if name.contains('=') || words.clone().next().is_some_and(|w| w.starts_with('=')) {
            continue; // constant
        }
        let (base, suffix) = match ty.find('[') {
            Some(p) => (&ty[..p], &ty[p..]),
            None => (ty, ""),
        };
        let base = match base {
            "byte" => "uint8".to_string(),
            "Header" => "std_msgs/Header".to_string(),
            b if PRIMITIVES.contains(&b) || b.contains('/') => b.to_string(),
            b => format!("{pkg}/{b}"),
        };
        out.push(Field {
            name: name.to_string(),
            ty: format!("{base}{suffix}"),
        });
    }
    Ok(out)
}

/// The message types `name` depends on, depth first, each once, `name` excluded.
pub fn dependencies(name: &str) -> Result<Vec<String>, String> {
    fn walk(name: &str, seen: &mut Vec<String>) -> Result<(), String> {
        let full = full_name(name);
        let text = definition(&full).ok_or_else(|| format!("no definition of {full}"))?;
        let pkg = full.split('/').next().unwrap_or("");
        for f in parse_fields(pkg, text)? {
            let base = f.ty.split('[').next().unwrap_or("").to_string();
            if base.contains('/') && !seen.contains(&base) {
                seen.push(base.clone());
                walk(&base, seen)?;
            }
        }
        Ok(())
    }
    let mut seen = Vec::new();
    walk(name, &mut seen)?;
    Ok(seen)
}

/// The `ros2msg` schema of `name` as rosbag2 and Foxglove expect it: the type's own text, then
/// each dependency after a `===` line and `MSG: pkg/Name`.
pub fn schema_text(name: &str) -> Result<String, String> {
    let full = full_name(name);
    let mut s = definition(&full)
        .ok_or_else(|| format!("no definition of {full}"))?
        .to_string();
    for d in dependencies(&full)? {
        let text = definition(&d).ok_or_else(|| format!("no definition of {d}"))?;
        s.push_str(&format!("================================================================================\nMSG: {d}\n{text}"));
    }
    Ok(s)
}
