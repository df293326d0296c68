//! The node's parameters as ROS 2 tools see them (`ros2 param list/get/set/describe`, rqt's
//! parameter plugin): every parameter of [`Params`] declared with a descriptor (type,
//! description, range, read-only) and served by ros2-client's parameter services, which publish
//! a `/parameter_events` record on each change. Sampling parameters are dynamic: a set applies
//! from the next request. The others are read-only (they shape what was loaded or subscribed at
//! start-up): a set is refused with rclcpp's reason.

use super::params::{Params, check};
use super::pipeline::Pipeline;
use ros2_client::NodeOptions;
use ros2_client::parameters::{NumericRange, ParameterDescriptor, ParameterValue};
use std::sync::Arc;

/// The parameters a set changes while the node runs; each applies from the next request.
pub const DYNAMIC: [&str; 6] = [
    "sampler",
    "steps",
    "samples",
    "cfg_scale",
    "guidance_scale",
    "output_fps",
];

/// Why a parameter could not be declared.
#[derive(Debug, thiserror::Error)]
pub enum DeclareError {
    /// The parameters do not serialise to a mapping (a bug, not input).
    #[error("the node's parameters cannot be listed: {0}")]
    Listing(String),
}

/// A parameter's description, its range (`NotSpecified`: none) and the constraints a range
/// cannot say. Kept beside config/sight_node.yaml, which documents the same parameters.
fn about(name: &str) -> (&'static str, NumericRange, &'static str) {
    let ints = |from_value, to_value| NumericRange::IntegerRange {
        from_value,
        to_value,
        step: 0,
    };
    let floats = |from_value, to_value| NumericRange::FloatingPointRange {
        from_value,
        to_value,
        step: 0.0,
    };
    let none = NumericRange::NotSpecified;
    match name {
        "domain_id" => ("DDS domain of the graph the node joined", ints(0, 232), ""),
        "use_sim_time" => (
            "the node's time is /clock (rosgraph_msgs/Clock), as rclcpp's",
            none,
            "",
        ),
        "camera_info_topic" => (
            "sensor_msgs/CameraInfo whose K places unanchored answers on /tf; empty: off",
            none,
            "",
        ),
        "joint_trajectory_topic" => (
            "output trajectory_msgs/MultiDOFJointTrajectory of the first sample; empty: off",
            none,
            "",
        ),
        "paths_topic" => (
            "prefix of the nav_msgs/Path per tracked body; empty: off",
            none,
            "",
        ),
        "target_frame" => (
            "frame anchored answers are expressed in through TF; empty: the image's frame",
            none,
            "",
        ),
        "nominal_wrist_depth" => (
            "metres along the wrist pixel's ray where /tf places an unanchored answer's origin",
            none,
            "positive",
        ),
        "loopback_only" => ("all DDS traffic stays on 127.0.0.1", none, ""),
        "checkpoint" => ("checkpoint directory (sight train writes one)", none, ""),
        "database" => (
            "retrieval database directory (sight db build); empty: no retrieval or guidance",
            none,
            "",
        ),
        "image_topic" => (
            "camera images, sensor_msgs/Image (sensor-data QoS)",
            none,
            "",
        ),
        "image_transport" => (
            "the one image transport subscribed, as image_transport's parameter",
            none,
            "raw or compressed",
        ),
        "compressed_image_topic" => (
            "compressed camera images, sensor_msgs/CompressedImage, read with image_transport compressed; empty: <image_topic>/compressed",
            none,
            "",
        ),
        "task_topic" => ("task text, std_msgs/String", none, ""),
        "detections_topic" => (
            "hand detections, vision_msgs/Detection2DArray (the bbox centre is the wrist pixel); empty: off",
            none,
            "",
        ),
        "detection_class" => (
            "only detections whose best class id is this one place the crop; empty: any",
            none,
            "",
        ),
        "wrist_pose_topic" => (
            "the right wrist's pose in the camera frame, geometry_msgs/PoseStamped; empty: off",
            none,
            "",
        ),
        "trajectories_topic" => ("output trajectories, sight_msgs/HoiTrajectories", none, ""),
        "markers_topic" => ("output markers, visualization_msgs/MarkerArray", none, ""),
        "diagnostics_topic" => (
            "output diagnostics, diagnostic_msgs/DiagnosticArray (1 Hz and per answer)",
            none,
            "",
        ),
        "wrist_origin_frame" => (
            "frame id of answers no wrist pose anchors (camera axes, origin at the right wrist's first-frame position)",
            none,
            "",
        ),
        "samples" => ("samples K per request", ints(1, 64), ""),
        "sampler" => (
            "the diffusion sampler",
            none,
            "ddim or ddpm (all 1000 steps)",
        ),
        "steps" => ("DDIM steps", ints(1, 1000), ""),
        "eta" => ("DDIM eta (0: deterministic)", none, ""),
        "seed" => (
            "seed of the first request; request n uses seed + n",
            none,
            "",
        ),
        "cfg_scale" => (
            "classifier-free guidance scale; 0: the checkpoint's",
            floats(0.0, 100.0),
            "",
        ),
        "guidance" => ("penetration guidance with the retrieved mesh", none, ""),
        "guidance_scale" => ("penetration guidance scale", floats(0.0, 1000.0), ""),
        "guidance_start" => (
            "fraction of the denoising steps before penetration guidance starts",
            floats(0.0, 1.0),
            "",
        ),
        "guidance_target" => (
            "where the guidance gradient applies",
            none,
            "x0 (the predicted clean sample) or mean (the posterior mean)",
        ),
        "guidance_exact" => (
            "exact inside tests instead of the signed-distance grids (slower)",
            none,
            "",
        ),
        "two_hands" => ("generate the left hand too", none, ""),
        "marker_keyframes" => ("keyframes drawn per answer in the markers", none, ""),
        "hint_max_age" => (
            "seconds a detection or wrist pose stays valid for later images",
            none,
            "",
        ),
        "max_image_pixels" => (
            "largest image accepted, width x height (compressed images sized by their header)",
            none,
            "at least 1",
        ),
        "max_task_chars" => ("longest task text accepted, characters", none, "at least 1"),
        "max_wrist_distance" => (
            "farthest wrist-pose hint accepted from the camera, metres",
            none,
            "positive",
        ),
        "mano" => (
            "MANO directory or model file for the joints, markers and guidance; empty: the built-in hand",
            none,
            "",
        ),
        "output_fps" => (
            "rate (Hz) of the answer's frames over the 6.53 s horizon; 0: the model's own frames",
            floats(0.0, 1000.0),
            "",
        ),
        "task_match_threshold" => (
            "score a task text needs to match a known task; negative: the text encoder's default",
            none,
            "at most 1",
        ),
        _ => ("", NumericRange::NotSpecified, ""),
    }
}

