//! Procedural object families for the paper's nine categories, with instance-level variation.
//!
//! Object frame: +z up, the object resting on the table plane z = 0, centred at the origin in x-y.
//! Articulated objects (laptop, pliers, scissors, stapler) have a moving part modelled at hinge
//! angle 0 in the object frame; its pose at angle a is `hinge(a)` (rotation about the hinge axis).
//! Every part is a union of closed tubes (see `geometry::tube`).

use crate::data::format::Hinge;
use crate::geometry::mesh::Mesh;
use crate::geometry::tube::{Station, TubeSpec, lathe, slab, tube};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use std::f64::consts::PI;

type V3 = Vector3<f64>;

/// The nine object categories the paper trains on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Category {
    /// A bottle (rigid).
    Bottle,
    /// A bucket with a bail handle (rigid).
    Bucket,
    /// A kettle with spout and handle (rigid).
    Kettle,
    /// A knife (rigid).
    Knife,
    /// A laptop whose lid opens (articulated).
    Laptop,
    /// A mug with a handle (rigid).
    Mug,
    /// Pliers (articulated).
    Pliers,
    /// Scissors (articulated).
    Scissors,
    /// A stapler whose arm presses down (articulated).
    Stapler,
}

/// All categories, in the paper's order.
pub const CATEGORIES: [Category; 9] = [
    Category::Bottle,
    Category::Bucket,
    Category::Kettle,
    Category::Knife,
    Category::Laptop,
    Category::Mug,
    Category::Pliers,
    Category::Scissors,
    Category::Stapler,
];

impl Category {
    /// The noun used in task texts.
    pub fn name(self) -> &'static str {
        match self {
            Category::Bottle => "bottle",
            Category::Bucket => "bucket",
            Category::Kettle => "kettle",
            Category::Knife => "knife",
            Category::Laptop => "laptop",
            Category::Mug => "mug",
            Category::Pliers => "pliers",
            Category::Scissors => "scissors",
            Category::Stapler => "stapler",
        }
    }

    /// Whether the category has a moving part.
    pub fn articulated(self) -> bool {
        matches!(
            self,
            Category::Laptop | Category::Pliers | Category::Scissors | Category::Stapler
        )
    }
}

/// Where a hand takes hold, in the frame of the part it holds (at hinge angle 0).
#[derive(Clone, Copy, Debug)]
pub struct GraspSite {
    /// The part held (0 = base, 1 = moving part).
    pub part: usize,
    /// A surface point, metres.
    pub point: V3,
    /// Outward surface normal at the point (the palm faces against it).
    pub normal: V3,
    /// Direction the fingers point along the surface before closing.
    pub fingers: V3,
}

/// One procedurally generated object instance.
#[derive(Clone, Debug)]
pub struct ObjectModel {
    /// Its category.
    pub category: Category,
    /// Instance id, e.g. "kettle_007".
    pub instance: String,
    /// Part meshes in the object frame (the moving part at hinge angle 0).
    pub parts: Vec<Mesh>,
    /// The hinge of an articulated object (object frame).
    pub hinge: Option<Hinge>,
    /// Colour per part.
    pub colours: Vec<[f64; 3]>,
    /// The right hand's grasp.
    pub grasp: GraspSite,
    /// The left hand's grasp in the two-hand variant, if the category has one.
    pub second_grasp: Option<GraspSite>,
    /// Axis the object tilts about when pouring, and the pivot point (object frame).
    pub tilt: (V3, V3),
    /// Overall height, metres.
    pub height: f64,
}

impl ObjectModel {
    /// Pose of part `p` in the object frame at hinge angle `angle`.
    pub fn part_pose(&self, p: usize, angle: f64) -> Isometry3<f64> {
        match (&self.hinge, p) {
            (Some(h), 1) => hinge_pose(h, angle),
            _ => Isometry3::identity(),
        }
    }

    /// All parts, posed at hinge angle `angle`, as one mesh in the object frame.
    pub fn posed(&self, angle: f64) -> Mesh {
        let parts: Vec<Mesh> = self
            .parts
            .iter()
            .enumerate()
            .map(|(i, m)| m.transformed(&self.part_pose(i, angle)))
            .collect();
        Mesh::merged(&parts)
    }
}

