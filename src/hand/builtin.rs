//! The built-in hand: a procedural stand-in for MANO with the same kinematic tree, joint order and API.
//!
//! Used whenever no MANO file is configured, so that everything runs out of the box; it is an
//! approximation (no pose blend shapes, four meaningful shape coefficients) and is logged as such.
//!
//! Canonical frame of the right hand: origin at the wrist joint, +x toward the fingertips, +y toward
//! the palm (palmar side), +z toward the thumb; right-handed. The left hand is its mirror image in z.
//! The rest pose is the flat hand (as MANO with `flat_hand_mean`), wrist to middle fingertip ~19 cm.
//!
//! The mesh is six closed, watertight tubes (palm, four fingers, thumb), each a genus-0 2-manifold
//! with outward-facing triangles; fingers and thumb start inside the palm, so the parts overlap at
//! the knuckles. [`HandModel::components`] lists their face ranges, for inside tests per part.
//! Joints are regressed exactly: each joint's regressor row averages the ring of vertices around it.

use super::{HandModel, HandSource};
use crate::geometry::mesh::Mesh;
use crate::geometry::tube::{Station, TubeSpec, tube};
use crate::motion::{BETAS, HAND_JOINTS, Side};
use candle_core::{Device, Tensor};
use nalgebra::Vector3;

type V3 = Vector3<f64>;

/// Half-width of the blend between two bones' skinning weights along a tube, metres.
const BLEND: f64 = 0.006;

/// A part of the hand: a tube and the bones that skin it.
struct Part {
    tube: TubeSpec,
    /// `(arc length where the bone starts, joint)`, increasing; vertices before the first use its joint.
    bones: Vec<(f64, usize)>,
    /// `(station index, joint)`: the ring at this station regresses this joint.
    joint_rings: Vec<(usize, usize)>,
    /// Offset per unit of beta 3 (palm width) for the whole part; None: scale the palm's own z.
    width_shift: Option<V3>,
    /// Whether the end pole is a fingertip.
    tip: bool,
}

/// Mesh data accumulated over parts.
#[derive(Default)]
struct Builder {
    mesh: Mesh,
    weights: Vec<[f64; HAND_JOINTS]>,
    shape: Vec<[V3; 4]>,
    regress: Vec<(usize, Vec<usize>)>,
    tips: Vec<usize>,
}

fn skin(bones: &[(f64, usize)], s: f64) -> [f64; HAND_JOINTS] {
    let mut w = [0.0; HAND_JOINTS];
    // Weight of bone k rises over [start_k - BLEND, start_k + BLEND] and hands over to k+1 likewise.
    let mut remaining = 1.0;
    for k in (1..bones.len()).rev() {
        let t = ((s - (bones[k].0 - BLEND)) / (2.0 * BLEND)).clamp(0.0, 1.0);
        let share = remaining * t;
        w[bones[k].1] += share;
        remaining -= share;
    }
    w[bones[0].1] += remaining;
    w
}

impl Builder {
    fn add(&mut self, part: &Part) {
        let t = tube(&part.tube);
        let base = self.mesh.vertices.len();
        let is_palm = part.width_shift.is_none();
        let s_first_bone = part.bones.get(1).map_or(0.0, |b| b.0);
        for (i, p) in t.mesh.vertices.iter().enumerate() {
            let (s, axis) = (t.arc[i], t.axis[i]);
            self.weights.push(skin(&part.bones, s));
            let length = if is_palm {
                V3::zeros()
            } else {
                t.end_tangent * (s - s_first_bone).max(0.0) * 0.06
            };
            let radial = if is_palm {
                V3::new(0.0, p.y - axis.y, 0.0)
            } else {
                (p - axis) * 0.08
            };
            let width = part.width_shift.unwrap_or(V3::new(0.0, 0.0, p.z * 0.06));
            self.shape.push([p * 0.03, length, radial, width]);
        }
        for &(si, joint) in &part.joint_rings {
            self.regress.push((
                joint,
                t.station_rings[si].clone().map(|k| base + k).collect(),
            ));
        }
        if part.tip {
            self.tips.push(base + t.end_pole);
        }
        self.mesh.append(&t.mesh);
    }
}

/// A finger: `(MANO joints [mcp, pip, dip], MCP position, direction in the x-z plane, bone lengths,
/// radii at MCP, PIP, DIP, end)`.
struct Finger {
    joints: [usize; 3],
    mcp: V3,
    dir: V3,
    lengths: [f64; 3],
    radii: [f64; 4],
}

fn finger_part(f: &Finger) -> Part {
    let back = f.mcp - f.dir * 0.014;
    let pip = f.mcp + f.dir * f.lengths[0];
    let dip = pip + f.dir * f.lengths[1];
    let end = dip + f.dir * f.lengths[2];
    let r = f.radii;
    let flat = 0.88; // fingers are a little flatter than wide
    let st = |c: V3, rad: f64| Station {
        c,
        a: rad,
        b: rad * flat,
    };
    let stations = vec![
        st(back, r[0] * 1.05),
        st(f.mcp, r[0]),
        st(f.mcp.lerp(&pip, 0.5), (r[0] + r[1]) * 0.5 * 0.96),
        st(pip, r[1]),
        st(pip.lerp(&dip, 0.5), (r[1] + r[2]) * 0.5 * 0.96),
        st(dip, r[2]),
        st(dip.lerp(&end, 0.5), (r[2] + r[3]) * 0.5),
        st(end, r[3]),
    ];
    let l0 = 0.014;
    Part {
        tube: TubeSpec {
            stations,
            ring: 12,
            exponent: 2.0,
            caps: (r[0] * 0.6, r[3] * 0.95),
            up: V3::y(),
        },
        bones: vec![
            (0.0, 0),
            (l0, f.joints[0]),
            (l0 + f.lengths[0], f.joints[1]),
            (l0 + f.lengths[0] + f.lengths[1], f.joints[2]),
        ],
        joint_rings: vec![(1, f.joints[0]), (3, f.joints[1]), (5, f.joints[2])],
        width_shift: Some(V3::new(0.0, 0.0, f.mcp.z * 0.06)),
        tip: true,
    }
}

