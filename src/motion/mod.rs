//! The motion representation of the paper's Sec. 3.1: hand(s) and object over F frames.
//!
//! A [`Motion`] holds, per frame, for each hand the 16 MANO joint rotations (local, MANO order) and the
//! wrist joint position, and for the object the pose of each part (base part, then the moving part of
//! an articulated object). All poses are in one frame, the motion's *world* frame: the camera frame in
//! the datasets, or the normalised wrist frame after [`normalize::normalize`] (see there).
//! Units: metres and radians (REP-103).
//!
//! [`pack`] turns a motion into the model tensor `x` of shape `(F, J, 9)`: per joint slot a 6D rotation
//! (`x[..., 0..6]`) and a translation (`x[..., 6..9]`), i.e. the paper's
//! `R^{F x J x D} x R^{F x J x 3}` with D = 6 side by side.

pub mod normalize;
pub mod pack;
pub mod resample;
pub mod rotation;

use nalgebra::{Isometry3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

/// Number of MANO joints (wrist + 15 finger joints).
pub const HAND_JOINTS: usize = 16;
/// Number of MANO shape coefficients.
pub const BETAS: usize = 10;
/// Default sequence length (the paper's F).
pub const DEFAULT_FRAMES: usize = 196;
/// Default frame rate of the datasets and of the synthetic world, Hz.
pub const DEFAULT_FPS: f64 = 30.0;

/// Which hand.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, PartialOrd, Ord)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    /// The right hand.
    Right,
    /// The left hand.
    Left,
}

impl std::str::FromStr for Side {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "right" | "r" => Ok(Side::Right),
            "left" | "l" => Ok(Side::Left),
            _ => Err(format!("unknown hand side '{s}' (expected right or left)")),
        }
    }
}

impl std::fmt::Display for Side {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Side::Right => "right",
            Side::Left => "left",
        })
    }
}

/// One hand over F frames.
#[derive(Clone, Debug, PartialEq)]
pub struct HandTrack {
    /// Left or right.
    pub side: Side,
    /// Per frame, the 16 local joint rotations in MANO order (0 = global wrist rotation).
    pub rotations: Vec<[Rotation3<f64>; HAND_JOINTS]>,
    /// Per frame, the wrist joint position (MANO joint 0 = OpenPose joint 0), metres.
    pub wrist: Vec<Vector3<f64>>,
    /// MANO shape coefficients, constant over the sequence.
    pub betas: [f64; BETAS],
}

impl HandTrack {
    /// Turns the hand about the origin by `r`: its wrist path and its global rotation.
    pub fn rotate(&mut self, r: &Rotation3<f64>) {
        self.wrist.iter_mut().for_each(|w| *w = r * *w);
        self.rotations.iter_mut().for_each(|f| f[0] = r * f[0]);
    }

    /// The wrist's pose (global rotation and joint position) in frame `f`.
    pub fn wrist_pose(&self, f: usize) -> Isometry3<f64> {
        Isometry3::from_parts(
            self.wrist[f].into(),
            nalgebra::UnitQuaternion::from_rotation_matrix(&self.rotations[f][0]),
        )
    }
}

/// The object over F frames: one pose per part per frame.
#[derive(Clone, Debug, PartialEq)]
pub struct ObjectTrack {
    /// `parts[p][f]`: pose of part p (0 = base, 1 = articulated moving part) in frame f, mapping
    /// part-local mesh coordinates into the motion's frame.
    pub parts: Vec<Vec<Isometry3<f64>>>,
}

/// Hands and object over F frames.
#[derive(Clone, Debug, PartialEq)]
pub struct Motion {
    /// Frames per second.
    pub fps: f64,
    /// The hands, right first when both are present.
    pub hands: Vec<HandTrack>,
    /// The object, if any.
    pub object: Option<ObjectTrack>,
}

impl Motion {
    /// Moves every position by `t` (rotations unchanged).
    pub fn translate(&mut self, t: &Vector3<f64>) {
        for h in &mut self.hands {
            h.wrist.iter_mut().for_each(|w| *w += t);
        }
        let shift = Isometry3::translation(t.x, t.y, t.z);
        if let Some(o) = &mut self.object {
            o.parts
                .iter_mut()
                .for_each(|p| p.iter_mut().for_each(|q| *q = shift * *q));
        }
    }

    /// Turns every pose about the origin by `r` (positions and orientations alike).
    pub fn rotate(&mut self, r: &Rotation3<f64>) {
        self.hands.iter_mut().for_each(|h| h.rotate(r));
        let turn = Isometry3::from_parts(
            nalgebra::Translation3::identity(),
            nalgebra::UnitQuaternion::from_rotation_matrix(r),
        );
        if let Some(o) = &mut self.object {
            o.parts
                .iter_mut()
                .for_each(|p| p.iter_mut().for_each(|q| *q = turn * *q));
        }
    }

    /// Number of frames (0 for an empty motion).
    pub fn frames(&self) -> usize {
        self.hands
            .first()
            .map(|h| h.wrist.len())
            .or_else(|| {
                self.object
                    .as_ref()
                    .and_then(|o| o.parts.first().map(|p| p.len()))
            })
            .unwrap_or(0)
    }

    /// The hand of the given side, if present.
    pub fn hand(&self, side: Side) -> Option<&HandTrack> {
        self.hands.iter().find(|h| h.side == side)
    }

    /// Checks that every track has the same number of frames and the hands are distinct.
    pub fn validate(&self) -> Result<(), String> {
        let f = self.frames();
        for h in &self.hands {
            if h.rotations.len() != f || h.wrist.len() != f {
                return Err(format!(
                    "{} hand has {} rotation frames and {} wrist frames, expected {f}",
                    h.side,
                    h.rotations.len(),
                    h.wrist.len()
                ));
            }
        }
        if self.hands.len() == 2 && self.hands[0].side == self.hands[1].side {
            return Err("two hands of the same side".into());
        }
        if self.hands.len() > 2 {
            return Err(format!(
                "{} hands, at most 2 are supported",
                self.hands.len()
            ));
        }
        if let Some(o) = &self.object {
            if o.parts.is_empty() || o.parts.len() > 2 {
                return Err(format!(
                    "object has {} parts, expected 1 or 2",
                    o.parts.len()
                ));
            }
            for (i, p) in o.parts.iter().enumerate() {
                if p.len() != f {
                    return Err(format!(
                        "object part {i} has {} frames, expected {f}",
                        p.len()
                    ));
                }
            }
        }
        if !(self.fps.is_finite() && self.fps > 0.0) {
            return Err(format!("fps {} is not a positive number", self.fps));
        }
        Ok(())
    }
}