/// The moving part's pose for a hinge angle: a rotation by `angle` about the hinge axis.
pub fn hinge_pose(h: &Hinge, angle: f64) -> Isometry3<f64> {
    let axis = nalgebra::Unit::new_normalize(V3::from(h.axis));
    let p = V3::from(h.point);
    let r = UnitQuaternion::from_axis_angle(&axis, angle);
    Translation3::from(p) * r * Translation3::from(-p)
}

fn u(rng: &mut impl Rng, a: f64, b: f64) -> f64 {
    rng.random_range(a..b)
}

/// A tube through `points` with radius `a` across and `b` along `up`.
fn bar(points: &[V3], a: f64, b: f64, up: V3) -> Mesh {
    let stations = points.iter().map(|&c| Station { c, a, b }).collect();
    tube(&TubeSpec {
        stations,
        ring: 10,
        exponent: 2.0,
        caps: (a.min(b) * 0.8, a.min(b) * 0.8),
        up,
    })
    .mesh
}

/// Points on an arc in the x-z plane around `centre`, from angle `a0` to `a1` (radians from +x).
fn arc_xz(centre: V3, r: f64, a0: f64, a1: f64, n: usize) -> Vec<V3> {
    (0..=n)
        .map(|i| {
            let a = a0 + (a1 - a0) * i as f64 / n as f64;
            centre + V3::new(r * a.cos(), 0.0, r * a.sin())
        })
        .collect()
}

/// Points on an arc in the x-y plane.
fn arc_xy(centre: V3, r: f64, a0: f64, a1: f64, n: usize) -> Vec<V3> {
    (0..=n)
        .map(|i| {
            let a = a0 + (a1 - a0) * i as f64 / n as f64;
            centre + V3::new(r * a.cos(), r * a.sin(), 0.0)
        })
        .collect()
}

fn colour(rng: &mut impl Rng, base: [f64; 3], spread: f64) -> [f64; 3] {
    base.map(|c| (c + u(rng, -spread, spread)).clamp(0.05, 0.95))
}

fn vivid(rng: &mut impl Rng) -> [f64; 3] {
    // A saturated colour from a random hue.
    let h = u(rng, 0.0, 6.0);
    let x = 1.0 - ((h % 2.0) - 1.0).abs();
    let (r, g, b) = match h as i32 {
        0 => (1.0, x, 0.0),
        1 => (x, 1.0, 0.0),
        2 => (0.0, 1.0, x),
        3 => (0.0, x, 1.0),
        4 => (x, 0.0, 1.0),
        _ => (1.0, 0.0, x),
    };
    let (lo, hi) = (u(rng, 0.1, 0.25), u(rng, 0.6, 0.9));
    [lo + (hi - lo) * r, lo + (hi - lo) * g, lo + (hi - lo) * b]
}

