//! The node's parameters: defaults, the ROS 2 environment (`ROS_DOMAIN_ID`,
//! `ROS_AUTOMATIC_DISCOVERY_RANGE`, `ROS_LOCALHOST_ONLY`), ROS 2 params files and `--ros-args`
//! (read by `args`: `-p`, `-r` with `__node`/`__ns`, `--params-file`, `--log-level`,
//! `--enclave`), applied as rclcpp applies them to the node's fully qualified name.

use anyhow::{Context, Result, anyhow, bail};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Every parameter of `sight node` (documented in config/sight_node.yaml).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// DDS domain id (default: `ROS_DOMAIN_ID`, else 0).
    pub domain_id: u16,
    /// Keep all DDS traffic on 127.0.0.1 (default: true when `ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`
    /// or `ROS_LOCALHOST_ONLY=1`).
    pub loopback_only: bool,
    /// Checkpoint directory.
    pub checkpoint: String,
    /// Retrieval database directory ("" disables retrieval and penetration guidance).
    pub database: String,
    /// Use `/clock` (rosgraph_msgs/Clock) as the node's time instead of the system clock.
    pub use_sim_time: bool,
    /// Raw camera images (sensor_msgs/Image). Topic names may be relative (resolved in the
    /// node's namespace: `camera/image_raw` is `/arm1/camera/image_raw` under `__ns:=/arm1`),
    /// private (`~/x`: under the node's name) or absolute.
    pub image_topic: String,
    /// Which one image topic is subscribed, as image_transport's `image_transport` parameter:
    /// `raw` (`image_topic`) or `compressed` (`compressed_image_topic`).
    pub image_transport: String,
    /// Compressed camera images (sensor_msgs/CompressedImage), read when `image_transport` is
    /// `compressed`; "" = image_transport's name, `<image_topic>/compressed`.
    pub compressed_image_topic: String,
    /// Task text (std_msgs/String).
    pub task_topic: String,
    /// Hand detections (vision_msgs/Detection2DArray) placing the wrist crop; "" to not subscribe.
    pub detections_topic: String,
    /// Only detections whose best class id is this one place the crop ("" accepts any).
    pub detection_class: String,
    /// The right wrist's 3D pose in the camera frame (geometry_msgs/PoseStamped); "" to not subscribe.
    pub wrist_pose_topic: String,
    /// Output trajectories (sight_msgs/HoiTrajectories).
    pub trajectories_topic: String,
    /// Output markers for RViz and Foxglove (visualization_msgs/MarkerArray).
    pub markers_topic: String,
    /// Output diagnostics (diagnostic_msgs/DiagnosticArray).
    pub diagnostics_topic: String,
    /// The camera's calibration (sensor_msgs/CameraInfo), whose intrinsics place unanchored answers on /tf; "" to not subscribe.
    pub camera_info_topic: String,
    /// Output trajectory_msgs/MultiDOFJointTrajectory of the first sample, per answer; "" to not publish.
    pub joint_trajectory_topic: String,
    /// Prefix of the nav_msgs/Path topics, one per tracked body (`<prefix>/right_wrist`, ...); "" to not publish.
    pub paths_topic: String,
    /// Frame the answers are expressed in when TF connects it to the image's ("": the image's
    /// optical frame). Unanchored answers stay in `wrist_origin_frame`, which /tf places.
    pub target_frame: String,
    /// Depth (m, along the optical axis) at which /tf places the wrist of an unanchored answer.
    pub nominal_wrist_depth: f64,
    /// Frame id of trajectories that no wrist pose anchors (camera axes, origin at the right wrist's first-frame position).
    pub wrist_origin_frame: String,
    /// Samples K per request.
    pub samples: u32,
    /// "ddim" or "ddpm".
    pub sampler: String,
    /// DDIM steps.
    pub steps: u32,
    /// DDIM eta.
    pub eta: f64,
    /// Seed of the first request (each request adds its sequence number).
    pub seed: u64,
    /// Classifier-free guidance scale (0: the model's).
    pub cfg_scale: f64,
    /// Penetration guidance with the retrieved mesh.
    pub guidance: bool,
    /// Penetration guidance scale.
    pub guidance_scale: f64,
    /// Fraction of the denoising steps before penetration guidance starts.
    pub guidance_start: f64,
    /// Where the guidance gradient applies: "x0" (the predicted clean sample) or "mean" (the posterior mean).
    pub guidance_target: String,
    /// Exact inside tests and nearest vertices instead of the signed-distance grids (slower).
    pub guidance_exact: bool,
    /// Generate both hands.
    pub two_hands: bool,
    /// Keyframes drawn in the marker array.
    pub marker_keyframes: u32,
    /// Seconds a detection or wrist pose stays valid for later images.
    pub hint_max_age: f64,
    // --- hostile input (issue 17) ---
    /// Largest image accepted, pixels (width x height; compressed images by their header's size, before decoding).
    pub max_image_pixels: u64,
    /// Longest task text accepted, characters (after trimming).
    pub max_task_chars: u32,
    /// Farthest wrist-pose hint accepted from the camera, metres (farther or non-finite hints are refused).
    pub max_wrist_distance: f64,
    // --- hand model (issue 15) ---
    /// MANO directory (MANO_RIGHT.pkl, MANO_LEFT.pkl) or one model file for the joints, markers and
    /// guidance; "" = the built-in hand. Must be the hand model the checkpoint records.
    pub mano: String,
    /// Rate (Hz) of the answer's frames over the paper's 6.53 s horizon (30: 196 frames), resampled
    /// from the model's frames (`motion::resample`); 0 keeps the model's own frames and rate.
    pub output_fps: f64,
    /// Score in [0, 1] a task text needs to match a known (training) task, else it is refused and
    /// the previous task kept; negative: the text encoder's default (0.75 built-in, 0.9 CLIP).
    pub task_match_threshold: f64,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            domain_id: 0,
            loopback_only: false,
            use_sim_time: false,
            checkpoint: "models/default".into(),
            database: "models/default/db".into(),
            image_topic: "camera/image_raw".into(),
            image_transport: "raw".into(),
            compressed_image_topic: String::new(),
            task_topic: "sight/task".into(),
            detections_topic: "hand_detections".into(),
            detection_class: String::new(),
            wrist_pose_topic: "hand/wrist_pose".into(),
            trajectories_topic: "sight/trajectories".into(),
            markers_topic: "sight/markers".into(),
            diagnostics_topic: "/diagnostics".into(),
            camera_info_topic: "camera/camera_info".into(),
            joint_trajectory_topic: "sight/joint_trajectory".into(),
            paths_topic: "sight/paths".into(),
            target_frame: String::new(),
            nominal_wrist_depth: crate::render::overlay::DEFAULT_WRIST_DEPTH,
            wrist_origin_frame: "sight_wrist_origin".into(),
            samples: 1,
            sampler: "ddim".into(),
            steps: 10,
            eta: 0.0,
            seed: 0,
            cfg_scale: 0.0,
            guidance: true,
            guidance_scale: 7.0,
            guidance_start: 0.1,
            guidance_target: "x0".into(),
            guidance_exact: false,
            two_hands: false,
            marker_keyframes: 6,
            hint_max_age: 1.0,
            // --- hostile input (issue 17) ---
            max_image_pixels: super::image::DEFAULT_MAX_PIXELS,
            max_task_chars: 256,
            max_wrist_distance: 10.0,
            // --- hand model (issue 15) ---
            mano: String::new(),
            output_fps: 30.0,
            task_match_threshold: -1.0,
        }
    }
}

