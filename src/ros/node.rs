//! `sight node`: the ROS 2 node (ros2-client over rustdds).
//!
//! Subscribes to camera images (one transport, raw or compressed, as image_transport; sensor-data QoS), the task text,
//! optionally hand detections and the wrist pose, and `/tf` + `/tf_static` (tf2_ros's QoS, into a
//! [`TfBuffer`]); publishes trajectories, markers and the planner's standard messages (reliable,
//! transient local, depth 1), diagnostics, and on `/tf` the frame of each unanchored answer. A reader thread takes messages off DDS and keeps only the newest image
//! in a one-slot mailbox; an inference thread answers it, so a slow model never builds a queue:
//! an image replaced before inference took it is counted as dropped.
//!
//! Peers are not trusted (docs/reliability.md): the reader thread sizes each image from its
//! header without decoding it, keeps only the newest acceptable one undecoded, and the inference
//! thread decodes just the image it answers. Oversized or malformed images, over-long tasks, task
//! texts no known task matches and implausible hints are refused, counted by kind in the
//! diagnostics and logged at most once a second per kind, with peer text escaped.
//!
//! The node's name, namespace and topic names come resolved from `params::Resolved` (rcl's
//! rules, `names`); its time is `clock::NodeClock` (`/clock` under `use_sim_time`). When `stop`
//! is set (SIGINT/SIGTERM in `sight node`) it returns within a moment, without waiting for an
//! answer in progress, and drops its participant so peers see it leave.

use super::clock::{CLOCK_TOPIC, NodeClock, clock_qos};
use super::guard::{check_same_frame, check_task, check_wrist_position};
use super::image::{from_compressed_limited, from_image_limited, probe_compressed, probe_image};
use super::logsafe::{RateLimited, printable};
use super::params::Resolved;
use super::pipeline::{Input, Pipeline};
use super::security::{self, Plan};
use super::tf::TfBuffer;
use super::transport::ImageSource;
use super::types::*;
use anyhow::{Result, anyhow};
use ros2_client::qos::{Durability, History, WhenFull};
use ros2_client::{
    Context, MessageTypeName, Name, Node, NodeName, Publisher, QosProfile, Subscription,
};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration as StdDuration, Instant};

/// A callback the node calls with every answer it publishes (the in-process demo prints them).
pub type AnswerCallback = Box<dyn FnMut(&HoiTrajectories) + Send>;

/// Counters the node reports in its diagnostics.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Counters {
    /// Images answered.
    pub answered: u64,
    /// Images superseded before inference took them.
    pub dropped: u64,
    /// Images that arrived before any task.
    pub no_task: u64,
    /// Messages that could not be used, of every kind below plus unreadable (undecodable CDR) ones.
    pub rejected: u64,
    /// Images refused: unsupported encoding or format, inconsistent size/step/data, a size over
    /// `max_image_pixels`, or pixels that do not decode.
    pub rejected_images: u64,
    /// Task texts refused (empty, or longer than `max_task_chars`).
    pub rejected_tasks: u64,
    /// Task texts refused because no known (training) task matches them well enough
    /// (`task_match_threshold`); the previous task stays.
    pub unknown_tasks: u64,
    /// Hints refused: wrist poses non-finite, too far or in a frame TF cannot bring into the
    /// image's; detections off the image or in another frame; invalid transforms on /tf.
    pub rejected_hints: u64,
    /// Requests the pipeline failed on (including the implausible answers below).
    pub failed: u64,
    /// Answers refused because a value was non-finite or absurd (never published).
    pub implausible: u64,
}

/// An image taken off DDS, checked by its header but not decoded yet.
enum Frame {
    Raw(Image),
    Compressed(CompressedImage),
}

/// A request whose image the inference thread decodes when it takes it.
struct Pending {
    frame: Frame,
    task: String,
    wrist_px: Option<(f64, f64)>,
    wrist_position: Option<nalgebra::Vector3<f64>>,
    /// The camera's intrinsics when its CameraInfo describes this image.
    intrinsics: Option<crate::render::Intrinsics>,
    received: Instant,
    sequence: u64,
}

impl Pending {
    fn header(&self) -> &Header {
        match &self.frame {
            Frame::Raw(m) => &m.header,
            Frame::Compressed(m) => &m.header,
        }
    }

    /// Decodes the image (at most `max_pixels`) into the pipeline's input.
    fn decode(self, max_pixels: u64) -> Result<Input> {
        let (image, header) = match self.frame {
            Frame::Raw(m) => (from_image_limited(&m, max_pixels)?, m.header),
            Frame::Compressed(m) => (from_compressed_limited(&m, max_pixels)?, m.header),
        };
        Ok(Input {
            image,
            header,
            task: self.task,
            wrist_px: self.wrist_px,
            wrist_position: self.wrist_position,
            received: self.received,
            sequence: self.sequence,
        })
    }
}