/// Builds instance `index` of `category`, all randomness drawn from `rng`.
pub fn build(category: Category, index: usize, rng: &mut impl Rng) -> ObjectModel {
    let instance = format!("{}_{index:03}", category.name());
    let y = V3::y();
    let z = V3::z();
    let mk = |parts: Vec<Mesh>, colours, hinge, grasp, second_grasp, tilt, height| ObjectModel {
        category,
        instance: instance.clone(),
        parts,
        hinge,
        colours,
        grasp,
        second_grasp,
        tilt,
        height,
    };
    match category {
        Category::Bottle => {
            let (r, h) = (u(rng, 0.028, 0.042), u(rng, 0.17, 0.27));
            let shoulder = u(rng, 0.5, 0.62);
            let neck = u(rng, 0.3, 0.4);
            let body = lathe(
                &[
                    (0.92 * r, 0.0),
                    (r, 0.012),
                    (r, shoulder * h),
                    (0.75 * r, (shoulder + 0.1) * h),
                    (neck * r, 0.8 * h),
                    (neck * r, 0.9 * h),
                    (neck * r * 1.15, 0.91 * h),
                    (neck * r * 1.15, h),
                ],
                20,
                (0.008, 0.003),
            );
            let g = GraspSite {
                part: 0,
                point: V3::new(-r, 0.0, u(rng, 0.3, 0.45) * h),
                normal: -V3::x(),
                fingers: -y,
            };
            mk(
                vec![body],
                vec![vivid(rng)],
                None,
                g,
                None,
                (y, V3::new(0.0, 0.0, 0.5 * h)),
                h,
            )
        }
        Category::Mug => {
            let (r, h) = (u(rng, 0.035, 0.048), u(rng, 0.08, 0.115));
            let body = lathe(
                &[(0.94 * r, 0.0), (r, 0.008), (r * u(rng, 1.0, 1.12), h)],
                20,
                (0.005, 0.003),
            );
            let rh = u(rng, 0.022, 0.032);
            let handle = bar(
                &arc_xz(
                    V3::new(-r + 0.004, 0.0, h * 0.5),
                    rh,
                    PI * 0.62,
                    PI * 1.38,
                    8,
                ),
                0.0055,
                0.008,
                y,
            );
            let g = GraspSite {
                part: 0,
                point: V3::new(-r + 0.004 - rh - 0.0055, 0.0, 0.5 * h),
                normal: -V3::x(),
                fingers: -y,
            };
            let c = vivid(rng);
            mk(
                vec![Mesh::merged(&[body, handle])],
                vec![c],
                None,
                g,
                None,
                (y, V3::new(0.0, 0.0, 0.5 * h)),
                h,
            )
        }
        Category::Kettle => {
            let (r, h) = (u(rng, 0.06, 0.085), u(rng, 0.12, 0.18));
            let body = lathe(
                &[
                    (0.85 * r, 0.0),
                    (r, 0.015),
                    (r, 0.6 * h),
                    (0.8 * r, 0.85 * h),
                    (0.45 * r, h),
                ],
                24,
                (0.01, 0.004),
            );
            let knob = lathe(
                &[(0.012, h - 0.004), (0.014, h + 0.01), (0.009, h + 0.018)],
                10,
                (0.002, 0.004),
            );
            let sl = u(rng, 0.05, 0.09);
            let spout = tube(&TubeSpec {
                stations: vec![
                    Station {
                        c: V3::new(0.6 * r, 0.0, 0.3 * h),
                        a: 0.015,
                        b: 0.015,
                    },
                    Station {
                        c: V3::new(r + 0.01, 0.0, 0.4 * h),
                        a: 0.012,
                        b: 0.012,
                    },
                    Station {
                        c: V3::new(r + 0.01 + sl * 0.6, 0.0, 0.4 * h + sl * 0.7),
                        a: 0.008,
                        b: 0.008,
                    },
                ],
                ring: 10,
                exponent: 2.0,
                caps: (0.004, 0.004),
                up: y,
            })
            .mesh;
            let hr = u(rng, 0.035, 0.05);
            let pts = arc_xz(
                V3::new(-0.85 * r, 0.0, 0.62 * h),
                hr,
                PI * 0.45,
                PI * 1.4,
                9,
            );
            let handle = bar(&pts, 0.008, 0.011, y);
            let g = GraspSite {
                part: 0,
                point: V3::new(-0.85 * r - hr - 0.008, 0.0, 0.62 * h),
                normal: -V3::x(),
                fingers: -y,
            };
            let c = colour(rng, [0.7, 0.7, 0.72], 0.25);
            mk(
                vec![Mesh::merged(&[body, knob, spout, handle])],
                vec![c],
                None,
                g,
                None,
                (y, V3::new(0.0, 0.0, 0.5 * h)),
                h,
            )
        }
        Category::Bucket => {
            let (rb, h) = (u(rng, 0.085, 0.11), u(rng, 0.17, 0.24));
            let rt = rb * u(rng, 1.1, 1.25);
            let body = lathe(&[(0.97 * rb, 0.0), (rb, 0.01), (rt, h)], 28, (0.01, 0.004));
            let bail = bar(
                &arc_xz(V3::new(0.0, 0.0, h - 0.01), rt - 0.004, PI, 0.0, 14),
                0.005,
                0.005,
                y,
            );
            let apex = V3::new(0.0, 0.0, h - 0.01 + rt - 0.004 + 0.005);
            let g = GraspSite {
                part: 0,
                point: apex,
                normal: z,
                fingers: -y,
            };
            let g2 = GraspSite {
                part: 0,
                point: V3::new(-rb, 0.0, 0.04),
                normal: -V3::x(),
                fingers: -z,
            };
            mk(
                vec![Mesh::merged(&[body, bail])],
                vec![vivid(rng)],
                None,
                g,
                Some(g2),
                (y, apex),
                h + rt,
            )
        }
        Category::Knife => {
            let (lb, hb) = (u(rng, 0.10, 0.16), u(rng, 0.02, 0.032));
            let (lh, th) = (u(rng, 0.09, 0.12), u(rng, 0.014, 0.018));
            let handle = slab(
                V3::new(-lh, 0.0, th / 2.0),
                V3::new(-0.004, 0.0, th / 2.0),
                0.011,
                th / 2.0,
                z,
                3,
            );
            let blade = tube(&TubeSpec {
                stations: (0..6)
                    .map(|i| {
                        let f = i as f64 / 5.0;
                        Station {
                            c: V3::new(f * lb, -hb * 0.15 * f, 0.0015),
                            a: hb / 2.0 * (1.0 - 0.75 * f * f),
                            b: 0.0013,
                        }
                    })
                    .collect(),
                ring: 12,
                exponent: 6.0,
                caps: (0.001, 0.004),
                up: z,
            })
            .mesh;
            let g = GraspSite {
                part: 0,
                point: V3::new(-lh * 0.5, 0.0, th),
                normal: z,
                fingers: -y,
            };
            let parts = vec![Mesh::merged(&[handle, blade])];
            mk(
                parts,
                vec![colour(rng, [0.25, 0.2, 0.18], 0.15)],
                None,
                g,
                None,
                (V3::x(), V3::new(0.0, 0.0, th)),
                th,
            )
        }
        Category::Laptop => {
            let (w, d) = (u(rng, 0.28, 0.36), u(rng, 0.19, 0.25));
            let (tb, tl) = (u(rng, 0.014, 0.022), u(rng, 0.006, 0.01));
            let base = slab(
                V3::new(-w / 2.0, 0.0, tb / 2.0),
                V3::new(w / 2.0, 0.0, tb / 2.0),
                d / 2.0,
                tb / 2.0,
                z,
                6,
            );
            let lid = slab(
                V3::new(-w / 2.0 + 0.002, 0.0, tb + tl / 2.0),
                V3::new(w / 2.0 - 0.002, 0.0, tb + tl / 2.0),
                d / 2.0 - 0.002,
                tl / 2.0,
                z,
                6,
            );
            let hinge = Hinge {
                axis: [-1.0, 0.0, 0.0],
                point: [0.0, d / 2.0, tb],
                range: [0.0, u(rng, 1.7, 2.1)],
            };
            let g = GraspSite {
                part: 1,
                point: V3::new(u(rng, -0.05, 0.08), -d / 2.0 + 0.025, tb + tl),
                normal: z,
                fingers: -y,
            };
            let g2 = GraspSite {
                part: 0,
                point: V3::new(-w / 2.0 + 0.04, -d / 2.0, tb / 2.0),
                normal: -y,
                fingers: V3::x(),
            };
            let c = colour(rng, [0.35, 0.36, 0.4], 0.2);
            mk(
                vec![base, lid],
                vec![c, c.map(|x| x * 0.8)],
                Some(hinge),
                g,
                Some(g2),
                (V3::x(), V3::zeros()),
                tb + tl,
            )
        }
        Category::Stapler => {
            let (l, wd) = (u(rng, 0.12, 0.17), u(rng, 0.032, 0.042));
            let (hb, ha) = (u(rng, 0.012, 0.018), u(rng, 0.018, 0.026));
            let base = slab(
                V3::new(-l / 2.0, 0.0, hb / 2.0),
                V3::new(l / 2.0, 0.0, hb / 2.0),
                wd / 2.0,
                hb / 2.0,
                z,
                4,
            );
            let post = slab(
                V3::new(-l / 2.0, 0.0, hb),
                V3::new(-l / 2.0 + 0.02, 0.0, hb),
                wd / 2.0 * 0.8,
                0.006,
                z,
                1,
            );
            let zc = hb + 0.005 + ha / 2.0;
            let arm = slab(
                V3::new(-l / 2.0 + 0.004, 0.0, zc),
                V3::new(l / 2.0 - 0.008, 0.0, zc),
                wd / 2.0 * 0.92,
                ha / 2.0,
                z,
                5,
            );
            let hinge = Hinge {
                axis: [0.0, 1.0, 0.0],
                point: [-l / 2.0 + 0.01, 0.0, hb + 0.005],
                range: [-u(rng, 0.14, 0.22), 0.0],
            };
            let g = GraspSite {
                part: 1,
                point: V3::new(l * 0.18, 0.0, zc + ha / 2.0),
                normal: z,
                fingers: V3::x(),
            };
            let c = vivid(rng);
            mk(
                vec![Mesh::merged(&[base, post]), arm],
                vec![[0.15, 0.15, 0.17], c],
                Some(hinge),
                g,
                None,
                (y, V3::zeros()),
                hb + ha + 0.005,
            )
        }
        Category::Pliers => {
            let lt = u(rng, 0.15, 0.21);
            let (lj, lh) = (lt * 0.28, lt * 0.72);
            let zc = 0.008;
            let spread = u(rng, 0.008, 0.014);
            // Each arm has its jaw on one side and its handle on the other, crossing at the pivot.
            let arm = |side: f64| {
                let jaw = slab(
                    V3::new(0.0, 0.0, zc),
                    V3::new(lj, side * 0.004, zc),
                    0.006,
                    0.005,
                    z,
                    3,
                );
                let handle = bar(
                    &[
                        V3::new(0.005, 0.0, zc),
                        V3::new(-lh * 0.4, -side * spread * 0.6, zc),
                        V3::new(-lh, -side * spread, zc),
                    ],
                    0.0075,
                    0.0075,
                    z,
                );
                Mesh::merged(&[jaw, handle])
            };
            // Turning the moving arm about -z opens both the handles and the jaws.
            let hinge = Hinge {
                axis: [0.0, 0.0, -1.0],
                point: [0.0, 0.0, zc],
                range: [0.0, u(rng, 0.3, 0.5)],
            };
            let g = GraspSite {
                part: 0,
                point: V3::new(-lh * 0.6, 0.0, zc + 0.0075),
                normal: z,
                fingers: -y,
            };
            let c = vivid(rng);
            mk(
                vec![arm(1.0), arm(-1.0)],
                vec![c, c],
                Some(hinge),
                g,
                None,
                (V3::x(), V3::new(0.0, 0.0, zc)),
                2.0 * zc,
            )
        }
        Category::Scissors => {
            let lb = u(rng, 0.07, 0.11);
            let rr = u(rng, 0.013, 0.018);
            let zc = 0.004;
            let half = |side: f64, dz: f64| {
                let blade = tube(&TubeSpec {
                    stations: (0..5)
                        .map(|i| {
                            let f = i as f64 / 4.0;
                            Station {
                                c: V3::new(f * lb, side * 0.002, zc + dz),
                                a: 0.008 * (1.0 - 0.7 * f),
                                b: 0.0014,
                            }
                        })
                        .collect(),
                    ring: 12,
                    exponent: 6.0,
                    caps: (0.002, 0.003),
                    up: z,
                })
                .mesh;
                // The ring sits on the side opposite the blade, opening toward the pivot.
                let centre = V3::new(-0.028 - rr, -side * (rr * 0.7), zc + dz);
                let mut pts = vec![V3::new(0.004, side * 0.002, zc + dz)];
                pts.extend(arc_xy(centre, rr, 0.15 * PI, 1.85 * PI, 12));
                let ring = bar(&pts, 0.0035, 0.0035, z);
                Mesh::merged(&[blade, ring])
            };
            let hinge = Hinge {
                axis: [0.0, 0.0, -1.0],
                point: [0.0, 0.0, zc],
                range: [0.0, u(rng, 0.45, 0.75)],
            };
            let g = GraspSite {
                part: 0,
                point: V3::new(-0.028 - rr, 0.0, zc + 0.0065),
                normal: z,
                fingers: -y,
            };
            let c = vivid(rng);
            mk(
                vec![half(1.0, 0.0), half(-1.0, 0.003)],
                vec![c, c],
                Some(hinge),
                g,
                None,
                (V3::x(), V3::new(0.0, 0.0, zc)),
                2.0 * zc + 0.003,
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn every_category_builds_closed_parts_of_plausible_size() {
        for c in CATEGORIES {
            for i in 0..3 {
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(i);
                let o = build(c, i as usize, &mut rng);
                assert_eq!(o.parts.len(), if c.articulated() { 2 } else { 1 }, "{c:?}");
                for p in &o.parts {
                    p.check_closed().unwrap_or_else(|e| panic!("{c:?}: {e}"));
                }
                let (lo, hi) = o.posed(0.0).bounds();
                let size = (hi - lo).max();
                assert!((0.05..0.6).contains(&size), "{c:?} size {size}");
                assert!(lo.z > -0.003, "{c:?} rests on the table, lowest z {}", lo.z);
            }
        }
    }
}
