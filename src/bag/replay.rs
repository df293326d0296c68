//! `sight replay`: the node's pipeline over a bag's images, written into an output MCAP bag
//! beside a copy of the input messages.

use super::qos::RecordedQos;
use super::{Bag, BagMessage, BagWriter, decode};
use crate::ros::node::answer_qos;
use crate::ros::pipeline::{Input, Output, Pipeline, wrist_from_detections};
use crate::ros::types::*;
use anyhow::{Result, bail};
use std::path::Path;
use std::time::Instant;

/// Which topics of the input bag to use.
#[derive(Clone, Debug, Default)]
pub struct ReplayTopics {
    /// Images (sensor_msgs/Image or CompressedImage); None: the first such topic.
    pub image: Option<String>,
    /// Task text (std_msgs/String); None: the first such topic.
    pub task: Option<String>,
    /// Hand detections; None: the first Detection2DArray topic, if any.
    pub detections: Option<String>,
    /// Wrist pose; None: the first PoseStamped topic, if any.
    pub wrist: Option<String>,
}

/// What a replay did.
#[derive(Default)]
pub struct ReplaySummary {
    /// Images in the bag on the image topic.
    pub images: usize,
    /// Images answered.
    pub answered: usize,
    /// Images skipped: not every N-th, before any task, or unreadable.
    pub skipped: usize,
    /// Images the pipeline failed on, with the reasons.
    pub failures: Vec<String>,
    /// Pipeline seconds per answered image.
    pub latencies: Vec<f64>,
    /// The first answer (for previews).
    pub first: Option<Output>,
    /// The request of the first answer (its image and wrist pixel, for previews).
    pub first_input: Option<Input>,
}

fn pick(
    bag: &Bag,
    given: &Option<String>,
    types: &[&str],
    required: bool,
    what: &str,
) -> Result<Option<String>> {
    if let Some(t) = given {
        let Some(info) = bag.topics.iter().find(|x| &x.name == t) else {
            bail!("the bag has no topic {t} (it has: {})", names(bag))
        };
        if !types.contains(&info.ty.as_str()) {
            bail!("topic {t} carries {}, not {}", info.ty, types.join(" or "));
        }
        return Ok(Some(t.clone()));
    }
    let found = bag
        .topics
        .iter()
        .find(|x| types.contains(&x.ty.as_str()))
        .map(|x| x.name.clone());
    if found.is_none() && required {
        bail!(
            "the bag has no {what} topic ({}); it has: {}",
            types.join(" or "),
            names(bag)
        );
    }
    Ok(found)
}

fn names(bag: &Bag) -> String {
    bag.topics
        .iter()
        .map(|t| format!("{} [{}]", t.name, t.ty))
        .collect::<Vec<_>>()
        .join(", ")
}

const IMAGE: &str = "sensor_msgs/msg/Image";
const COMPRESSED: &str = "sensor_msgs/msg/CompressedImage";

fn image_of(m: &BagMessage) -> Result<(Header, image::RgbImage)> {
    let what = format!("{} message at {} ns", m.topic, m.log_time);
    if m.ty == COMPRESSED {
        let c: CompressedImage = decode(&m.data, &what)?;
        Ok((
            c.header.clone(),
            crate::ros::image::from_compressed(&c).map_err(|e| anyhow::anyhow!("{what}: {e}"))?,
        ))
    } else {
        let i: Image = decode(&m.data, &what)?;
        Ok((
            i.header.clone(),
            crate::ros::image::from_image(&i).map_err(|e| anyhow::anyhow!("{what}: {e}"))?,
        ))
    }
}

/// The request of a recording's first image and task (what `sight bench` and `cargo bench` time).
pub fn first_request(bag: &Path) -> Result<Input> {
    let rec = super::read(bag)?;
    let img_msg = rec
        .messages
        .iter()
        .find(|m| m.ty == IMAGE)
        .ok_or_else(|| anyhow::anyhow!("{} has no {IMAGE}", bag.display()))?;
    let task_msg = rec
        .messages
        .iter()
        .find(|m| m.ty == "std_msgs/msg/String")
        .ok_or_else(|| anyhow::anyhow!("{} has no task", bag.display()))?;
    let (header, image) = image_of(img_msg)?;
    let task: StringMsg = decode(&task_msg.data, "task")?;
    Ok(Input {
        image,
        header,
        task: task.data,
        wrist_px: None,
        wrist_position: None,
        received: Instant::now(),
        sequence: 0,
    })
}