/// The parameter services' DDS topics of the node `fqn` (`/sight_node`): (requests it reads,
/// replies it writes), as ros2-client names them (`rq/sight_node/get_parametersRequest`).
pub fn service_topics(fqn: &str) -> (Vec<String>, Vec<String>) {
    let base = fqn.trim_start_matches('/');
    let services = [
        "describe_parameters",
        "get_parameter_types",
        "get_parameters",
        "list_parameters",
        "set_parameters",
        "set_parameters_atomically",
    ];
    (
        services
            .iter()
            .map(|s| format!("rq/{base}/{s}Request"))
            .collect(),
        services
            .iter()
            .map(|s| format!("rr/{base}/{s}Reply"))
            .collect(),
    )
}

/// A YAML scalar as a ROS 2 parameter value (integers that do not fit an int64 saturate).
fn value_of(v: &serde_yaml::Value) -> ParameterValue {
    match v {
        serde_yaml::Value::Bool(b) => ParameterValue::Boolean(*b),
        serde_yaml::Value::Number(n) if n.is_f64() => {
            ParameterValue::Double(n.as_f64().unwrap_or(f64::NAN))
        }
        serde_yaml::Value::Number(n) => {
            ParameterValue::Integer(n.as_i64().unwrap_or(if n.as_u64().is_some() {
                i64::MAX
            } else {
                0
            }))
        }
        serde_yaml::Value::String(s) => ParameterValue::String(s.clone()),
        other => ParameterValue::String(
            serde_yaml::to_string(other)
                .unwrap_or_default()
                .trim()
                .to_string(),
        ),
    }
}

/// Every parameter of `p` by name, as declared (the order of [`Params`]).
pub fn declared(p: &Params) -> Result<Vec<(String, ParameterValue)>, DeclareError> {
    let map = serde_yaml::to_value(p).map_err(|e| DeclareError::Listing(e.to_string()))?;
    let m = map
        .as_mapping()
        .ok_or_else(|| DeclareError::Listing("not a mapping".into()))?;
    Ok(m.iter()
        .filter_map(|(k, v)| Some((k.as_str()?.to_string(), value_of(v))))
        .collect())
}

/// The descriptor `describe_parameters` answers with for `name` (holding `value`).
pub fn descriptor(name: &str, value: &ParameterValue) -> ParameterDescriptor {
    let (description, range, constraints) = about(name);
    let dynamic = DYNAMIC.contains(&name);
    ParameterDescriptor {
        description: description.to_string(),
        additional_constraints: match dynamic {
            true => constraints.to_string(),
            false if constraints.is_empty() => "read-only: set at start-up".to_string(),
            false => format!("{constraints}; read-only: set at start-up"),
        },
        read_only: !dynamic,
        range,
        ..ParameterDescriptor::from_value(name, value)
    }
}