/// The node's default name (`-r __node:=NAME` renames it); its params-file section is
/// `sight_node:` (or `/**`, or any key that matches the node's fully qualified name).
pub const NODE_NAME: &str = "sight_node";

/// Parameters, names and ROS arguments after defaults, params files and `--ros-args`.
#[derive(Clone, Debug)]
pub struct Resolved {
    /// The parameters.
    pub params: Params,
    /// The node's name and namespace after `__node`/`__ns`, and the `-r` topic rules.
    pub names: super::names::Names,
    /// `--enclave` / `-e`: the SROS2 enclave (`ROS_SECURITY_ENCLAVE_OVERRIDE` wins over it).
    pub enclave: Option<String>,
    /// The `ROS_SECURITY_*` variables.
    pub security: super::security::SecurityEnv,
    /// `--log-level` settings.
    pub log_levels: super::args::LogLevels,
    /// `--enable-stdout-logs` / `--disable-stdout-logs` (default: on).
    pub stdout_logs: bool,
    /// `--enable-rosout-logs` / `--disable-rosout-logs` (rcl's default: on).
    pub rosout_logs: bool,
}

impl Default for Resolved {
    fn default() -> Self {
        Resolved {
            params: Params::default(),
            names: super::names::Names {
                node: NODE_NAME.into(),
                namespace: "/".into(),
                rules: Vec::new(),
            },
            enclave: None,
            security: Default::default(),
            log_levels: Default::default(),
            stdout_logs: true,
            rosout_logs: true,
        }
    }
}

