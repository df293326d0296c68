//! Grasps: placing a hand's palm on a grasp site and closing its fingers onto the surface.
//!
//! The hand frame is derived from the model's rest joints, so the same code serves the built-in hand
//! and MANO: x from the wrist toward the middle knuckle, y toward the palm, z = x × y. Fingers flex
//! about z (the thumb about its own axis toward the palm) until they touch the object or the table.

use super::objects::GraspSite;
use crate::geometry::inside::Solid;
use crate::hand::HandModel;
use crate::motion::{BETAS, HAND_JOINTS, Side};
use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use nalgebra::{Matrix3, Rotation3, Unit, Vector3};

type V3 = Vector3<f64>;

/// MANO joints of each finger (thumb, index, middle, ring, pinky) and how a flexion value is shared
/// among them (knuckle, middle joint, end joint).
pub const FINGERS: [([usize; 3], [f64; 3]); 5] = [
    ([13, 14, 15], [0.45, 0.9, 0.8]),
    ([1, 2, 3], [1.0, 1.1, 0.8]),
    ([4, 5, 6], [1.0, 1.1, 0.8]),
    ([10, 11, 12], [1.0, 1.1, 0.8]),
    ([7, 8, 9], [1.0, 1.1, 0.8]),
];

/// Largest flexion a finger closes to, radians (a relaxed curl when it touches nothing).
pub const MAX_FLEX: f64 = 1.45;

/// A hand's geometry at given betas, in its rest pose.
pub struct HandFrame {
    /// Canonical hand axes as columns (fingers, palmar, third axis) in model coordinates.
    pub axes: Rotation3<f64>,
    /// Rest wrist joint position.
    pub wrist: V3,
    /// Palm contact point relative to the rest wrist.
    pub palm: V3,
    /// Flexion axis of the four fingers.
    pub finger_axis: V3,
    /// Flexion axis of the thumb.
    pub thumb_axis: V3,
    /// Vertices skinned mostly to each finger.
    pub finger_verts: [Vec<usize>; 5],
    /// Betas used.
    pub betas: [f64; BETAS],
}

fn row(v: &[f64], i: usize) -> V3 {
    V3::new(v[i * 3], v[i * 3 + 1], v[i * 3 + 2])
}

impl HandFrame {
    /// Derives the frame of `model` at `betas`.
    pub fn new(model: &HandModel, betas: &[f64; BETAS]) -> Result<HandFrame> {
        let m = model.to(DType::F64, &Device::Cpu)?;
        let b = Tensor::from_slice(betas, (1, BETAS), &Device::Cpu)?;
        let j: Vec<f64> = m.rest_joints(&b)?.flatten_all()?.to_vec1()?;
        let verts: Vec<f64> = m.shaped_vertices(&b)?.flatten_all()?.to_vec1()?;
        let weights: Vec<f64> = m.weights.flatten_all()?.to_vec1()?;
        let wrist = row(&j, 0);
        let x = (row(&j, 4) - wrist).normalize();
        let toward_thumb = row(&j, 1) - row(&j, 10);
        let sign = if model.side == Side::Right { 1.0 } else { -1.0 };
        let palmar = (toward_thumb.cross(&x) * sign).normalize();
        let palmar = (palmar - x * x.dot(&palmar)).normalize();
        let z = x.cross(&palmar);
        let axes = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, palmar, z]));
        // Palm contact: halfway to the middle knuckle, on the palm's surface.
        let c0 = wrist + (row(&j, 4) - wrist) * 0.55;
        let nv = verts.len() / 3;
        let reach = (0..nv)
            .map(|i| row(&verts, i))
            .filter(|v| (v - c0).norm() < 0.03)
            .map(|v| (v - c0).dot(&palmar))
            .fold(0.005, f64::max);
        let palm = c0 + palmar * reach - wrist;
        let thumb_dir = (row(&j, 14) - row(&j, 13)).normalize();
        let target = (palmar - toward_thumb.normalize() * 0.5).normalize();
        let thumb_axis = thumb_dir.cross(&target).normalize();
        let mut finger_verts: [Vec<usize>; 5] = Default::default();
        for (f, (joints, _)) in FINGERS.iter().enumerate() {
            finger_verts[f] = (0..nv)
                .filter(|&v| {
                    joints
                        .iter()
                        .map(|&k| weights[v * HAND_JOINTS + k])
                        .sum::<f64>()
                        > 0.5
                })
                .collect();
        }
        Ok(HandFrame {
            axes,
            wrist,
            palm,
            finger_axis: z,
            thumb_axis,
            finger_verts,
            betas: *betas,
        })
    }

    /// Local joint rotations for flexion values (thumb, index, middle, ring, pinky); joint 0 identity.
    pub fn finger_rotations(&self, flex: &[f64; 5]) -> [Rotation3<f64>; HAND_JOINTS] {
        let mut r = [Rotation3::identity(); HAND_JOINTS];
        for (f, (joints, share)) in FINGERS.iter().enumerate() {
            let axis = Unit::new_normalize(if f == 0 {
                self.thumb_axis
            } else {
                self.finger_axis
            });
            for k in 0..3 {
                r[joints[k]] = Rotation3::from_axis_angle(&axis, flex[f] * share[k]);
            }
        }
        r
    }

    /// The global wrist rotation and wrist position that put the palm on `site` (in the site's
    /// frame), `gap` metres off the surface.
    pub fn place(&self, site: &GraspSite, gap: f64) -> (Rotation3<f64>, V3) {
        let n = site.normal.normalize();
        let fingers = (site.fingers - n * n.dot(&site.fingers)).normalize();
        let palmar = -n;
        let s = Matrix3::from_columns(&[fingers, palmar, fingers.cross(&palmar)]);
        let r0 = Rotation3::from_matrix_unchecked(s) * self.axes.inverse();
        (r0, site.point + n * gap - r0 * self.palm)
    }
}

