//! The ten category-action groups and their scripted object motions.
//!
//! A script gives, per frame, the object's base pose in the table frame (+z up, table at z = 0) and
//! the hinge angle of an articulated object. Timings, amplitudes and paths vary smoothly at random;
//! keyframes are joined by quintic smoothstep (zero velocity and acceleration at each key).

use super::objects::{Category, ObjectModel};
use nalgebra::{Isometry3, Translation3, Unit, UnitQuaternion, Vector3};
use rand::Rng;
use std::f64::consts::{FRAC_PI_2, TAU};

type V3 = Vector3<f64>;

/// A category-action group of the paper's HOI4D split.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Group {
    /// Action verb as in the split table ("open/close" covers "open" and "close" tasks).
    pub action: &'static str,
    /// Object category.
    pub category: Category,
}

/// The ten groups, in the order of the paper's split table.
pub const GROUPS: [Group; 10] = [
    Group {
        action: "bind",
        category: Category::Stapler,
    },
    Group {
        action: "clamp",
        category: Category::Pliers,
    },
    Group {
        action: "cut",
        category: Category::Scissors,
    },
    Group {
        action: "fill",
        category: Category::Mug,
    },
    Group {
        action: "open/close",
        category: Category::Laptop,
    },
    Group {
        action: "pour",
        category: Category::Bottle,
    },
    Group {
        action: "pour",
        category: Category::Kettle,
    },
    Group {
        action: "pour",
        category: Category::Mug,
    },
    Group {
        action: "pour",
        category: Category::Bucket,
    },
    Group {
        action: "slice",
        category: Category::Knife,
    },
];

impl Group {
    /// Whether this group has a two-hand variant (as H2O's bimanual tasks).
    pub fn has_two_hand_variant(self) -> bool {
        matches!(self.category, Category::Laptop | Category::Bucket)
    }
}

/// A scripted object motion.
#[derive(Clone, Debug)]
pub struct Script {
    /// The verb of the task text (open or close for the laptop group).
    pub verb: &'static str,
    /// Base pose in the table frame, per frame.
    pub base: Vec<Isometry3<f64>>,
    /// Hinge angle per frame (zeros for rigid objects).
    pub angle: Vec<f64>,
    /// Whether the object stays on the table (no wobble).
    pub resting: bool,
}

/// Keyframes `(time s, value)` joined by quintic smoothstep.
struct Keys(Vec<(f64, f64)>);

impl Keys {
    fn at(&self, t: f64) -> f64 {
        let k = &self.0;
        if k.is_empty() {
            return 0.0;
        }
        if t <= k[0].0 {
            return k[0].1;
        }
        for w in k.windows(2) {
            let ((t0, v0), (t1, v1)) = (w[0], w[1]);
            if t <= t1 {
                let s = if t1 > t0 {
                    ((t - t0) / (t1 - t0)).clamp(0.0, 1.0)
                } else {
                    1.0
                };
                let s = s * s * s * (10.0 - 15.0 * s + 6.0 * s * s);
                return v0 + (v1 - v0) * s;
            }
        }
        k[k.len() - 1].1
    }
}

/// Smooth random drift: a sum of three slow sines.
struct Wobble([(f64, f64, f64); 3]);

impl Wobble {
    fn new(rng: &mut impl Rng, amp: f64) -> Wobble {
        Wobble(std::array::from_fn(|_| {
            (
                amp * rng.random_range(0.3..1.0),
                rng.random_range(0.1..0.6),
                rng.random_range(0.0..TAU),
            )
        }))
    }
    fn at(&self, t: f64) -> f64 {
        self.0
            .iter()
            .map(|(a, f, p)| a * (TAU * f * t + p).sin())
            .sum()
    }
}

fn u(rng: &mut impl Rng, a: f64, b: f64) -> f64 {
    rng.random_range(a..b)
}

