//! Temporal resampling of a motion: the model's frames spread over the paper's horizon and read
//! off at the planner's rate.
//!
//! A model trained on F frames samples the same motion however many frames its data had (the
//! synthetic world scales its scripts to the sequence's length, `data::synth::actions::script`),
//! so source frame `i` sits at `i / F` of the horizon and output frame `j` of `N` at `j / N`:
//! output `j` reads the source at position `s = j F / N` (clamped to the last frame; at 48 -> 196
//! the last 4 output frames hold the last source frame's pose within 0.76 of a source frame).
//! Rotations are slerped between the two neighbouring frames; translations are interpolated
//! linearly or with a uniform Catmull-Rom spline (which passes through every source frame and has
//! continuous velocity).

use super::{HAND_JOINTS, HandTrack, Motion, ObjectTrack};
use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// The paper's horizon: 196 frames at 30 fps, seconds.
pub const HORIZON_SECS: f64 = 196.0 / 30.0;

/// How translations are interpolated between source frames (rotations are always slerped).
/// The default is linear: at 196 frames from the 48-frame default it has the same FID and action
/// accuracy as Catmull-Rom and 17% less guided interpenetration volume (0.77 vs 0.93 cm^3, same
/// samples), at a sub-millimetre larger path error (docs/speed.md).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Interp {
    /// The nearest source frame (a step function; the reference for what interpolation buys).
    Nearest,
    /// Straight lines between source frames.
    #[default]
    Linear,
    /// Uniform Catmull-Rom through the source frames (ends continued linearly).
    #[value(name = "catmull-rom")]
    #[serde(rename = "catmull-rom")]
    CatmullRom,
}

/// Frames of an answer at `fps` over the paper's horizon (196 at 30 fps; at least 2).
pub fn horizon_frames(fps: f64) -> usize {
    ((HORIZON_SECS * fps).round() as usize).max(2)
}

/// Where output frame `j` of `n` reads a source of `f` frames: (lower frame, fraction to the next).
fn position(j: usize, n: usize, f: usize) -> (usize, f64) {
    let s = (j as f64 * f as f64 / n as f64).min((f - 1) as f64);
    let i = (s.floor() as usize).min(f.saturating_sub(2));
    (i, s - i as f64)
}

fn lerp_vec(p: &[Vector3<f64>], i: usize, u: f64, interp: Interp) -> Vector3<f64> {
    let last = p.len() - 1;
    let (a, b) = (p[i], p[(i + 1).min(last)]);
    match interp {
        Interp::Nearest => {
            if u < 0.5 {
                a
            } else {
                b
            }
        }
        Interp::Linear => a + (b - a) * u,
        Interp::CatmullRom => {
            // Past the ends, points continue the end segments in a straight line (repeating the
            // end point instead would halve the end tangents: 4x the error there).
            let p0 = if i == 0 { 2.0 * a - b } else { p[i - 1] };
            let p3 = if i + 2 > last { 2.0 * b - a } else { p[i + 2] };
            let (u2, u3) = (u * u, u * u * u);
            ((2.0 * a)
                + (b - p0) * u
                + (2.0 * p0 - 5.0 * a + 4.0 * b - p3) * u2
                + (3.0 * a - p0 - 3.0 * b + p3) * u3)
                * 0.5
        }
    }
}

fn slerp(
    a: &UnitQuaternion<f64>,
    b: &UnitQuaternion<f64>,
    u: f64,
    interp: Interp,
) -> UnitQuaternion<f64> {
    match interp {
        Interp::Nearest => {
            if u < 0.5 {
                *a
            } else {
                *b
            }
        }
        // try_slerp is None only for opposite quaternions (the same rotation): either will do.
        _ => a.try_slerp(b, u, 1e-9).unwrap_or(*a),
    }
}