#[derive(Default)]
struct Mailbox {
    input: Option<Pending>,
    counters: Counters,
    stop: bool,
    /// The last request's outcome: its latency, or why it failed.
    last: Option<std::result::Result<f32, String>>,
}

/// diagnostic_updater's levels (diagnostic_msgs/DiagnosticStatus).
const OK: u8 = 0;
const WARN: u8 = 1;
const ERROR: u8 = 2;
const STALE: u8 = 3;

/// How long without any image before the periodic status says STALE.
const STALE_AFTER: StdDuration = StdDuration::from_secs(5);

/// The node's name and namespace after `__node` / `__ns`.
pub fn identity(r: &Resolved) -> (String, String) {
    (r.names.node.clone(), r.names.namespace.clone())
}

/// Creates a plain DDS context for `domain`, on 127.0.0.1 only when `loopback`.
pub fn context(domain: u16, loopback: bool) -> Result<Context> {
    secure_context(domain, loopback, &Plan::Plain)
}

/// Creates a DDS context for `domain` (on 127.0.0.1 only when `loopback`), with DDS Security
/// from the enclave when `plan` says so.
pub fn secure_context(domain: u16, loopback: bool, plan: &Plan) -> Result<Context> {
    let mut b = rustdds::DomainParticipantBuilder::new(domain);
    if loopback {
        b = b.with_only_networks([std::net::IpAddr::from([127, 0, 0, 1])]);
    }
    let what = if loopback { " on loopback" } else { "" };
    let dp = match plan {
        Plan::Plain => b
            .build()
            .map_err(|e| anyhow!("cannot join DDS domain {domain}{what}: {e:?}"))?,
        #[cfg(feature = "security")]
        Plan::Secure { enclave, dir } => b
            .builtin_security(super::security::config_files(dir))
            .build()
            .map_err(|e| {
                anyhow!(
                    "cannot join DDS domain {domain}{what} with DDS Security: the enclave {enclave} ({}) was refused: {e:?}",
                    dir.display()
                )
            })?,
        #[cfg(not(feature = "security"))]
        Plan::Secure { .. } => {
            anyhow::bail!("this sight was built without the `security` feature")
        }
    };
    Context::from_domain_participant(dp).map_err(|e| anyhow!("cannot create ROS 2 context: {e:?}"))
}

/// Sensor-data QoS (rclcpp's SensorDataQoS: best effort, volatile, keep last 5), for camera
/// images; the mailbox, not DDS, decides which image is answered, so drops are counted.
pub fn sensor_qos() -> QosProfile {
    QosProfile::subscription_default()
        .reliability_best_effort()
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 5 })
}

/// The answers' QoS: reliable, transient local, keep last 1, so a planner or viewer that starts
/// after an answer still gets the last one (as robot_state_publisher's robot_description).
pub fn answer_qos() -> QosProfile {
    QosProfile::publisher_default()
        .reliability_reliable(WhenFull::DEFAULT)
        .durability(Durability::TransientLocal)
        .history(History::KeepLast { depth: 1 })
}

/// Best-effort QoS (volatile, keep last 10), for detections and wrist poses: a best-effort
/// reader matches reliable and best-effort writers alike (many detectors and pose estimators
/// publish best effort, which a reliable reader never matches), and only the newest hint is used.
pub fn hint_qos() -> QosProfile {
    QosProfile::subscription_default()
        .reliability_best_effort()
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 10 })
}

/// Reliable QoS (keep last 10), for tasks and diagnostics.
pub fn reliable_qos() -> QosProfile {
    QosProfile::publisher_default()
        .reliability_reliable(WhenFull::DEFAULT)
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 10 })
}

fn type_name<T: RosMessage>() -> MessageTypeName {
    let mut it = T::NAME.split('/');
    let pkg = it.next().unwrap_or("");
    MessageTypeName::new(pkg, it.next_back().unwrap_or(""))
}

/// A subscription to `topic` of message type `T`.
pub fn subscribe<T: RosMessage + 'static>(
    node: &mut Node,
    topic: &str,
    qos: QosProfile,
) -> Result<Subscription<T>> {
    let name = Name::parse(topic).map_err(|e| anyhow!("topic name '{topic}': {e:?}"))?;
    let t = node
        .create_topic(&name, type_name::<T>(), &qos)
        .map_err(|e| anyhow!("topic {topic}: {e:?}"))?;
    node.create_subscription::<T>(&t, Some(qos))
        .map_err(|e| anyhow!("subscription {topic}: {e:?}"))
}

/// A publisher on `topic` of message type `T`.
pub fn advertise<T: RosMessage + serde::Serialize>(
    node: &mut Node,
    topic: &str,
    qos: QosProfile,
) -> Result<Publisher<T>> {
    let name = Name::parse(topic).map_err(|e| anyhow!("topic name '{topic}': {e:?}"))?;
    let t = node
        .create_topic(&name, type_name::<T>(), &qos)
        .map_err(|e| anyhow!("topic {topic}: {e:?}"))?;
    node.create_publisher::<T>(&t, Some(qos))
        .map_err(|e| anyhow!("publisher {topic}: {e:?}"))
}

