//! `sight bag record-synth`: a recording made from a synthetic dataset, as a camera stack would
//! publish it: per sequence a task string, the hand detection around the wrist, the wrist's 3D
//! pose and the camera image, one sequence a second.

use super::BagWriter;
use crate::data::format::{Dataset, Split};
use crate::motion::Side;
use crate::ros::pipeline::time;
use crate::ros::types::*;
use anyhow::{Result, bail};
use std::path::Path;

/// Topics of the recording.
pub const IMAGE_TOPIC: &str = "/camera/image_raw";
/// Task topic.
pub const TASK_TOPIC: &str = "/sight/task";
/// Detections topic.
pub const DETECTIONS_TOPIC: &str = "/hand_detections";
/// Wrist pose topic.
pub const WRIST_TOPIC: &str = "/hand/wrist_pose";
/// Camera frame id.
pub const CAMERA_FRAME: &str = "camera_color_optical_frame";

/// Writes `count` test-split sequences of `ds` (one per task first, then round robin) to `out`;
/// returns the tasks in recording order.
pub fn record_synth(ds: &Dataset, count: usize, out: &Path) -> Result<Vec<String>> {
    let per_task = crate::eval::pick_per_task(ds, Split::Test, count);
    let lists: Vec<_> = per_task.values().collect();
    let mut chosen = Vec::new();
    for round in 0.. {
        let before = chosen.len();
        for l in &lists {
            if let Some(s) = l.get(round)
                && chosen.len() < count
            {
                chosen.push(*s);
            }
        }
        if chosen.len() == before || chosen.len() >= count {
            break;
        }
    }
    if chosen.is_empty() {
        bail!("the dataset has no test-split sequences to record");
    }
    let mut w = BagWriter::create(out)?;
    let t0: u64 = 1_700_000_000_000_000_000;
    let mut tasks = Vec::new();
    for (i, s) in chosen.iter().enumerate() {
        let at = t0 + i as u64 * 1_000_000_000;
        let header = Header {
            stamp: time(at),
            frame_id: CAMERA_FRAME.into(),
        };
        w.write(
            TASK_TOPIC,
            at,
            &StringMsg {
                data: s.task.clone(),
            },
        )?;
        if let Some(px) = s
            .wrist_px
            .iter()
            .find(|p| p.side == Side::Right)
            .or(s.wrist_px.first())
        {
            let det = Detection2D {
                header: header.clone(),
                results: vec![ObjectHypothesisWithPose {
                    hypothesis: ObjectHypothesis {
                        class_id: "right_hand".into(),
                        score: 1.0,
                    },
                    ..Default::default()
                }],
                bbox: BoundingBox2D {
                    center: Pose2D {
                        position: Point2D { x: px.u, y: px.v },
                        theta: 0.0,
                    },
                    size_x: 48.0,
                    size_y: 48.0,
                },
                id: String::new(),
            };
            w.write(
                DETECTIONS_TOPIC,
                at + 1_000,
                &Detection2DArray {
                    header: header.clone(),
                    detections: vec![det],
                },
            )?;
        }
        let motion = ds.load_motion(s)?;
        if let Some(h) = motion.hand(Side::Right).or(motion.hands.first()) {
            w.write(
                WRIST_TOPIC,
                at + 2_000,
                &PoseStamped {
                    header: header.clone(),
                    pose: Pose::from(&h.wrist_pose(0)),
                },
            )?;
        }
        let img = ds.load_image(s)?;
        w.write(
            IMAGE_TOPIC,
            at + 3_000,
            &crate::ros::image::to_image(&img, header),
        )?;
        tasks.push(s.task.clone());
    }
    w.finish()?;
    Ok(tasks)
}