/// `p` with the dynamic parameter `name` set to `v`, if the node can run with it.
pub fn apply(p: &Params, name: &str, v: &ParameterValue) -> Result<Params, String> {
    let mut p = p.clone();
    let count = |i: &i64| u32::try_from(*i).map_err(|_| format!("{name} {i} is out of range"));
    match (name, v) {
        ("sampler", ParameterValue::String(s)) => p.sampler = s.clone(),
        ("steps", ParameterValue::Integer(i)) => p.steps = count(i)?,
        ("samples", ParameterValue::Integer(i)) => p.samples = count(i)?,
        ("cfg_scale", ParameterValue::Double(d)) => p.cfg_scale = *d,
        ("guidance_scale", ParameterValue::Double(d)) => p.guidance_scale = *d,
        ("output_fps", ParameterValue::Double(d)) => p.output_fps = *d,
        _ => return Err(format!("parameter '{name}' cannot be set to {v:?}")),
    }
    if !(p.cfg_scale.is_finite() && p.guidance_scale.is_finite()) {
        return Err(format!("{name} must be finite"));
    }
    check(&p).map_err(|e| e.to_string())?;
    Ok(p)
}

/// A value as `ros2 param get` prints it (`3`, `7.5`, `ddim`).
fn shown(v: &ParameterValue) -> String {
    match v {
        ParameterValue::Boolean(b) => b.to_string(),
        ParameterValue::Integer(i) => i.to_string(),
        ParameterValue::Double(d) => d.to_string(),
        ParameterValue::String(s) => super::logsafe::printable(s, 80),
        other => format!("{other:?}"),
    }
}

/// Node options declaring every parameter of `pipeline`'s parameters with its descriptor; a
/// set of a dynamic one replaces the pipeline's parameters for the next request.
pub fn node_options(pipeline: &Arc<Pipeline>) -> Result<NodeOptions, DeclareError> {
    let mut o = NodeOptions::new();
    for (name, value) in declared(&pipeline.params())? {
        let d = descriptor(&name, &value);
        o = o.declare_parameter_with_descriptor(&name, value, d);
    }
    let (check_with, apply_to) = (pipeline.clone(), pipeline.clone());
    // Read-only parameters are refused by their descriptor before these run.
    Ok(
        o.parameter_validator(Box::new(move |name, value| match DYNAMIC.contains(&name) {
            true => apply(&check_with.params(), name, value).map(|_| ()),
            false => Ok(()),
        }))
        .parameter_set_action(Box::new(move |name, value| {
            if DYNAMIC.contains(&name) {
                let current = apply_to.params();
                let next = apply(&current, name, value)?;
                if *current != next {
                    tracing::info!(
                        "parameter {name} set to {}; applies from the next request",
                        shown(value)
                    );
                    apply_to.set_params(next);
                }
            }
            Ok(())
        })),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_parameter_is_declared_with_its_type_and_the_dynamic_ones_writable() {
        let d = declared(&Params::default()).unwrap();
        let get = |n: &str| d.iter().find(|(k, _)| k == n).map(|(_, v)| v.clone());
        assert_eq!(get("steps"), Some(ParameterValue::Integer(10)));
        assert_eq!(get("output_fps"), Some(ParameterValue::Double(30.0)));
        assert_eq!(get("hint_max_age"), Some(ParameterValue::Double(1.0)));
        assert_eq!(get("guidance"), Some(ParameterValue::Boolean(true)));
        assert_eq!(get("sampler"), Some(ParameterValue::String("ddim".into())));
        for (name, value) in &d {
            let desc = descriptor(name, value);
            assert_eq!(desc.read_only, !DYNAMIC.contains(&name.as_str()), "{name}");
            assert!(!desc.description.is_empty(), "{name} has no description");
        }
        for n in DYNAMIC {
            assert!(get(n).is_some(), "{n} is not a parameter");
        }
    }

    #[test]
    fn sets_are_checked_as_at_start_up() {
        let p = Params::default();
        assert_eq!(
            apply(&p, "steps", &ParameterValue::Integer(3))
                .unwrap()
                .steps,
            3
        );
        let e = apply(&p, "sampler", &ParameterValue::String("euler".into())).unwrap_err();
        assert!(e.contains("'euler'"), "{e}");
        assert!(apply(&p, "samples", &ParameterValue::Integer(0)).is_err());
        assert!(apply(&p, "steps", &ParameterValue::Integer(-1)).is_err());
        assert!(apply(&p, "cfg_scale", &ParameterValue::Double(f64::NAN)).is_err());
        assert!(apply(&p, "checkpoint", &ParameterValue::String("x".into())).is_err());
    }
}