/// Replays `bag` through `pipeline`, answering every `every`-th image, into the MCAP bag `out`
/// (answers on `trajectories_topic` and `markers_topic`, and the frame of unanchored ones on
/// `/tf`, stamped with their image's log time; with the `use_sim_time` parameter, `/clock` at
/// every input message's log time).
pub fn replay(
    bag: &Bag,
    pipeline: &Pipeline,
    topics: &ReplayTopics,
    every: usize,
    out: &Path,
    trajectories_topic: &str,
    markers_topic: &str,
) -> Result<ReplaySummary> {
    let image_topic =
        pick(bag, &topics.image, &[IMAGE, COMPRESSED], true, "image")?.unwrap_or_default();
    let task_topic =
        pick(bag, &topics.task, &["std_msgs/msg/String"], true, "task")?.unwrap_or_default();
    let det_topic = pick(
        bag,
        &topics.detections,
        &["vision_msgs/msg/Detection2DArray"],
        false,
        "detections",
    )?;
    let wrist_topic = pick(
        bag,
        &topics.wrist,
        &["geometry_msgs/msg/PoseStamped"],
        false,
        "wrist pose",
    )?;
    let every = every.max(1);
    let mut w = BagWriter::create(out)?;
    let mut s = ReplaySummary {
        images: bag
            .messages
            .iter()
            .filter(|m| m.topic == image_topic)
            .count(),
        ..Default::default()
    };
    let pb = crate::util::progress(s.images as u64, "replay");
    let (mut task, mut det, mut wrist): (
        Option<String>,
        Option<Detection2DArray>,
        Option<PoseStamped>,
    ) = (None, None, None);
    let mut seen = 0usize;
    // With use_sim_time the output carries /clock from the bag's times, one per input message
    // time (unless the input has its own /clock, copied below), so `ros2 bag play` of the
    // output drives nodes with use_sim_time as the recording did.
    let clock = pipeline.params().use_sim_time
        && !bag
            .topics
            .iter()
            .any(|t| t.name == crate::ros::clock::CLOCK_TOPIC);
    // The offered QoS of every topic written: the input's as recorded (the copies keep it), and
    // the node's own for what it answers, so `ros2 bag play` offers each as the node did (the
    // answers latched, /tf as tf2_ros's broadcaster, /clock as rosbag2's player).
    let mut offers = bag.qos.clone();
    let ours = [
        (trajectories_topic, answer_qos()),
        (markers_topic, answer_qos()),
        ("/tf", crate::ros::tf::tf_broadcaster_qos()),
    ];
    for (topic, q) in ours {
        offers
            .entry(topic.to_string())
            .or_default()
            .push(RecordedQos::from_profile(&q));
    }
    if clock {
        offers
            .entry(crate::ros::clock::CLOCK_TOPIC.to_string())
            .or_default()
            .push(RecordedQos::from_profile(&crate::ros::clock::clock_qos()));
    }
    for (topic, profiles) in offers {
        w.set_qos(&topic, profiles)?;
    }
    let mut last_clock = None;
    for m in &bag.messages {
        if clock && last_clock != Some(m.log_time) {
            last_clock = Some(m.log_time);
            let t = ClockMsg {
                clock: Time {
                    sec: (m.log_time / 1_000_000_000).min(i32::MAX as u64) as i32,
                    nanosec: (m.log_time % 1_000_000_000) as u32,
                },
            };
            w.write(crate::ros::clock::CLOCK_TOPIC, m.log_time, &t)?;
        }
        if crate::ros::defs::definition(&m.ty).is_some() {
            w.write_raw(&m.topic, &m.ty, m.log_time, &m.data)?;
        }
        let what = format!("{} message at {} ns", m.topic, m.log_time);
        if m.topic == task_topic {
            match decode::<StringMsg>(&m.data, &what) {
                // As the node: a text no known task matches leaves the previous task in force.
                Ok(t) if !t.data.trim().is_empty() => match pipeline.match_task(t.data.trim()) {
                    Ok(_) => task = Some(t.data.trim().to_string()),
                    Err(e) => tracing::warn!("{what}: refused a task: {e}"),
                },
                Ok(_) => tracing::warn!("{what}: empty task ignored"),
                Err(e) => tracing::warn!("{e:#}"),
            }
        } else if Some(&m.topic) == det_topic.as_ref() {
            det = decode(&m.data, &what)
                .map_err(|e| tracing::warn!("{e:#}"))
                .ok();
        } else if Some(&m.topic) == wrist_topic.as_ref() {
            wrist = decode(&m.data, &what)
                .map_err(|e| tracing::warn!("{e:#}"))
                .ok();
        } else if m.topic == image_topic {
            seen += 1;
            pb.inc(1);
            if !(seen - 1).is_multiple_of(every) {
                s.skipped += 1;
                continue;
            }
            let Some(t) = &task else {
                s.skipped += 1;
                tracing::warn!("{what}: no task yet; skipped");
                continue;
            };
            let (header, image) = match image_of(m) {
                Ok(x) => x,
                Err(e) => {
                    s.skipped += 1;
                    tracing::warn!("{e:#}");
                    continue;
                }
            };
            // As the node: the best detection of the configured class, else the image centre.
            let wrist_px = match det.as_ref().map(|d| {
                wrist_from_detections(
                    d,
                    &pipeline.params().detection_class,
                    image.width(),
                    image.height(),
                )
            }) {
                Some(Ok(px)) => px,
                Some(Err(e)) => {
                    tracing::warn!("{what}: {e}; cropping at the image centre");
                    None
                }
                None => None,
            };
            let wrist_position = wrist.as_ref().map(|p| {
                nalgebra::Vector3::new(p.pose.position.x, p.pose.position.y, p.pose.position.z)
            });
            let input = Input {
                image,
                header,
                task: t.clone(),
                wrist_px,
                wrist_position,
                received: Instant::now(),
                sequence: seen as u64,
            };
            match pipeline.answer(&input, 0) {
                Ok(o) => {
                    s.latencies.push(o.trajectories.info.latency as f64);
                    let at = m.log_time;
                    w.write(trajectories_topic, at, &o.trajectories)?;
                    w.write(markers_topic, at, &o.markers)?;
                    // As the node: an unanchored answer's frame goes on /tf, so a viewer of the
                    // bag can place it.
                    if let Some(t) = &o.origin {
                        let tf = crate::ros::types::TfMessage {
                            transforms: vec![t.clone()],
                        };
                        w.write("/tf", at, &tf)?;
                    }
                    s.answered += 1;
                    if s.first.is_none() {
                        s.first = Some(o);
                        s.first_input = Some(input);
                    }
                }
                Err(e) => {
                    tracing::warn!("{what}: {e:#}");
                    s.failures.push(format!("{what}: {e:#}"));
                }
            }
        }
    }
    pb.finish_and_clear();
    w.finish()?;
    Ok(s)
}