/// Hands every waiting message of `sub` to `each`, one at a time (so a burst is never held in
/// memory at once); unreadable ones are counted and logged (rate-limited).
fn drain<T: RosMessage + serde::de::DeserializeOwned + 'static>(
    sub: &Option<Subscription<T>>,
    topic: &str,
    rejected: &mut u64,
    log: &mut RateLimited,
    mut each: impl FnMut(T),
) {
    let Some(sub) = sub else { return };
    loop {
        match sub.take() {
            Ok(Some((m, _))) => each(m),
            Ok(None) => break,
            Err(e) => {
                log.warn(|| format!("{topic}: dropped an unreadable message: {e:?}"));
                *rejected += 1;
            }
        }
    }
}

/// A DiagnosticArray as diagnostic_updater publishes one: the status named
/// `<node name>: pipeline`, hardware_id `sight`, the counters as values.
fn diagnostics(
    node: &str,
    c: &Counters,
    level: u8,
    message: &str,
    latency: Option<f32>,
    stamp: Time,
) -> DiagnosticArray {
    let kv = |k: &str, v: String| KeyValue {
        key: k.into(),
        value: v,
    };
    let mut values = vec![
        kv("answered", c.answered.to_string()),
        kv("dropped_images", c.dropped.to_string()),
        kv("images_without_task", c.no_task.to_string()),
        kv("rejected_messages", c.rejected.to_string()),
        kv("rejected_images", c.rejected_images.to_string()),
        kv("rejected_tasks", c.rejected_tasks.to_string()),
        kv("unknown_tasks", c.unknown_tasks.to_string()),
        kv("rejected_hints", c.rejected_hints.to_string()),
        kv("failed_requests", c.failed.to_string()),
        kv("implausible_answers", c.implausible.to_string()),
    ];
    if let Some(l) = latency {
        values.push(kv("latency_s", format!("{l:.3}")));
    }
    DiagnosticArray {
        header: Header {
            stamp,
            frame_id: String::new(),
        },
        status: vec![DiagnosticStatus {
            level,
            name: format!("{node}: pipeline"),
            message: message.into(),
            hardware_id: "sight".into(),
            values,
        }],
    }
}

/// The standard messages of each answer: the MultiDOFJointTrajectory and one Path per body.
struct PlannerPublishers {
    joints: Option<Publisher<MultiDofJointTrajectory>>,
    paths: Vec<(&'static str, Publisher<NavPath>)>,
}

impl PlannerPublishers {
    fn new(node: &mut Node, r: &Resolved) -> Result<PlannerPublishers> {
        let p = &r.params;
        let joints = (!p.joint_trajectory_topic.is_empty())
            .then(|| advertise(node, &r.topic(&p.joint_trajectory_topic), answer_qos()))
            .transpose()?;
        let mut paths = Vec::new();
        if !p.paths_topic.is_empty() {
            for body in super::planner::BODIES {
                let topic = r.topic(&super::planner::path_topic(&p.paths_topic, body));
                paths.push((body, advertise(node, &topic, answer_qos())?));
            }
        }
        Ok(PlannerPublishers { joints, paths })
    }

