//! The documented trajectory JSON that `sight sample` writes.
//!
//! ```text
//! { "format": "sight-trajectories", "version": 1, "task", "matched_task", "task_score", "fps", "frames",
//!   "frame": "<which frame every pose is in>", "units": "...",
//!   "sampler": {...},
//!   "samples": [ { "hands": [ { "side", "betas": [10],
//!                               "frames": [ { "wrist": {"position": [x,y,z], "orientation": [x,y,z,w]},
//!                                             "joint_rotations": [15 x [x,y,z,w]],   // local, MANO order 1..15
//!                                             "joints": [21 x [x,y,z]] } ] } ],      // OpenPose order
//!                  "object": { "parts": [ [ {"position", "orientation"} per frame ] ] } } ] }
//! ```

use crate::hand::HandModel;
use crate::motion::rotation::quat_xyzw;
use crate::motion::{BETAS, Motion, Side};
use anyhow::Result;
use nalgebra::{Isometry3, UnitQuaternion};
use serde::Serialize;

/// A pose: position (metres) and orientation quaternion (x, y, z, w).
#[derive(Serialize, Clone, Debug)]
pub struct PoseJson {
    /// Position, metres.
    pub position: [f64; 3],
    /// Orientation, quaternion x, y, z, w.
    pub orientation: [f64; 4],
}

impl From<&Isometry3<f64>> for PoseJson {
    fn from(p: &Isometry3<f64>) -> Self {
        PoseJson {
            position: p.translation.vector.into(),
            orientation: quat_xyzw(&p.rotation),
        }
    }
}

/// One frame of one hand.
#[derive(Serialize, Clone, Debug)]
pub struct HandFrameJson {
    /// Wrist pose: global wrist rotation and wrist joint position.
    pub wrist: PoseJson,
    /// Local rotations of MANO joints 1..15.
    pub joint_rotations: Vec<[f64; 4]>,
    /// The 21 joints in OpenPose order, metres.
    pub joints: Vec<[f64; 3]>,
}

/// One hand over the sequence.
#[derive(Serialize, Clone, Debug)]
pub struct HandJson {
    /// Left or right.
    pub side: Side,
    /// Shape coefficients.
    pub betas: [f64; BETAS],
    /// Per frame.
    pub frames: Vec<HandFrameJson>,
}

/// The object over the sequence.
#[derive(Serialize, Clone, Debug)]
pub struct ObjectJson {
    /// `parts[p][f]`: pose of part p (0 base, 1 moving part) at frame f.
    pub parts: Vec<Vec<PoseJson>>,
}

/// One sample.
#[derive(Serialize, Clone, Debug)]
pub struct SampleJson {
    /// The hands.
    pub hands: Vec<HandJson>,
    /// The object.
    pub object: Option<ObjectJson>,
}

/// The whole file.
#[derive(Serialize, Clone, Debug)]
pub struct TrajectoriesJson {
    /// "sight-trajectories".
    pub format: &'static str,
    /// 1.
    pub version: u32,
    /// Task text.
    pub task: String,
    /// The known (training) task the text matched, which the model was asked for (set by callers
    /// that match the text: `sight sample` does).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub matched_task: Option<String>,
    /// The match score in [0, 1] (see `encode::task_match`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub task_score: Option<f64>,
    /// Frames per second.
    pub fps: f64,
    /// Frames per sample.
    pub frames: usize,
    /// Which frame every pose is in.
    pub frame: String,
    /// Units.
    pub units: &'static str,
    /// How the samples were drawn.
    pub sampler: serde_json::Value,
    /// The samples.
    pub samples: Vec<SampleJson>,
}

/// Posed 21 joints of every hand of `m`, per frame: `[hand][frame][joint]`.
pub fn hand_joints(
    m: &Motion,
    right: &HandModel,
    left: &HandModel,
) -> Result<Vec<Vec<Vec<[f64; 3]>>>> {
    let mut out = Vec::new();
    for h in &m.hands {
        let model = if h.side == Side::Right { right } else { left };
        out.push(model.forward_track_joints(h)?);
    }
    Ok(out)
}

/// Converts motions into the JSON structure.
pub fn to_json(
    motions: &[Motion],
    task: &str,
    frame: &str,
    sampler: serde_json::Value,
    right: &HandModel,
    left: &HandModel,
) -> Result<TrajectoriesJson> {
    let mut samples = Vec::new();
    for m in motions {
        let joints = hand_joints(m, right, left)?;
        let hands = m
            .hands
            .iter()
            .zip(joints)
            .map(|(h, js)| HandJson {
                side: h.side,
                betas: h.betas,
                frames: (0..h.wrist.len())
                    .map(|f| HandFrameJson {
                        wrist: PoseJson::from(&h.wrist_pose(f)),
                        joint_rotations: h.rotations[f][1..]
                            .iter()
                            .map(|r| quat_xyzw(&UnitQuaternion::from_rotation_matrix(r)))
                            .collect(),
                        joints: js[f].clone(),
                    })
                    .collect(),
            })
            .collect();
        let object = m.object.as_ref().map(|o| ObjectJson {
            parts: o
                .parts
                .iter()
                .map(|p| p.iter().map(PoseJson::from).collect())
                .collect(),
        });
        samples.push(SampleJson { hands, object });
    }
    Ok(TrajectoriesJson {
        format: "sight-trajectories",
        version: 1,
        task: task.to_string(),
        matched_task: None,
        task_score: None,
        fps: motions.first().map_or(30.0, |m| m.fps),
        frames: motions.first().map_or(0, |m| m.frames()),
        frame: frame.to_string(),
        units: "metres, radians; quaternions x, y, z, w",
        sampler,
        samples,
    })
}
