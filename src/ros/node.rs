//! `sight node`: the ROS 2 node (ros2-client over rustdds).
//!
//! Subscribes to camera images (raw and compressed, sensor-data QoS), the task text, and
//! optionally hand detections and the wrist pose; publishes trajectories, markers and
//! diagnostics (reliable). A reader thread takes messages off DDS and keeps only the newest image
//! in a one-slot mailbox; an inference thread answers it, so a slow model never builds a queue:
//! an image replaced before inference took it is counted as dropped.

use super::image::{from_compressed, from_image};
use super::params::Resolved;
use super::pipeline::{Input, Pipeline};
use super::types::*;
use anyhow::{Result, anyhow};
use ros2_client::qos::{Durability, History, WhenFull};
use ros2_client::{
    Context, ContextOptions, MessageTypeName, Name, Node, NodeName, NodeOptions, Publisher,
    QosProfile, Subscription,
};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration as StdDuration, Instant};

/// Counters the node reports in its diagnostics.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Counters {
    /// Images answered.
    pub answered: u64,
    /// Images superseded before inference took them.
    pub dropped: u64,
    /// Images that arrived before any task.
    pub no_task: u64,
    /// Messages that could not be used (bad encoding, size, empty task, detections off the image).
    pub rejected: u64,
    /// Requests the pipeline failed on.
    pub failed: u64,
}

#[derive(Default)]
struct Mailbox {
    input: Option<Input>,
    counters: Counters,
    stop: bool,
}

/// Creates a DDS context for `domain`, on 127.0.0.1 only when `loopback`.
pub fn context(domain: u16, loopback: bool) -> Result<Context> {
    if loopback {
        let dp = rustdds::DomainParticipantBuilder::new(domain)
            .with_only_networks([std::net::IpAddr::from([127, 0, 0, 1])])
            .build()
            .map_err(|e| anyhow!("cannot join DDS domain {domain} on loopback: {e:?}"))?;
        Context::from_domain_participant(dp)
            .map_err(|e| anyhow!("cannot create ROS 2 context: {e:?}"))
    } else {
        Context::with_options(ContextOptions::new().domain_id(domain))
            .map_err(|e| anyhow!("cannot join DDS domain {domain}: {e:?}"))
    }
}

/// Sensor-data QoS (rclcpp's SensorDataQoS: best effort, volatile, keep last 5), for camera
/// images; the mailbox, not DDS, decides which image is answered, so drops are counted.
pub fn sensor_qos() -> QosProfile {
    QosProfile::subscription_default()
        .reliability_best_effort()
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 5 })
}

/// Reliable QoS (keep last 10), for tasks, hints and outputs.
pub fn reliable_qos() -> QosProfile {
    QosProfile::publisher_default()
        .reliability_reliable(WhenFull::DEFAULT)
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 10 })
}

fn type_name<T: RosMessage>() -> MessageTypeName {
    let mut it = T::NAME.split('/');
    let pkg = it.next().unwrap_or("");
    MessageTypeName::new(pkg, it.last().unwrap_or(""))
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

/// Takes every waiting message of `sub`; malformed ones are logged and counted.
fn drain<T: RosMessage + serde::de::DeserializeOwned + 'static>(
    sub: &Option<Subscription<T>>,
    topic: &str,
    rejected: &mut u64,
) -> Vec<T> {
    let mut out = Vec::new();
    let Some(sub) = sub else { return out };
    loop {
        match sub.take() {
            Ok(Some((m, _))) => out.push(m),
            Ok(None) => break,
            Err(e) => {
                tracing::warn!("{topic}: dropped an unreadable message: {e:?}");
                *rejected += 1;
            }
        }
    }
    out
}

fn diagnostics(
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
        kv("failed_requests", c.failed.to_string()),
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
            name: "sight_node: pipeline".into(),
            message: message.into(),
            hardware_id: "sight".into(),
            values,
        }],
    }
}

/// The hints that place and anchor a crop, with when they arrived.
#[derive(Default)]
struct Hints {
    detections: Option<(Instant, Detection2DArray)>,
    wrist: Option<(Instant, PoseStamped)>,
}