impl Resolved {
    /// The fully qualified name the topic `name` resolves to for this node (expanded in its
    /// namespace, then remapped). The node's topic parameters were resolved once in
    /// [`resolve`], so this cannot fail for them; other names go through [`Resolved::try_topic`].
    pub fn topic(&self, name: &str) -> String {
        self.try_topic(name).unwrap_or_else(|_| name.to_string())
    }

    /// [`Resolved::topic`], or why `name` does not resolve to a valid topic name.
    pub fn try_topic(&self, name: &str) -> Result<String> {
        self.names.resolve_topic(name).map_err(|e| anyhow!("{e}"))
    }

    /// The level `--log-level` gives the node's logger (`arm1.anticipator`), if any.
    pub fn log_level(&self) -> Option<super::names::LogLevel> {
        self.log_levels.level_of(&self.names.logger_name())
    }
}

fn set(params: &mut Params, name: &str, value: serde_yaml::Value) -> Result<()> {
    let mut map = serde_yaml::to_value(&*params)?;
    let m = map
        .as_mapping_mut()
        .ok_or_else(|| anyhow!("parameters are not a mapping"))?;
    let key = serde_yaml::Value::String(name.to_string());
    let Some(old) = m.get(&key) else {
        bail!("unknown parameter '{name}' (see config/sight_node.yaml)")
    };
    // `-p steps:=10` arrives as YAML; a string parameter given a number keeps the text.
    let value = match (old, &value) {
        (serde_yaml::Value::String(_), v) if !v.is_string() => {
            serde_yaml::Value::String(serde_yaml::to_string(v)?.trim().to_string())
        }
        (serde_yaml::Value::Number(o), serde_yaml::Value::Number(n))
            if o.is_f64() && !n.is_f64() =>
        {
            serde_yaml::Value::Number(n.as_f64().unwrap_or(0.0).into())
        }
        _ => value,
    };
    m.insert(key, value);
    *params = serde_yaml::from_value(map).map_err(|e| anyhow!("parameter '{name}': {e}"))?;
    Ok(())
}