    fn publish(&self, t: &HoiTrajectories) {
        if let Some(j) = &self.joints
            && let Err(e) = j.publish(super::planner::joint_trajectory(t))
        {
            tracing::warn!("cannot publish the joint trajectory: {e:?}");
        }
        if self.paths.is_empty() {
            return;
        }
        for ((body, path), (_, publisher)) in super::planner::paths(t).into_iter().zip(&self.paths)
        {
            if let Err(e) = publisher.publish(path) {
                tracing::warn!("cannot publish the {body} path: {e:?}");
            }
        }
    }
}

/// The hints that place and anchor a crop, with when they arrived ([`NodeClock::age_secs`]).
#[derive(Default)]
struct Hints {
    detections: Option<(f64, Detection2DArray)>,
    wrist: Option<(f64, PoseStamped)>,
}

/// Runs the node until `stop` is set. `on_answer` sees every published answer (the demo's live
/// mode and tests use it).
pub fn run(
    r: &Resolved,
    stop: Arc<AtomicBool>,
    mut on_answer: Option<AnswerCallback>,
) -> Result<Counters> {
    let p = r.params.clone();
    let (node_name, namespace) = identity(r);
    // Security first: a node that must not join unprotected refuses before loading its model.
    let fqn = r.names.fqn();
    let plan = security::plan(
        &r.security,
        r.enclave.as_deref(),
        &fqn,
        cfg!(feature = "security"),
    )?;
    // Shared with the reader thread, which matches each task text as it arrives.
    let pipeline = Arc::new(Pipeline::load(&p)?);
    let ctx = secure_context(p.domain_id, p.loopback_only, &plan)?;
    // Parameters through the ROS 2 parameter services; the node's own /rosout writer below has
    // rcl's QoS (ros2-client's keeps one record).
    let mut node = ctx
        .new_node(
            NodeName::new(&r.names.namespace, &r.names.node).map_err(|e| anyhow!("{e:?}"))?,
            super::node_params::node_options(&pipeline)?.enable_rosout(false),
        )
        .map_err(|e| anyhow!("cannot create node: {e:?}"))?;
    // rclcpp's TimeSource: with use_sim_time the node's time is the newest /clock.
    let clock = NodeClock::new(p.use_sim_time);
    let clock_sub = p
        .use_sim_time
        .then(|| subscribe::<ClockMsg>(&mut node, CLOCK_TOPIC, clock_qos()))
        .transpose()?;
    // `--disable-rosout-logs` turns it off, as in rcl.
    let rosout = r
        .rosout_logs
        .then(|| {
            super::rosout::start(
                &mut node,
                &ctx.get_rosout_topic(),
                &super::rosout::logger_name(&namespace, &node_name),
            )
        })
        .transpose()?;
    // The Spinner answers the parameter services (and tracks discovery, and /clock under
    // use_sim_time) until the node is dropped.
    let spinner = node
        .spinner()
        .map_err(|e| anyhow!("cannot start the parameter services: {e:?}"))?;
    let spin = std::thread::Builder::new()
        .name("sight-spinner".into())
        .spawn(move || futures::executor::block_on(spinner.spin()))?;
    let opt = |t: &str| (!t.is_empty()).then(|| r.topic(t));
    // One transport, as an image_transport subscriber (super::transport).
    let source = super::transport::image_source(r);
    let (image_sub, compressed_sub) = match &source {
        ImageSource::Raw(t) => (Some(subscribe::<Image>(&mut node, t, sensor_qos())?), None),
        ImageSource::Compressed(t) => (
            None,
            Some(subscribe::<CompressedImage>(&mut node, t, sensor_qos())?),
        ),
    };
    let task_sub = Some(subscribe::<StringMsg>(
        &mut node,
        &r.topic(&p.task_topic),
        reliable_qos(),
    )?);
    let det_sub = opt(&p.detections_topic)
        .map(|t| subscribe::<Detection2DArray>(&mut node, &t, hint_qos()))
        .transpose()?;
    let wrist_sub = opt(&p.wrist_pose_topic)
        .map(|t| subscribe::<PoseStamped>(&mut node, &t, hint_qos()))
        .transpose()?;
    // Best effort matches camera drivers publishing either way.
    let info_sub = opt(&p.camera_info_topic)
        .map(|t| subscribe::<CameraInfo>(&mut node, &t, sensor_qos()))
        .transpose()?;
    let traj_pub =
        advertise::<HoiTrajectories>(&mut node, &r.topic(&p.trajectories_topic), answer_qos())?;
    let marker_pub = advertise::<MarkerArray>(&mut node, &r.topic(&p.markers_topic), answer_qos())?;
    let planner = PlannerPublishers::new(&mut node, r)?;
    // TF: read both topics into one buffer (tf2_ros's TransformListener), broadcast the frame of
    // unanchored answers.
    let tf_sub = Some(subscribe::<TfMessage>(
        &mut node,
        &r.topic("/tf"),
        super::tf::tf_listener_qos(),
    )?);
    let tf_static_sub = Some(subscribe::<TfMessage>(
        &mut node,
        &r.topic("/tf_static"),
        super::tf::tf_static_qos(),
    )?);
    let tf_pub =
        advertise::<TfMessage>(&mut node, &r.topic("/tf"), super::tf::tf_broadcaster_qos())?;
    let tf_buffer = Arc::new(Mutex::new(TfBuffer::default()));
    let diag_pub = Arc::new(advertise::<DiagnosticArray>(
        &mut node,
        &r.topic(&p.diagnostics_topic),
        reliable_qos(),
    )?);
    tracing::info!(
        "{fqn} on domain {}{}{}: images on {} ({}), task on {}, answers on {}{}",
        p.domain_id,
        if p.loopback_only { " (loopback)" } else { "" },
        match &plan {
            Plan::Plain => String::new(),
            Plan::Secure { enclave, .. } => format!(" with DDS Security (enclave {enclave})"),
        },
        source.topic(),
        p.image_transport,
        r.topic(&p.task_topic),
        r.topic(&p.trajectories_topic),
        if p.use_sim_time {
            "; time from /clock"
        } else {
            ""
        }
    );

    let mailbox = Arc::new((Mutex::new(Mailbox::default()), Condvar::new()));
    let max_pixels = p.max_image_pixels;
    let worker = {
        let mailbox = mailbox.clone();
        let pipeline = pipeline.clone();
        let tf_buffer = tf_buffer.clone();
        let target_frame = p.target_frame.clone();
        let depth = p.nominal_wrist_depth;
        let diag_pub = diag_pub.clone();
        let node_name = node_name.clone();
        std::thread::Builder::new()
            .name("sight-inference".into())
            .spawn(move || -> Counters {
                let mut bad_image_log = RateLimited::new(StdDuration::from_secs(1));
                let mut failure_log = RateLimited::new(StdDuration::from_secs(1));
                let mut target_log = RateLimited::new(StdDuration::from_secs(1));
                loop {
                    let (pending, dropped) = {
                        let (lock, cv) = &*mailbox;
                        let mut mb = lock.lock().unwrap_or_else(|e| e.into_inner());
                        while mb.input.is_none() && !mb.stop {
                            mb = cv.wait(mb).unwrap_or_else(|e| e.into_inner());
                        }
                        if mb.stop {
                            return mb.counters.clone();
                        }
                        (mb.input.take().expect("checked above"), mb.counters.dropped)
                    };
                    let stamp = pending.header().stamp.clone();
                    let (wrist_px, intrinsics) = (pending.wrist_px, pending.intrinsics);
                    // Only the image about to be answered is decoded (its size was checked).
                    let input = match pending.decode(max_pixels) {
                        Ok(i) => i,
                        Err(e) => {
                            let (lock, _) = &*mailbox;
                            let mut mb = lock.lock().unwrap_or_else(|e| e.into_inner());
                            mb.counters.rejected += 1;
                            mb.counters.rejected_images += 1;
                            drop(mb);
                            bad_image_log.warn(|| format!("skipped an image: {e:#}"));
                            continue;
                        }
                    };
                    let result = pipeline.answer(&input, dropped);
                    drop(input);
                    let (lock, _) = &*mailbox;
                    let mut mb = lock.lock().unwrap_or_else(|e| e.into_inner());
                    match result {
                        Ok(mut out) => {
                            // The camera's own intrinsics, when known, place the unanchored
                            // answer's frame instead of the assumed field of view.
                            if let (Some(t), Some(k)) = (out.origin.as_mut(), intrinsics.as_ref()) {
                                let px = wrist_px
                                    .unwrap_or((k.width as f64 / 2.0, k.height as f64 / 2.0));
                                let at = super::pipeline::nominal_wrist_with(k, px, depth);
                                t.transform.translation = Vector3 {
                                    x: at.x,
                                    y: at.y,
                                    z: at.z,
                                };
                            }
                            // An anchored answer (in the image's frame) goes to target_frame when
                            // TF connects them at the image's stamp; otherwise it stays, logged.
                            if !target_frame.is_empty() && out.origin.is_none() {
                                let from = out.trajectories.header.frame_id.clone();
                                let at = super::pipeline::nanos(&out.trajectories.header.stamp);
                                let found = tf_buffer
                                    .lock()
                                    .unwrap_or_else(|e| e.into_inner())
                                    .lookup(&target_frame, &from, at);
                                match found {
                                    Ok(x) => super::planner::express_in(
                                        &target_frame,
                                        &x,
                                        &mut out.trajectories,
                                        &mut out.markers,
                                    ),
                                    Err(e) => target_log.warn(|| {
                                        format!("answer left in {from}, not in target_frame {target_frame}: {e}")
                                    }),
                                }
                            }
                            mb.counters.answered += 1;
                            let latency = out.trajectories.info.latency;
                            mb.last = Some(Ok(latency));
                            let c = mb.counters.clone();
                            drop(mb);
                            // The smaller MarkerArray goes first: published after a large answer,
                            // its datagram met a reader socket still full of the answer's
                            // fragments, was lost, and waited for the next periodic heartbeat
                            // (up to 1 s; Fast DDS saw markers 0.3-0.8 s late at K = 8).
                            // The answer's frame first, so a viewer can place what follows.
                            if let Some(t) = out.origin.take()
                                && let Err(e) = tf_pub.publish(TfMessage { transforms: vec![t] })
                            {
                                tracing::warn!("cannot publish /tf: {e:?}");
                            }
                            if let Err(e) = marker_pub.publish(out.markers) {
                                tracing::warn!("cannot publish markers: {e:?}");
                            }
                            if let Err(e) = traj_pub.publish(out.trajectories.clone()) {
                                tracing::warn!("cannot publish trajectories: {e:?}");
                            }
                            planner.publish(&out.trajectories);
                            let _ = diag_pub.publish(diagnostics(
                                &node_name,
                                &c,
                                OK,
                                "answered",
                                Some(latency),
                                stamp,
                            ));
                            let info = &out.trajectories.info;
                            tracing::info!(
                                "answered '{}' as '{}' (score {:.2}) in {latency:.2} s ({} dropped so far)",
                                printable(&out.trajectories.task, 80),
                                printable(&info.matched_task, 80),
                                info.task_score,
                                c.dropped
                            );
                            if let Some(f) = on_answer.as_mut() {
                                f(&out.trajectories);
                            }
                        }
                        Err(e) => {
                            mb.counters.failed += 1;
                            if e.downcast_ref::<crate::model::sanity::Implausible>()
                                .is_some()
                            {
                                mb.counters.implausible += 1;
                            }
                            mb.last = Some(Err(format!("{e:#}")));
                            let c = mb.counters.clone();
                            drop(mb);
                            failure_log.warn(|| format!("request failed: {e:#}"));
                            let _ = diag_pub.publish(diagnostics(
                                &node_name,
                                &c,
                                ERROR,
                                &format!("{e:#}"),
                                None,
                                stamp,
                            ));
                        }
                    }
                }
            })?
    };

    let mut task: Option<String> = None;
    let mut hints = Hints::default();
    let mut sequence = 0u64;
    let max_age = p.hint_max_age.max(0.0);
    let second = StdDuration::from_secs(1);
    let (mut unreadable_log, mut task_log, mut unknown_log, mut hint_log, mut image_log) = (
        RateLimited::new(second),
        RateLimited::new(second),
        RateLimited::new(second),
        RateLimited::new(second),
        RateLimited::new(second),
    );
    let mut warned_no_task = false;
    let mut tf_log = RateLimited::new(second);
    let mut camera_info: Option<CameraInfo> = None;
    let started = Instant::now();
    // The status names the topics as resolved (namespace and remaps applied).
    let topics = (r.topic(&p.image_topic), r.topic(&p.task_topic));
    let mut last_image: Option<Instant> = None;
    let mut next_status = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        let mut c = Counters::default();
        let mut unreadable = 0u64;
        {
            let mut buffer = tf_buffer.lock().unwrap_or_else(|e| e.into_inner());
            for (sub, topic, fixed) in [
                (&tf_sub, "/tf", false),
                (&tf_static_sub, "/tf_static", true),
            ] {
                drain(sub, topic, &mut unreadable, &mut unreadable_log, |m| {
                    for e in buffer.insert_message(&m, fixed) {
                        tf_log.warn(|| format!("{topic}: ignored a transform: {e}"));
                        c.rejected_hints += 1;
                    }
                });
            }
        }
        drain(
            &clock_sub,
            CLOCK_TOPIC,
            &mut unreadable,
            &mut unreadable_log,
            |m| clock.set(m.clock),
        );
        drain(
            &task_sub,
            &p.task_topic,
            &mut unreadable,
            &mut unreadable_log,
            |m| match check_task(&m.data, p.max_task_chars) {
                // A text no known task matches is refused here, so later images keep the
                // previous task rather than getting a forecast the model cannot mean.
                Ok(t) => match pipeline.match_task(t) {
                    Ok(_) => task = Some(t.to_string()),
                    Err(e) => {
                        unknown_log.warn(|| {
                            format!(
                                "{}: refused a task: {e}; {}",
                                p.task_topic,
                                match &task {
                                    Some(k) => format!("still answering '{}'", printable(k, 80)),
                                    None => "no task yet".into(),
                                }
                            )
                        });
                        c.unknown_tasks += 1;
                    }
                },
                Err(e) => {
                    task_log.warn(|| format!("{}: ignored a task: {e}", p.task_topic));
                    c.rejected_tasks += 1;
                }
            },
        );
        drain(
            &info_sub,
            &p.camera_info_topic,
            &mut unreadable,
            &mut unreadable_log,
            |m| camera_info = Some(m),
        );
        drain(
            &det_sub,
            &p.detections_topic,
            &mut unreadable,
            &mut unreadable_log,
            |d| {
                hints.detections = Some((clock.age_secs(), d));
            },
        );
        drain(
            &wrist_sub,
            &p.wrist_pose_topic,
            &mut unreadable,
            &mut unreadable_log,
            |w| match check_wrist_position(&w.pose.position, p.max_wrist_distance) {
                Ok(()) => hints.wrist = Some((clock.age_secs(), w)),
                Err(e) => {
                    hint_log.warn(|| format!("{}: ignored a wrist pose: {e}", p.wrist_pose_topic));
                    c.rejected_hints += 1;
                }
            },
        );
        // Each image is sized from its header; only the newest acceptable one is kept, undecoded.
        let mut frames: Option<(Frame, u32, u32)> = None;
        let mut superseded = 0u64;
        let mut accept = |f: Frame, size: Result<(u32, u32)>, c: &mut Counters| match size {
            Ok((w, h)) => {
                if frames.replace((f, w, h)).is_some() {
                    superseded += 1;
                }
            }
            Err(e) => {
                image_log.warn(|| format!("skipped an image: {e:#}"));
                c.rejected_images += 1;
            }
        };
        drain(
            &image_sub,
            source.topic(),
            &mut unreadable,
            &mut unreadable_log,
            |m| {
                let size = probe_image(&m, p.max_image_pixels);
                accept(Frame::Raw(m), size, &mut c);
            },
        );
        drain(
            &compressed_sub,
            source.topic(),
            &mut unreadable,
            &mut unreadable_log,
            |m| {
                let size = probe_compressed(&m, p.max_image_pixels);
                accept(Frame::Compressed(m), size, &mut c);
            },
        );
        if frames.is_some() || c.rejected_images > 0 {
            last_image = Some(Instant::now());
        }
        let mut newest: Option<Pending> = None;
        if let Some((frame, w, h)) = frames {
            match &task {
                None => {
                    c.no_task += 1 + superseded;
                    superseded = 0;
                    if !warned_no_task {
                        warned_no_task = true;
                        tracing::warn!(
                            "an image arrived before any task on {}; skipped",
                            p.task_topic
                        );
                    }
                }
                Some(t) => {
                    let header = match &frame {
                        Frame::Raw(m) => &m.header,
                        Frame::Compressed(m) => &m.header,
                    };
                    // An age below zero is a hint from before /clock jumped back: stale too.
                    let fresh = |at: &f64| (0.0..=max_age).contains(&(clock.age_secs() - at));
                    // Detections in another frame than the image's are dropped (and counted once).
                    if let Some((_, d)) = &hints.detections
                        && let Err(e) = check_same_frame("detections", &d.header, header)
                    {
                        hint_log
                            .warn(|| format!("{}: ignored detections: {e}", p.detections_topic));
                        c.rejected_hints += 1;
                        hints.detections = None;
                    }
                    // A wrist pose in another frame is brought into the image's through TF, at
                    // the pose's stamp (tf2's Buffer::transform); one TF cannot place is dropped.
                    let mut wrist_in_image = None;
                    if let Some((at, w)) = &hints.wrist {
                        let x = if check_same_frame("wrist pose", &w.header, header).is_ok() {
                            Ok(nalgebra::Isometry3::identity())
                        } else {
                            tf_buffer.lock().unwrap_or_else(|e| e.into_inner()).lookup(
                                &header.frame_id,
                                &w.header.frame_id,
                                super::pipeline::nanos(&w.header.stamp),
                            )
                        };
                        match x {
                            Ok(x) => {
                                let q = &w.pose.position;
                                let v = x * nalgebra::Point3::new(q.x, q.y, q.z);
                                wrist_in_image = Some((*at, v.coords));
                            }
                            Err(e) => {
                                hint_log.warn(|| {
                                    format!(
                                        "{}: ignored a wrist pose in {} (image in {}): {e}",
                                        p.wrist_pose_topic,
                                        printable(&w.header.frame_id, 80),
                                        printable(&header.frame_id, 80)
                                    )
                                });
                                c.rejected_hints += 1;
                                hints.wrist = None;
                            }
                        }
                    }
                    let wrist_px = match &hints.detections {
                        Some((at, d)) if fresh(at) => {
                            match super::pipeline::wrist_from_detections(
                                d,
                                &p.detection_class,
                                w,
                                h,
                            ) {
                                Ok(px) => px,
                                Err(e) => {
                                    hint_log.warn(|| {
                                        format!(
                                            "{}: {e}; cropping at the image centre",
                                            p.detections_topic
                                        )
                                    });
                                    c.rejected_hints += 1;
                                    None
                                }
                            }
                        }
                        _ => None,
                    };
                    let wrist_position = wrist_in_image.filter(|(at, _)| fresh(at)).map(|(_, v)| v);
                    let intrinsics = camera_info.as_ref().and_then(|ci| {
                        super::pipeline::intrinsics_from(ci, &header.frame_id, w, h)
                    });
                    sequence += 1;
                    newest = Some(Pending {
                        frame,
                        task: t.clone(),
                        wrist_px,
                        wrist_position,
                        intrinsics,
                        received: Instant::now(),
                        sequence,
                    });
                }
            }
        }
        {
            let (lock, cv) = &*mailbox;
            let mut mb = lock.lock().unwrap_or_else(|e| e.into_inner());
            let m = &mut mb.counters;
            m.rejected += unreadable
                + c.rejected_images
                + c.rejected_tasks
                + c.unknown_tasks
                + c.rejected_hints;
            m.rejected_images += c.rejected_images;
            m.rejected_tasks += c.rejected_tasks;
            m.unknown_tasks += c.unknown_tasks;
            m.rejected_hints += c.rejected_hints;
            m.no_task += c.no_task;
            m.dropped += superseded;
            if let Some(n) = newest {
                if mb.input.replace(n).is_some() {
                    mb.counters.dropped += 1;
                }
                cv.notify_one();
            }
            // diagnostic_updater's period: the status once a second, whatever happens.
            let now = Instant::now();
            if now >= next_status {
                // Once a second on schedule; after a stall, no burst of statuses to catch up.
                next_status += StdDuration::from_secs(1);
                if next_status <= now {
                    next_status = now + StdDuration::from_secs(1);
                }
                let (level, message) = status(
                    last_image,
                    started,
                    task.is_some(),
                    mb.last.as_ref(),
                    &topics,
                );
                let latency = match mb.last {
                    Some(Ok(l)) => Some(l),
                    _ => None,
                };
                let d = diagnostics(
                    &node_name,
                    &mb.counters,
                    level,
                    &message,
                    latency,
                    super::pipeline::time(now_ns()),
                );
                drop(mb);
                let _ = diag_pub.publish(d);
            }
        }
        std::thread::sleep(StdDuration::from_millis(5));
    }
    {
        let (lock, cv) = &*mailbox;
        lock.lock().unwrap_or_else(|e| e.into_inner()).stop = true;
        cv.notify_all();
    }
    // An answer still being computed is not waited for beyond a moment: a stopped node must
    // leave the graph at once (rclcpp's shutdown does not wait for callbacks either). The
    // thread's publishers hold the participant only weakly, so dropping the node and the
    // context below disposes the participant even while it runs; its answer is then lost.
    let deadline = Instant::now() + StdDuration::from_millis(300);
    while !worker.is_finished() && Instant::now() < deadline {
        std::thread::sleep(StdDuration::from_millis(5));
    }
    let counters = if worker.is_finished() {
        worker
            .join()
            .map_err(|_| anyhow!("the inference thread panicked"))?
    } else {
        tracing::info!("stopping during an answer; it is not published");
        let (lock, _) = &*mailbox;
        lock.lock()
            .unwrap_or_else(|e| e.into_inner())
            .counters
            .clone()
    };
    drop((
        image_sub,
        compressed_sub,
        task_sub,
        det_sub,
        wrist_sub,
        clock_sub,
    ));
    drop(rosout);
    // Dropping the node stops its Spinner, which holds the context too.
    drop(node);
    let _ = spin.join();
    // The last strong reference to the participant: rustdds sends its SPDP dispose and the
    // disposals of its endpoints, so peers drop it now rather than when its lease expires.
    drop(ctx);
    Ok(counters)
}