fn right_hand() -> Builder {
    let mut b = Builder::default();
    // Palm along +x from behind the wrist to the knuckles.
    let xs = [-0.012, 0.0, 0.02, 0.04, 0.06, 0.075, 0.086];
    let half_w = [0.029, 0.030, 0.035, 0.039, 0.041, 0.041, 0.039];
    let half_h = [0.0115, 0.012, 0.013, 0.0135, 0.013, 0.012, 0.011];
    let palm = Part {
        tube: TubeSpec {
            stations: (0..xs.len())
                .map(|i| Station {
                    c: V3::new(xs[i], 0.0, 0.0),
                    a: half_w[i],
                    b: half_h[i],
                })
                .collect(),
            ring: 20,
            exponent: 3.0,
            caps: (0.008, 0.008),
            up: V3::y(),
        },
        bones: vec![(0.0, 0)],
        joint_rings: vec![(1, 0)],
        width_shift: None,
        tip: false,
    };
    b.add(&palm);
    let splay = |deg: f64| V3::new(deg.to_radians().cos(), 0.0, deg.to_radians().sin());
    // Thumb first so the tips list is in MANO's thumb, index, middle, ring, pinky order.
    let thumb = Finger {
        joints: [13, 14, 15],
        mcp: V3::new(0.018, 0.009, 0.021),
        dir: V3::new(0.76, 0.25, 0.60).normalize(),
        lengths: [0.040, 0.032, 0.022],
        radii: [0.0120, 0.0108, 0.0098, 0.0090],
    };
    let fingers = [
        Finger {
            joints: [1, 2, 3],
            mcp: V3::new(0.090, 0.0, 0.027),
            dir: splay(6.0),
            lengths: [0.040, 0.024, 0.017],
            radii: [0.0098, 0.0090, 0.0082, 0.0074],
        },
        Finger {
            joints: [4, 5, 6],
            mcp: V3::new(0.093, 0.0, 0.008),
            dir: splay(1.0),
            lengths: [0.044, 0.028, 0.019],
            radii: [0.0100, 0.0092, 0.0084, 0.0076],
        },
        Finger {
            joints: [10, 11, 12],
            mcp: V3::new(0.089, 0.0, -0.011),
            dir: splay(-4.0),
            lengths: [0.041, 0.027, 0.018],
            radii: [0.0094, 0.0087, 0.0080, 0.0072],
        },
        Finger {
            joints: [7, 8, 9],
            mcp: V3::new(0.081, 0.0, -0.029),
            dir: splay(-10.0),
            lengths: [0.032, 0.020, 0.016],
            radii: [0.0085, 0.0078, 0.0072, 0.0066],
        },
    ];
    b.add(&finger_part(&thumb));
    for f in &fingers {
        b.add(&finger_part(f));
    }
    b
}

/// The built-in hand model of the given side, in f64 on the CPU.
pub fn builtin(side: Side) -> HandModel {
    let b = right_hand();
    let v = b.mesh.vertices.len();
    let mirror = if side == Side::Left { -1.0 } else { 1.0 };
    let flat3 = |p: &V3| [p.x, p.y, p.z * mirror];
    let template: Vec<f64> = b.mesh.vertices.iter().flat_map(flat3).collect();
    let mut shapedirs = vec![0.0; BETAS * v * 3];
    for (i, dirs) in b.shape.iter().enumerate() {
        for (k, d) in dirs.iter().enumerate() {
            shapedirs[k * v * 3 + i * 3..k * v * 3 + i * 3 + 3].copy_from_slice(&flat3(d));
        }
    }
    let mut regressor = vec![0.0; HAND_JOINTS * v];
    for (j, ids) in &b.regress {
        for &i in ids {
            regressor[j * v + i] = 1.0 / ids.len() as f64;
        }
    }
    let weights: Vec<f64> = b.weights.iter().flatten().copied().collect();
    let faces = b
        .mesh
        .faces
        .iter()
        .map(|f| {
            if side == Side::Left {
                [f[0], f[2], f[1]]
            } else {
                *f
            }
        })
        .collect();
    let dev = Device::Cpu;
    let t = |d: Vec<f64>, shape: (usize, usize)| {
        Tensor::from_vec(d, shape, &dev).expect("built-in hand tensor shapes are consistent")
    };
    let mut tips = [0; 5];
    tips.copy_from_slice(&b.tips);
    HandModel {
        side,
        source: HandSource::BuiltIn,
        v_template: t(template, (v, 3)),
        shapedirs: t(shapedirs, (BETAS, v * 3)),
        posedirs: None,
        j_regressor: t(regressor, (HAND_JOINTS, v)),
        weights: t(weights, (v, HAND_JOINTS)),
        faces,
        components: b.mesh.components,
        tips,
        hands_mean: vec![0.0; 45],
        flat_hand_mean: true,
    }
}