/// `m` with `frames` frames at `fps` over the same horizon (see the module doc); the identity
/// when the counts already agree.
pub fn resample(m: &Motion, frames: usize, fps: f64, interp: Interp) -> Motion {
    let f = m.frames();
    if f == 0 || frames == 0 || (f == frames && m.fps == fps) {
        return Motion { fps, ..m.clone() };
    }
    let at: Vec<(usize, f64)> = (0..frames).map(|j| position(j, frames, f)).collect();
    let next = |i: usize| (i + 1).min(f - 1);
    let hands = m
        .hands
        .iter()
        .map(|h| {
            let quats: Vec<[UnitQuaternion<f64>; HAND_JOINTS]> = h
                .rotations
                .iter()
                .map(|r| r.map(|x| UnitQuaternion::from_rotation_matrix(&x)))
                .collect();
            HandTrack {
                side: h.side,
                betas: h.betas,
                wrist: at
                    .iter()
                    .map(|&(i, u)| lerp_vec(&h.wrist, i, u, interp))
                    .collect(),
                rotations: at
                    .iter()
                    .map(|&(i, u)| {
                        std::array::from_fn(|k| {
                            slerp(&quats[i][k], &quats[next(i)][k], u, interp).to_rotation_matrix()
                        })
                    })
                    .collect::<Vec<[Rotation3<f64>; HAND_JOINTS]>>(),
            }
        })
        .collect();
    let object = m.object.as_ref().map(|o| ObjectTrack {
        parts: o
            .parts
            .iter()
            .map(|p| {
                let t: Vec<Vector3<f64>> = p.iter().map(|q| q.translation.vector).collect();
                at.iter()
                    .map(|&(i, u)| {
                        Isometry3::from_parts(
                            Translation3::from(lerp_vec(&t, i, u, interp)),
                            slerp(&p[i].rotation, &p[next(i)].rotation, u, interp),
                        )
                    })
                    .collect()
            })
            .collect(),
    });
    Motion { fps, hands, object }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motion::{BETAS, Side};

    /// A one-hand motion whose wrist follows `path(t)` and turns `angle(t)` about z, t in [0, 1).
    fn motion(f: usize, path: impl Fn(f64) -> Vector3<f64>, angle: impl Fn(f64) -> f64) -> Motion {
        let t = |i: usize| i as f64 / f as f64;
        let rot = |i: usize| Rotation3::from_axis_angle(&Vector3::z_axis(), angle(t(i)));
        Motion {
            fps: f as f64 / HORIZON_SECS,
            hands: vec![HandTrack {
                side: Side::Right,
                rotations: (0..f).map(|i| [rot(i); HAND_JOINTS]).collect(),
                wrist: (0..f).map(|i| path(t(i))).collect(),
                betas: [0.0; BETAS],
            }],
            object: Some(ObjectTrack {
                parts: vec![
                    (0..f)
                        .map(|i| {
                            Isometry3::from_parts(Translation3::from(path(t(i))), rot(i).into())
                        })
                        .collect(),
                ],
            }),
        }
    }

    #[test]
    fn resampling_keeps_the_source_frames_and_follows_smooth_paths() {
        let path = |t: f64| Vector3::new((6.0 * t).sin() * 0.1, t * t * 0.2, 0.05 * t);
        let angle = |t: f64| 2.5 * t;
        let src = motion(48, path, angle);
        let dense = motion(196, path, angle);
        let mut worst = Vec::new();
        for interp in [Interp::Linear, Interp::CatmullRom] {
            let out = resample(&src, 196, 30.0, interp);
            assert_eq!(out.frames(), 196);
            assert_eq!(out.fps, 30.0);
            out.validate().unwrap();
            let (h, d) = (&out.hands[0], &dense.hands[0]);
            // Output frame 49 reads source frame 12 exactly (49 * 48 / 196 = 12).
            assert!((h.wrist[49] - src.hands[0].wrist[12]).norm() < 1e-12);
            // Away from the held end, both follow the dense path; Catmull-Rom more closely.
            let err = |j: usize| (h.wrist[j] - d.wrist[j]).norm();
            worst.push((0..190).map(err).fold(0.0, f64::max));
            let angle_err = (0..190)
                .map(|j| h.rotations[j][3].angle_to(&d.rotations[j][3]))
                .fold(0.0, f64::max);
            assert!(
                angle_err < 1e-9,
                "{interp:?}: slerp of a constant-rate turn is exact, {angle_err}"
            );
            let part = &out.object.as_ref().unwrap().parts[0];
            assert!((part[100].translation.vector - h.wrist[100]).norm() < 1e-12);
        }
        assert!(worst[0] < 1e-3, "linear: {} m", worst[0]);
        assert!(
            worst[1] < worst[0] / 4.0,
            "Catmull-Rom {} m vs linear {} m",
            worst[1],
            worst[0]
        );
        let nearest = resample(&src, 196, 30.0, Interp::Nearest);
        assert_eq!(nearest.hands[0].wrist[50], src.hands[0].wrist[12]);
        // Same count and rate: unchanged.
        assert_eq!(resample(&dense, 196, dense.fps, Interp::CatmullRom), dense);
        assert_eq!(horizon_frames(30.0), 196);
        assert_eq!(horizon_frames(10.0), 65);
    }
}
