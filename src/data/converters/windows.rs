//! Cutting a stretch of annotated source frames into samples of F frames at the model's rate:
//! resampling (linear in position, spherical in rotation) and windowing.

use crate::motion::{BETAS, HAND_JOINTS, HandTrack, Motion, ObjectTrack, Side};
use nalgebra::{Isometry3, Rotation3, UnitQuaternion, Vector3};

/// What a stretch shorter than one window becomes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ShortPolicy {
    /// One sample that holds the last annotated frame to the end of the window.
    Hold,
    /// No sample (reported as too short).
    Skip,
}

/// Which windows of a stretch become samples.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum WindowPolicy {
    /// Consecutive, non-overlapping windows; a remainder shorter than a window is dropped.
    All,
    /// Only the window that starts at the stretch's first frame.
    First,
}

/// One hand in one source frame.
#[derive(Clone, Debug, PartialEq)]
pub struct HandFrame {
    /// Which hand.
    pub side: Side,
    /// Local joint rotations, MANO order.
    pub rotations: [Rotation3<f64>; HAND_JOINTS],
    /// Wrist joint position, metres.
    pub wrist: Vector3<f64>,
}

/// One source frame: its annotated hands and object part poses, all in one frame.
#[derive(Clone, Debug, PartialEq)]
pub struct SourceFrame {
    /// Source frame number (for the sample id and the image).
    pub number: usize,
    /// The hands annotated in this frame.
    pub hands: Vec<HandFrame>,
    /// Object part poses, base first.
    pub parts: Vec<Isometry3<f64>>,
}

/// The windows of a stretch of `n` source frames at `src_fps`, as fractional source positions:
/// `frames` positions each, spaced `src_fps / fps`; an empty list when the stretch is too short
/// for one window under [`ShortPolicy::Skip`].
pub fn windows(
    n: usize,
    src_fps: f64,
    frames: usize,
    fps: f64,
    short: ShortPolicy,
    policy: WindowPolicy,
) -> Vec<Vec<f64>> {
    if n == 0 || frames == 0 {
        return Vec::new();
    }
    let step = src_fps / fps;
    let span = step * (frames - 1) as f64;
    let last = (n - 1) as f64;
    let mut out = Vec::new();
    let mut start = 0.0;
    // The small tolerance keeps a window that ends exactly on the last frame despite rounding.
    while start + span <= last + 1e-9 {
        out.push((0..frames).map(|i| start + i as f64 * step).collect());
        if policy == WindowPolicy::First {
            break;
        }
        start += step * frames as f64;
    }
    if out.is_empty() && short == ShortPolicy::Hold {
        out.push((0..frames).map(|i| (i as f64 * step).min(last)).collect());
    }
    out
}

/// The source frames a window reads (both neighbours of every fractional position).
pub fn touched(pos: &[f64]) -> std::ops::RangeInclusive<usize> {
    let lo = pos.first().map_or(0.0, |p| p.floor()) as usize;
    let hi = pos.last().map_or(0.0, |p| p.ceil()) as usize;
    lo..=hi
}

fn lerp_iso(a: &Isometry3<f64>, b: &Isometry3<f64>, t: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        (a.translation.vector * (1.0 - t) + b.translation.vector * t).into(),
        a.rotation.slerp(&b.rotation, t),
    )
}

fn slerp_rot(a: &Rotation3<f64>, b: &Rotation3<f64>, t: f64) -> Rotation3<f64> {
    let qa = UnitQuaternion::from_rotation_matrix(a);
    let qb = UnitQuaternion::from_rotation_matrix(b);
    qa.slerp(&qb, t).to_rotation_matrix()
}

/// Resamples `frames` (a stretch) at the positions of one window into a motion at `fps`. Hands
/// present in every touched frame are kept (right first), each with its betas from `betas`.
/// Errors name the problem (no hand in every frame, a part missing in some frame).
pub fn resample(
    frames: &[SourceFrame],
    pos: &[f64],
    fps: f64,
    betas: impl Fn(Side) -> [f64; BETAS],
) -> Result<Motion, String> {
    let range = touched(pos);
    let used = &frames[*range.start()..=(*range.end()).min(frames.len() - 1)];
    let mut sides: Vec<Side> = [Side::Right, Side::Left]
        .into_iter()
        .filter(|s| used.iter().all(|f| f.hands.iter().any(|h| h.side == *s)))
        .collect();
    sides.sort();
    if sides.is_empty() {
        return Err("no hand is annotated in every frame of the window".into());
    }
    let nparts = used[0].parts.len();
    if used.iter().any(|f| f.parts.len() != nparts) {
        return Err("the object's part count changes within the window".into());
    }
    let at = |p: f64| -> (usize, usize, f64) {
        let i = (p.floor() as usize).min(frames.len() - 1);
        let j = (i + 1).min(frames.len() - 1);
        (i, j, p - i as f64)
    };
    let mut hands = Vec::new();
    for side in sides {
        let get = |f: &SourceFrame| {
            f.hands
                .iter()
                .find(|h| h.side == side)
                .expect("side present in every touched frame")
                .clone()
        };
        let mut rotations = Vec::with_capacity(pos.len());
        let mut wrist = Vec::with_capacity(pos.len());
        for &p in pos {
            let (i, j, t) = at(p);
            let (a, b) = (get(&frames[i]), get(&frames[j]));
            rotations.push(std::array::from_fn(|k| {
                slerp_rot(&a.rotations[k], &b.rotations[k], t)
            }));
            wrist.push(a.wrist * (1.0 - t) + b.wrist * t);
        }
        hands.push(HandTrack {
            side,
            rotations,
            wrist,
            betas: betas(side),
        });
    }
    let object = (nparts > 0).then(|| ObjectTrack {
        parts: (0..nparts)
            .map(|k| {
                pos.iter()
                    .map(|&p| {
                        let (i, j, t) = at(p);
                        lerp_iso(&frames[i].parts[k], &frames[j].parts[k], t)
                    })
                    .collect()
            })
            .collect(),
    });
    Ok(Motion { fps, hands, object })
}

/// Splits sorted frame numbers into stretches of consecutive numbers (a gap starts a new one).
pub fn stretches(numbers: &[usize]) -> Vec<std::ops::Range<usize>> {
    let mut out = Vec::new();
    let mut start = 0;
    for i in 1..=numbers.len() {
        if i == numbers.len() || numbers[i] != numbers[i - 1] + 1 {
            if i > start {
                out.push(start..i);
            }
            start = i;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_cover_whole_spans_and_hold_short_ones() {
        // 10 frames at 15 fps into 4 frames at 15 fps: windows at 0 and 4; 8..9 is a remainder.
        let w = windows(10, 15.0, 4, 15.0, ShortPolicy::Hold, WindowPolicy::All);
        assert_eq!(w, vec![vec![0.0, 1.0, 2.0, 3.0], vec![4.0, 5.0, 6.0, 7.0]]);
        // Upsampling 15 -> 30 fps halves the step.
        let w = windows(3, 15.0, 5, 30.0, ShortPolicy::Hold, WindowPolicy::All);
        assert_eq!(w, vec![vec![0.0, 0.5, 1.0, 1.5, 2.0]]);
        let w = windows(2, 30.0, 4, 30.0, ShortPolicy::Hold, WindowPolicy::First);
        assert_eq!(w, vec![vec![0.0, 1.0, 1.0, 1.0]]);
        assert!(windows(2, 30.0, 4, 30.0, ShortPolicy::Skip, WindowPolicy::All).is_empty());
        assert_eq!(stretches(&[1, 2, 3, 7, 8, 10]), vec![0..3, 3..5, 5..6]);
    }
}