/// Applies the ROS 2 environment, as rcl does, read through `var`: `ROS_DOMAIN_ID` sets
/// `domain_id` (empty: unset); `ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST` (Jazzy) or
/// `ROS_LOCALHOST_ONLY=1` (Humble, deprecated in Jazzy but still honoured) set `loopback_only`.
/// `OFF` (no discovery beyond the process) has no equivalent here: it is refused, like an
/// unknown value. Params files and `-p` are applied after this, so they win.
pub fn apply_env(params: &mut Params, var: &dyn Fn(&str) -> Option<String>) -> Result<()> {
    let get = |name: &str| {
        var(name)
            .map(|v| v.trim().to_string())
            .filter(|v| !v.is_empty())
    };
    if let Some(v) = get("ROS_DOMAIN_ID") {
        params.domain_id = v
            .parse()
            .ok()
            .filter(|d| *d <= 232)
            .ok_or_else(|| anyhow!("ROS_DOMAIN_ID '{v}' is not a domain id (0-232)"))?;
    }
    match get("ROS_AUTOMATIC_DISCOVERY_RANGE").as_deref() {
        None | Some("SUBNET") | Some("SYSTEM_DEFAULT") => {}
        Some("LOCALHOST") => params.loopback_only = true,
        Some(other) => bail!(
            "ROS_AUTOMATIC_DISCOVERY_RANGE '{other}' is not supported (SUBNET, LOCALHOST, SYSTEM_DEFAULT)"
        ),
    }
    match get("ROS_LOCALHOST_ONLY").as_deref() {
        None | Some("0") => {}
        Some("1") => params.loopback_only = true,
        Some(other) => bail!("ROS_LOCALHOST_ONLY '{other}' is not 0 or 1"),
    }
    Ok(())
}

/// Resolves parameters from the process environment (see [`apply_env`]), an optional params
/// file and the words after `--ros-args`.
pub fn resolve(params_file: Option<&Path>, ros_args: &[String]) -> Result<Resolved> {
    resolve_with_env(params_file, ros_args, &|name| std::env::var(name).ok())
}

/// [`resolve`] with the environment read through `var` (tests pass their own).
pub fn resolve_with_env(
    params_file: Option<&Path>,
    ros_args: &[String],
    var: &dyn Fn(&str) -> Option<String>,
) -> Result<Resolved> {
    let mut r = Resolved {
        security: super::security::SecurityEnv::read(var),
        ..Resolved::default()
    };
    apply_env(&mut r.params, var)?;
    // sight's own --params-file comes before every ROS argument, as if it were the first.
    let mut a = super::args::RosArgs::default();
    if let Some(f) = params_file {
        super::args::read_params_file(f, &mut a.overrides)?;
        a.params_files.push(f.display().to_string());
    }
    let parsed = super::args::RosArgs::parse(ros_args)?;
    for (key, list) in parsed.overrides.entries {
        for o in list {
            a.overrides.add(&key, o);
        }
    }
    a.params_files.extend(parsed.params_files);
    r.names = super::names::Names::new(NODE_NAME, "/", parsed.rules).map_err(|e| anyhow!("{e}"))?;
    r.enclave = parsed.enclave;
    r.log_levels = parsed.log_levels;
    r.stdout_logs = parsed.stdout_logs;
    r.rosout_logs = parsed.rosout_logs;
    let fqn = r.names.fqn();
    // rclcpp applies every section whose node name matches (`/**`, `/arm1/*`, the full name);
    // sections for other nodes are not for this one. A name this node does not have is a typo
    // when the section or `-p` names this node, but another node's parameter under a wildcard.
    for (o, exact) in a.overrides.for_node(&fqn) {
        let from_cli = o.source.starts_with("-p ");
        match set(&mut r.params, &o.name, o.value.clone()) {
            Err(_) if !exact && !from_cli && !field_exists(&o.name) => {
                tracing::debug!(
                    "{}: parameter '{}' is not one of {fqn}'s; ignored",
                    o.source,
                    o.name
                );
            }
            res => res.with_context(|| o.source.clone())?,
        }
    }
    let keys = a.overrides.keys();
    if !a.params_files.is_empty()
        && !keys
            .iter()
            .any(|k| super::names::params_node_matches(k, &fqn))
    {
        tracing::warn!(
            "no section of {} applies to {fqn} (node names: {})",
            a.params_files.join(", "),
            keys.join(", ")
        );
    }
    check(&r.params)?;
    for (n, t) in topic_params(&r.params) {
        if !t.is_empty() {
            r.try_topic(t).with_context(|| format!("{n} '{t}'"))?;
        }
    }
    Ok(r)
}