/// Vertices of the hand posed with global rotation `r0`, wrist position `wrist`, and per-pose finger
/// flexions, one vertex list per pose.
pub fn pose_vertices(
    model: &HandModel,
    hf: &HandFrame,
    r0: &Rotation3<f64>,
    wrist: &V3,
    flexes: &[[f64; 5]],
) -> Result<Vec<Vec<V3>>> {
    let b = flexes.len();
    let mut rot = Vec::with_capacity(b * HAND_JOINTS * 9);
    for fl in flexes {
        let mut rs = hf.finger_rotations(fl);
        rs[0] = *r0;
        for r in rs {
            rot.extend(r.matrix().transpose().iter().map(|x| *x as f32)); // row-major
        }
    }
    let dev = Device::Cpu;
    let rot = Tensor::from_vec(rot, (b, HAND_JOINTS, 3, 3), &dev)?;
    let betas = Tensor::from_vec(
        hf.betas.iter().map(|x| *x as f32).collect::<Vec<_>>(),
        (1, BETAS),
        &dev,
    )?
    .repeat((b, 1))?;
    let t = wrist - hf.wrist;
    let trans =
        Tensor::from_vec(vec![t.x as f32, t.y as f32, t.z as f32], (1, 3), &dev)?.repeat((b, 1))?;
    let out = model.forward(&rot, &betas, &trans)?;
    let v: Vec<f32> = out.vertices.flatten_all()?.to_vec1()?;
    let nv = model.num_vertices();
    Ok((0..b)
        .map(|i| {
            (0..nv)
                .map(|k| {
                    V3::new(
                        v[(i * nv + k) * 3] as f64,
                        v[(i * nv + k) * 3 + 1] as f64,
                        v[(i * nv + k) * 3 + 2] as f64,
                    )
                })
                .collect()
        })
        .collect())
}

/// Deepest penetration of `verts` into the solid or below the table plane z = `table` (if given).
pub fn penetration(
    verts: &[V3],
    ids: impl Iterator<Item = usize>,
    solid: &Solid,
    table: Option<f64>,
) -> f64 {
    let mut d: f64 = 0.0;
    for i in ids {
        let v = &verts[i];
        if let Some(t) = table {
            d = d.max(t - v.z);
        }
        d = d.max(solid.depth(v));
    }
    d
}

/// How far the palm must stand off the surface so the open hand does not penetrate: the smallest
/// gap (2 mm steps, up to 5 cm) with penetration under 1 mm.
pub fn palm_gap(
    model: &HandModel,
    hf: &HandFrame,
    site: &GraspSite,
    solid: &Solid,
    table: Option<f64>,
) -> Result<f64> {
    let (r0, w) = hf.place(site, 0.0);
    let verts = &pose_vertices(model, hf, &r0, &w, &[[0.0; 5]])?[0];
    let n = site.normal.normalize();
    let mut gap = 0.001;
    while gap < 0.05 {
        let moved: Vec<V3> = verts.iter().map(|v| v + n * gap).collect();
        if penetration(&moved, 0..moved.len(), solid, table) < 1e-3 {
            return Ok(gap);
        }
        gap += 0.002;
    }
    Ok(gap)
}

/// Closes each finger until it touches: a 6-degree sweep to the first contact, then bisection.
/// Returns the flexions (thumb, index, middle, ring, pinky) just short of contact.
pub fn close_fingers(
    model: &HandModel,
    hf: &HandFrame,
    r0: &Rotation3<f64>,
    wrist: &V3,
    solid: &Solid,
    table: Option<f64>,
) -> Result<[f64; 5]> {
    let step = 6f64.to_radians();
    let n = (MAX_FLEX / step).ceil() as usize + 1;
    let sweep: Vec<[f64; 5]> = (0..n)
        .map(|k| [(k as f64 * step).min(MAX_FLEX); 5])
        .collect();
    let verts = pose_vertices(model, hf, r0, wrist, &sweep)?;
    let touching = |v: &[V3], f: usize| {
        penetration(v, hf.finger_verts[f].iter().copied(), solid, table) > 5e-4
    };
    let mut lo = [0.0; 5];
    let mut hi = [f64::NAN; 5];
    for f in 0..5 {
        match (0..n).find(|&k| touching(&verts[k], f)) {
            Some(0) => hi[f] = 0.0,
            Some(k) => {
                lo[f] = sweep[k - 1][f];
                hi[f] = sweep[k][f];
            }
            None => lo[f] = MAX_FLEX,
        }
    }
    for _ in 0..4 {
        let mid: [f64; 5] = std::array::from_fn(|f| {
            if hi[f].is_nan() {
                lo[f]
            } else {
                0.5 * (lo[f] + hi[f])
            }
        });
        let v = &pose_vertices(model, hf, r0, wrist, &[mid])?[0];
        for f in 0..5 {
            if hi[f].is_nan() {
                continue;
            }
            if touching(v, f) {
                hi[f] = mid[f];
            } else {
                lo[f] = mid[f];
            }
        }
    }
    Ok(lo)
}