/// Nanoseconds since the epoch, now (the periodic status's stamp, as diagnostic_updater's).
fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// The periodic status's level and message: STALE without an image for [`STALE_AFTER`] (OK
/// before that while starting up), ERROR when the last request failed, WARN while images arrive
/// before any task, else OK.
fn status(
    last_image: Option<Instant>,
    started: Instant,
    has_task: bool,
    last: Option<&std::result::Result<f32, String>>,
    (image_topic, task_topic): &(String, String),
) -> (u8, String) {
    let quiet = last_image.unwrap_or(started).elapsed();
    if quiet >= STALE_AFTER {
        let what = match last_image {
            Some(_) => format!("no image for {:.0} s", quiet.as_secs_f64()),
            None => "no image yet".to_string(),
        };
        return (STALE, format!("{what} on {}", image_topic));
    }
    if last_image.is_none() {
        // diagnostic_updater's first status is OK "Node starting up".
        return (OK, format!("starting up: no image yet on {}", image_topic));
    }
    match (last, has_task) {
        (Some(Err(e)), _) => (ERROR, format!("the last request failed: {e}")),
        (_, false) => (WARN, format!("images arrive but no task on {}", task_topic)),
        (Some(Ok(_)), true) => (OK, "answering".to_string()),
        (None, true) => (OK, "waiting for the first answer".to_string()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_periodic_status_follows_diagnostic_updaters_levels() {
        let p = ("/camera/image_raw".to_string(), "/sight/task".to_string());
        let now = Instant::now();
        let long_ago = now.checked_sub(STALE_AFTER * 2).unwrap_or(now);
        let failed: std::result::Result<f32, String> = Err("no mesh".into());
        let ok: std::result::Result<f32, String> = Ok(0.5);
        // Starting up: OK until STALE_AFTER without an image, then STALE.
        assert_eq!(status(None, now, false, None, &p).0, OK);
        let (level, msg) = status(None, long_ago, false, None, &p);
        assert_eq!(
            (level, msg.as_str()),
            (STALE, "no image yet on /camera/image_raw")
        );
        let (level, msg) = status(Some(long_ago), long_ago, true, Some(&ok), &p);
        assert_eq!(level, STALE);
        assert!(msg.starts_with("no image for "), "{msg}");
        // Images arriving: WARN without a task, ERROR after a failure, else OK.
        assert_eq!(status(Some(now), long_ago, false, None, &p).0, WARN);
        let (level, msg) = status(Some(now), long_ago, true, Some(&failed), &p);
        assert_eq!(
            (level, msg.as_str()),
            (ERROR, "the last request failed: no mesh")
        );
        assert_eq!(
            status(Some(now), long_ago, true, Some(&ok), &p),
            (OK, "answering".into())
        );
    }
}