/// Scripts the object's motion for `group` over `frames` frames at `fps`.
pub fn script(
    group: Group,
    obj: &ObjectModel,
    frames: usize,
    fps: f64,
    rng: &mut impl Rng,
) -> Script {
    // Key times are drawn for the default 6.5 s and scaled to the sequence length.
    let scale = frames as f64 / fps / (196.0 / 30.0);
    let mut lift = Keys(vec![]);
    let mut dx = Keys(vec![]);
    let mut dy = Keys(vec![]);
    let mut tilt = Keys(vec![]);
    let mut angle = Keys(vec![]);
    let mut stroke: Option<(f64, f64, f64, f64)> = None; // (start, periods, period, amplitude)
    let mut verb = group.action;
    let mut resting = false;
    let hinge_range = obj.hinge.as_ref().map_or([0.0, 0.0], |h| h.range);
    match (group.action, group.category) {
        ("pour", c) => {
            let t1 = u(rng, 0.3, 0.8);
            let t2 = t1 + u(rng, 0.6, 1.0);
            let t3 = t2 + u(rng, 0.5, 0.9);
            let t4 = t3 + u(rng, 0.5, 1.3);
            let t5 = t4 + u(rng, 0.5, 0.9);
            let t6 = t5 + u(rng, 0.6, 1.0);
            let h = u(rng, 0.08, 0.16);
            let a = match c {
                Category::Bucket => u(rng, 0.7, 1.2),
                Category::Mug => u(rng, 1.2, 1.9),
                _ => u(rng, 1.1, 1.8),
            };
            let (x1, y1) = (u(rng, -0.12, 0.12), u(rng, -0.12, 0.12));
            let (x2, y2) = (x1 * u(rng, 0.0, 1.0), y1 * u(rng, 0.0, 1.0));
            lift = Keys(vec![(t1, 0.0), (t2, h), (t5, h), (t6, 0.0)]);
            dx = Keys(vec![(t1, 0.0), (t2, x1), (t5, x1), (t6, x2)]);
            dy = Keys(vec![(t1, 0.0), (t2, y1), (t5, y1), (t6, y2)]);
            tilt = Keys(vec![(t2, 0.0), (t3, a), (t4, a), (t5, 0.0)]);
        }
        ("fill", _) => {
            let t1 = u(rng, 0.3, 0.9);
            let t2 = t1 + u(rng, 0.5, 0.9);
            let t3 = t2 + u(rng, 1.5, 3.0);
            let t4 = t3 + u(rng, 0.5, 0.9);
            let h = u(rng, 0.04, 0.1);
            let (x1, y1) = (u(rng, -0.06, 0.06), u(rng, -0.06, 0.06));
            let a = u(rng, -0.15, 0.15);
            lift = Keys(vec![(t1, 0.0), (t2, h), (t3, h), (t4, 0.0)]);
            dx = Keys(vec![(t1, 0.0), (t2, x1), (t3, x1), (t4, x1 * 0.5)]);
            dy = Keys(vec![(t1, 0.0), (t2, y1), (t3, y1), (t4, y1 * 0.5)]);
            tilt = Keys(vec![(t2, 0.0), (t2 + 0.3, a), (t3, a), (t4, 0.0)]);
        }
        ("slice", _) => {
            let t1 = u(rng, 0.2, 0.6);
            let t2 = t1 + u(rng, 0.6, 1.0);
            let period = u(rng, 0.6, 1.0);
            let n = rng.random_range(3..=5) as f64;
            let h = u(rng, 0.08, 0.14);
            let descent = u(rng, 0.02, 0.04);
            let t3 = t2 + n * period;
            lift = Keys(vec![(t1, 0.0), (t2, h), (t3, h - descent), (t3 + 0.6, h)]);
            let (x1, y1) = (u(rng, -0.05, 0.05), u(rng, 0.0, 0.1));
            dx = Keys(vec![(t1, 0.0), (t2, x1)]);
            dy = Keys(vec![(t1, 0.0), (t2, y1)]);
            tilt = Keys(vec![(t1, 0.0), (t2, FRAC_PI_2 * u(rng, 0.9, 1.0))]);
            stroke = Some((t2, n, period, u(rng, 0.025, 0.05)));
        }
        ("open/close", _) => {
            let open = hinge_range[1] * u(rng, 0.85, 1.0);
            let t1 = u(rng, 0.3, 1.0);
            let t2 = t1 + u(rng, 1.5, 2.8);
            let opening = rng.random_bool(0.5);
            verb = if opening { "open" } else { "close" };
            angle = if opening {
                Keys(vec![(t1, 0.0), (t2, open)])
            } else {
                Keys(vec![(t1, open), (t2, 0.0)])
            };
            resting = true;
        }
        ("bind", _) => {
            let rest = hinge_range[0] * u(rng, 0.8, 1.0);
            let mut t = u(rng, 0.3, 1.0);
            let mut k = vec![(0.0, rest)];
            for _ in 0..rng.random_range(1..=3) {
                let d = u(rng, 0.5, 0.9);
                k.extend([(t, rest), (t + d * 0.5, 0.0), (t + d, rest)]);
                t += d + u(rng, 0.2, 0.6);
            }
            angle = Keys(k);
            resting = true;
        }
        ("clamp", _) | ("cut", _) => {
            let open = hinge_range[1] * u(rng, 0.8, 1.0);
            let closed = hinge_range[1] * u(rng, 0.03, 0.12);
            let t1 = u(rng, 0.2, 0.6);
            let t2 = t1 + u(rng, 0.6, 1.0);
            let h = u(rng, 0.05, 0.12);
            let cycles = if group.action == "cut" {
                rng.random_range(2..=4)
            } else {
                rng.random_range(1..=2)
            };
            let mut t = t2 + u(rng, 0.1, 0.4);
            let mut k = vec![(0.0, open)];
            let mut fwd = vec![(t1, 0.0)];
            let mut x = 0.0;
            for _ in 0..cycles {
                let d = u(rng, 0.6, 1.1);
                let hold = if group.action == "clamp" {
                    u(rng, 0.3, 0.8)
                } else {
                    0.0
                };
                k.extend([
                    (t, open),
                    (t + d * 0.5, closed),
                    (t + d * 0.5 + hold, closed),
                    (t + d + hold, open),
                ]);
                if group.action == "cut" {
                    x += u(rng, 0.015, 0.03);
                }
                fwd.push((t + d + hold, x));
                t += d + hold + u(rng, 0.1, 0.3);
            }
            angle = Keys(k);
            lift = Keys(vec![
                (t1, 0.0),
                (t2, h),
                (t.max(t2 + 0.1), h),
                (t + 0.8, 0.0),
            ]);
            dx = Keys(fwd);
        }
        _ => {}
    }
    let (axis, pivot) = obj.tilt;
    let axis = Unit::new_normalize(axis);
    let wob = [
        Wobble::new(rng, 0.003),
        Wobble::new(rng, 0.003),
        Wobble::new(rng, 0.002),
    ];
    let wob_r = [
        Wobble::new(rng, 0.02),
        Wobble::new(rng, 0.02),
        Wobble::new(rng, 0.02),
    ];
    let moves = !resting;
    let mut base = Vec::with_capacity(frames);
    let mut angles = Vec::with_capacity(frames);
    for i in 0..frames {
        let t = i as f64 / fps / scale;
        let lifted = lift.at(t);
        // Drift only while the object is off the table, so resting objects stay put.
        let off = if moves {
            (lifted / 0.02).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let mut p = V3::new(dx.at(t), dy.at(t), lifted)
            + V3::new(wob[0].at(t), wob[1].at(t), wob[2].at(t)) * off;
        if let Some((t0, n, period, amp)) = stroke {
            let s = ((t - t0) / period).clamp(0.0, n);
            let ramp = (s.min(n - s) * 2.0).clamp(0.0, 1.0);
            p.x += amp * (TAU * s).sin() * ramp;
        }
        let r_wob = UnitQuaternion::from_scaled_axis(
            V3::new(wob_r[0].at(t), wob_r[1].at(t), wob_r[2].at(t)) * off,
        );
        let r = UnitQuaternion::from_axis_angle(&axis, tilt.at(t)) * r_wob;
        let pose =
            Translation3::from(p) * Translation3::from(pivot) * r * Translation3::from(-pivot);
        base.push(pose);
        angles.push(if obj.hinge.is_some() {
            angle.at(t)
        } else {
            0.0
        });
    }
    Script {
        verb,
        base,
        angle: angles,
        resting,
    }
}

/// `alt`'s future continued from `now`'s first frame: the base moves as `alt`'s moves relative
/// to its own first pose, and the hinge turns by `alt`'s change of angle (within `hinge_range`).
/// The present is `now`'s, the random draws of what follows are `alt`'s.
pub fn rebase(now: &Script, alt: &Script, hinge_range: [f64; 2]) -> Script {
    let (b0, a0) = (now.base[0], now.angle[0]);
    let inv = alt.base[0].inverse();
    let (lo, hi) = (
        hinge_range[0].min(hinge_range[1]),
        hinge_range[0].max(hinge_range[1]),
    );
    Script {
        verb: now.verb,
        base: alt.base.iter().map(|p| b0 * inv * p).collect(),
        angle: alt
            .angle
            .iter()
            .map(|a| {
                let v = a0 + a - alt.angle[0];
                if hi > lo { v.clamp(lo, hi) } else { v }
            })
            .collect(),
        resting: now.resting,
    }
}