/// Runs the node until `stop` is set. `on_answer` sees every published answer (the demo's live
/// mode and tests use it).
pub fn run(
    r: &Resolved,
    stop: Arc<AtomicBool>,
    mut on_answer: Option<Box<dyn FnMut(&HoiTrajectories) + Send>>,
) -> Result<Counters> {
    let p = r.params.clone();
    let pipeline = Pipeline::load(&p)?;
    let ctx = context(p.domain_id, p.loopback_only)?;
    let mut node = ctx
        .new_node(
            NodeName::new("/", super::params::NODE_NAME).map_err(|e| anyhow!("{e:?}"))?,
            NodeOptions::new().enable_rosout(false),
        )
        .map_err(|e| anyhow!("cannot create node: {e:?}"))?;
    let opt = |t: &str| (!t.is_empty()).then(|| r.topic(t));
    let image_sub = Some(subscribe::<Image>(
        &mut node,
        &r.topic(&p.image_topic),
        sensor_qos(),
    )?);
    let compressed_sub = opt(&p.compressed_image_topic)
        .map(|t| subscribe::<CompressedImage>(&mut node, &t, sensor_qos()))
        .transpose()?;
    let task_sub = Some(subscribe::<StringMsg>(
        &mut node,
        &r.topic(&p.task_topic),
        reliable_qos(),
    )?);
    let det_sub = opt(&p.detections_topic)
        .map(|t| subscribe::<Detection2DArray>(&mut node, &t, reliable_qos()))
        .transpose()?;
    let wrist_sub = opt(&p.wrist_pose_topic)
        .map(|t| subscribe::<PoseStamped>(&mut node, &t, reliable_qos()))
        .transpose()?;
    let traj_pub =
        advertise::<HoiTrajectories>(&mut node, &r.topic(&p.trajectories_topic), reliable_qos())?;
    let marker_pub =
        advertise::<MarkerArray>(&mut node, &r.topic(&p.markers_topic), reliable_qos())?;
    let diag_pub =
        advertise::<DiagnosticArray>(&mut node, &r.topic(&p.diagnostics_topic), reliable_qos())?;
    tracing::info!(
        "sight_node on domain {}{}: images on {}, task on {}, answers on {}",
        p.domain_id,
        if p.loopback_only { " (loopback)" } else { "" },
        r.topic(&p.image_topic),
        r.topic(&p.task_topic),
        r.topic(&p.trajectories_topic)
    );

    let mailbox = Arc::new((Mutex::new(Mailbox::default()), Condvar::new()));
    let worker = {
        let mailbox = mailbox.clone();
        std::thread::Builder::new()
            .name("sight-inference".into())
            .spawn(move || -> Counters {
                loop {
                    let (input, dropped) = {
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
                    let stamp = input.header.stamp.clone();
                    let result = pipeline.answer(&input, dropped);
                    let (lock, _) = &*mailbox;
                    let mut mb = lock.lock().unwrap_or_else(|e| e.into_inner());
                    match result {
                        Ok(out) => {
                            mb.counters.answered += 1;
                            let c = mb.counters.clone();
                            drop(mb);
                            let latency = out.trajectories.info.latency;
                            // The small MarkerArray goes first: published after a large answer,
                            // its datagram met a reader socket still full of the answer's
                            // fragments, was lost, and waited for the next periodic heartbeat
                            // (up to 1 s; Fast DDS saw markers 0.3-0.8 s late at K = 8).
                            if let Err(e) = marker_pub.publish(out.markers) {
                                tracing::warn!("cannot publish markers: {e:?}");
                            }
                            if let Err(e) = traj_pub.publish(out.trajectories.clone()) {
                                tracing::warn!("cannot publish trajectories: {e:?}");
                            }
                            let _ = diag_pub.publish(diagnostics(
                                &c,
                                0,
                                "answered",
                                Some(latency),
                                stamp,
                            ));
                            tracing::info!(
                                "answered '{}' in {latency:.2} s ({} dropped so far)",
                                out.trajectories.task,
                                c.dropped
                            );
                            if let Some(f) = on_answer.as_mut() {
                                f(&out.trajectories);
                            }
                        }
                        Err(e) => {
                            mb.counters.failed += 1;
                            let c = mb.counters.clone();
                            drop(mb);
                            tracing::warn!("request failed: {e:#}");
                            let _ = diag_pub.publish(diagnostics(
                                &c,
                                2,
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
    let max_age = StdDuration::from_secs_f64(p.hint_max_age.max(0.0));
    while !stop.load(Ordering::Relaxed) {
        let mut rejected = 0u64;
        for m in drain(&task_sub, &p.task_topic, &mut rejected) {
            match m.data.trim() {
                "" => {
                    tracing::warn!("{}: ignored an empty task", p.task_topic);
                    rejected += 1;
                }
                t => task = Some(t.to_string()),
            }
        }
        for d in drain(&det_sub, &p.detections_topic, &mut rejected) {
            hints.detections = Some((Instant::now(), d));
        }
        for w in drain(&wrist_sub, &p.wrist_pose_topic, &mut rejected) {
            let q = &w.pose.position;
            if q.x.is_finite() && q.y.is_finite() && q.z.is_finite() {
                hints.wrist = Some((Instant::now(), w));
            } else {
                tracing::warn!("{}: ignored a non-finite wrist pose", p.wrist_pose_topic);
                rejected += 1;
            }
        }
        let mut images: Vec<(Header, Result<image::RgbImage>)> =
            drain(&image_sub, &p.image_topic, &mut rejected)
                .into_iter()
                .map(|m| (m.header.clone(), from_image(&m)))
                .collect();
        images.extend(
            drain(&compressed_sub, &p.compressed_image_topic, &mut rejected)
                .into_iter()
                .map(|m| (m.header.clone(), from_compressed(&m))),
        );
        let mut no_task = 0u64;
        let mut newest: Option<Input> = None;
        let mut superseded = 0u64;
        for (header, img) in images {
            let img = match img {
                Ok(i) => i,
                Err(e) => {
                    tracing::warn!("skipped an image: {e:#}");
                    rejected += 1;
                    continue;
                }
            };
            let Some(t) = &task else {
                no_task += 1;
                if no_task == 1 {
                    tracing::warn!(
                        "an image arrived before any task on {}; skipped",
                        p.task_topic
                    );
                }
                continue;
            };
            let fresh = |at: &Instant| at.elapsed() <= max_age;
            let wrist_px = match &hints.detections {
                Some((at, d)) if fresh(at) => match super::pipeline::wrist_from_detections(
                    d,
                    &p.detection_class,
                    img.width(),
                    img.height(),
                ) {
                    Ok(px) => px,
                    Err(e) => {
                        tracing::warn!("{}: {e}; cropping at the image centre", p.detections_topic);
                        rejected += 1;
                        None
                    }
                },
                _ => None,
            };
            let wrist_position = hints
                .wrist
                .as_ref()
                .filter(|(at, _)| fresh(at))
                .map(|(_, w)| {
                    nalgebra::Vector3::new(w.pose.position.x, w.pose.position.y, w.pose.position.z)
                });
            if newest.is_some() {
                superseded += 1;
            }
            sequence += 1;
            newest = Some(Input {
                image: img,
                header,
                task: t.clone(),
                wrist_px,
                wrist_position,
                received: Instant::now(),
                sequence,
            });
        }
        {
            let (lock, cv) = &*mailbox;
            let mut mb = lock.lock().unwrap_or_else(|e| e.into_inner());
            mb.counters.rejected += rejected;
            mb.counters.no_task += no_task;
            mb.counters.dropped += superseded;
            if let Some(n) = newest {
                if mb.input.replace(n).is_some() {
                    mb.counters.dropped += 1;
                }
                cv.notify_one();
            }
        }
        std::thread::sleep(StdDuration::from_millis(5));
    }
    {
        let (lock, cv) = &*mailbox;
        lock.lock().unwrap_or_else(|e| e.into_inner()).stop = true;
        cv.notify_all();
    }
    let counters = worker
        .join()
        .map_err(|_| anyhow!("the inference thread panicked"))?;
    drop(node);
    Ok(counters)
}