fn field_exists(name: &str) -> bool {
    serde_yaml::to_value(Params::default())
        .ok()
        .and_then(|v| v.as_mapping().map(|m| m.contains_key(name)))
        .unwrap_or(false)
}

/// The topic parameters with their names.
pub fn topic_params(p: &Params) -> [(&'static str, &String); 11] {
    [
        ("image_topic", &p.image_topic),
        ("compressed_image_topic", &p.compressed_image_topic),
        ("task_topic", &p.task_topic),
        ("detections_topic", &p.detections_topic),
        ("wrist_pose_topic", &p.wrist_pose_topic),
        ("trajectories_topic", &p.trajectories_topic),
        ("markers_topic", &p.markers_topic),
        ("diagnostics_topic", &p.diagnostics_topic),
        ("camera_info_topic", &p.camera_info_topic),
        ("joint_trajectory_topic", &p.joint_trajectory_topic),
        ("paths_topic", &p.paths_topic),
    ]
}

/// Rejects parameter values the node cannot run with.
pub fn check(p: &Params) -> Result<()> {
    if p.domain_id > 232 {
        bail!("domain_id {} is out of range (0-232)", p.domain_id);
    }
    super::transport::check(p)?;
    if p.sampler != "ddim" && p.sampler != "ddpm" {
        bail!("sampler '{}' is not ddim or ddpm", p.sampler);
    }
    if p.samples == 0 || p.samples > 64 {
        bail!("samples {} is out of range (1-64)", p.samples);
    }
    if p.steps == 0 {
        bail!("steps must be at least 1");
    }
    if p.guidance_target != "x0" && p.guidance_target != "mean" {
        bail!("guidance_target '{}' is not x0 or mean", p.guidance_target);
    }
    if !(p.output_fps.is_finite() && (0.0..=1000.0).contains(&p.output_fps)) {
        bail!(
            "output_fps {} is not in [0, 1000] (0: the model's own rate)",
            p.output_fps
        );
    }
    if !(p.task_match_threshold.is_finite() && p.task_match_threshold <= 1.0) {
        bail!(
            "task_match_threshold {} is not in [0, 1] (negative: the text encoder's default)",
            p.task_match_threshold
        );
    }
    if !(p.nominal_wrist_depth.is_finite() && p.nominal_wrist_depth > 0.0) {
        bail!(
            "nominal_wrist_depth {} is not a positive number of metres",
            p.nominal_wrist_depth
        );
    }
    if !(0.0..=1.0).contains(&p.guidance_start) {
        bail!("guidance_start {} is not in [0, 1]", p.guidance_start);
    }
    // --- hostile input (issue 17) ---
    if p.max_image_pixels == 0 {
        bail!("max_image_pixels must be at least 1");
    }
    if p.max_task_chars == 0 {
        bail!("max_task_chars must be at least 1");
    }
    if !(p.max_wrist_distance.is_finite() && p.max_wrist_distance > 0.0) {
        bail!(
            "max_wrist_distance {} is not a positive number of metres",
            p.max_wrist_distance
        );
    }
    for (n, t) in topic_params(p) {
        let optional = matches!(
            n,
            "compressed_image_topic"
                | "detections_topic"
                | "wrist_pose_topic"
                | "camera_info_topic"
                | "joint_trajectory_topic"
                | "paths_topic"
        );
        if t.is_empty() && optional {
            continue;
        }
        // Relative names resolve in the node's namespace, `~/x` in its private one.
        super::names::validate_topic_name(t).map_err(|e| anyhow!("{n}: {e}"))?;
    }
    Ok(())
}
