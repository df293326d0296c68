//! The guidance's hand in plain f32: posing the hand for every row without autograd, with sparse
//! skinning weights, to find which hand vertices penetrate, and the backward pass of that posing
//! (the analytic gradient, [`super::analytic`]). Computes exactly what [`HandModel::forward`]
//! computes.

use super::cluster::{Cluster, any_inside, clusters};
use crate::hand::{HandModel, PARENTS};
use crate::motion::HAND_JOINTS;
use candle_core::{DType, Result, Tensor};

/// A 3 x 3 matrix, row-major.
pub type M3 = [f32; 9];
/// A 3-vector.
pub type V3 = [f32; 3];

/// `a b`.
pub fn mul(a: &M3, b: &M3) -> M3 {
    let mut o = [0f32; 9];
    for r in 0..3 {
        for c in 0..3 {
            o[r * 3 + c] = a[r * 3] * b[c] + a[r * 3 + 1] * b[3 + c] + a[r * 3 + 2] * b[6 + c];
        }
    }
    o
}

/// `a b^T`.
pub fn mul_nt(a: &M3, b: &M3) -> M3 {
    let mut o = [0f32; 9];
    for r in 0..3 {
        for c in 0..3 {
            o[r * 3 + c] =
                a[r * 3] * b[c * 3] + a[r * 3 + 1] * b[c * 3 + 1] + a[r * 3 + 2] * b[c * 3 + 2];
        }
    }
    o
}

/// `a^T b`.
pub fn mul_tn(a: &M3, b: &M3) -> M3 {
    let mut o = [0f32; 9];
    for r in 0..3 {
        for c in 0..3 {
            o[r * 3 + c] = a[r] * b[c] + a[3 + r] * b[3 + c] + a[6 + r] * b[6 + c];
        }
    }
    o
}

/// `a v`.
pub fn apply(a: &M3, v: V3) -> V3 {
    [
        a[0] * v[0] + a[1] * v[1] + a[2] * v[2],
        a[3] * v[0] + a[4] * v[1] + a[5] * v[2],
        a[6] * v[0] + a[7] * v[1] + a[8] * v[2],
    ]
}

/// `a^T v`.
pub fn apply_t(a: &M3, v: V3) -> V3 {
    [
        a[0] * v[0] + a[3] * v[1] + a[6] * v[2],
        a[1] * v[0] + a[4] * v[1] + a[7] * v[2],
        a[2] * v[0] + a[5] * v[1] + a[8] * v[2],
    ]
}

/// `m += s u v^T`.
pub fn add_outer(m: &mut M3, s: f32, u: V3, v: V3) {
    for r in 0..3 {
        for c in 0..3 {
            m[r * 3 + c] += s * u[r] * v[c];
        }
    }
}

/// One row's kinematic chain: per joint the global rotation, the global position and the
/// skinning offset (`x -> G_rot x + off`, `off = G_pos - G_rot J_rest`).
pub struct Chain {
    /// Global joint rotations.
    pub rot: [M3; HAND_JOINTS],
    /// Global joint positions (before the wrist translation).
    pub pos: [V3; HAND_JOINTS],
    /// Skinning offsets.
    pub off: [V3; HAND_JOINTS],
}

/// A penetrating vertex of one row, for the backward pass: its index, the loss's gradient w.r.t.
/// its posed position, and its rest position with the pose blend shapes added.
pub struct Hit {
    /// Vertex index.
    pub vertex: usize,
    /// dL / d(posed vertex).
    pub grad: V3,
    /// The vertex before skinning (shaped, plus pose blend shapes).
    pub rest: V3,
}

/// An object part's frame for [`FastHand::visit`]: its rotation and position in the hands'
/// frame, and the box (part frame) outside which no point tests inside.
pub struct PartFrame {
    /// Rotation part -> hands' frame.
    pub r: M3,
    /// Position of the part's origin.
    pub t: V3,
    /// The box's min and max corners.
    pub inside: [V3; 2],
}

/// A hand model with fixed shape, ready for fast posing.
pub struct FastHand {
    /// The vertices in groups that can be culled together ([`FastHand::visit`]).
    clusters: Vec<Cluster>,
    /// Shaped rest vertices.
    verts: Vec<V3>,
    /// Rest joints.
    joints: [V3; HAND_JOINTS],
    /// Per vertex, its joints with nonzero weight.
    weights: Vec<Vec<(usize, f32)>>,
    /// Pose blend shapes `(135, V * 3)`, if the model has them.
    posedirs: Option<Tensor>,
    /// The same, as values (for the backward pass).
    posedirs_values: Option<Vec<f32>>,
}

impl FastHand {
    /// Prepares `hand` for shape coefficients `betas` `(1, 10)`.
    pub fn new(hand: &HandModel, betas: &Tensor) -> Result<FastHand> {
        let v: Vec<f32> = hand
            .shaped_vertices(betas)?
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1()?;
        let j: Vec<f32> = hand
            .rest_joints(betas)?
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1()?;
        let w: Vec<f32> = hand
            .weights
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1()?;
        let mut joints = [[0f32; 3]; HAND_JOINTS];
        for (k, jt) in joints.iter_mut().enumerate() {
            *jt = [j[k * 3], j[k * 3 + 1], j[k * 3 + 2]];
        }
        let posedirs_values = match &hand.posedirs {
            Some(pd) => Some(pd.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?),
            None => None,
        };
        let verts: Vec<V3> = v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
        let weights: Vec<Vec<(usize, f32)>> = w
            .chunks_exact(HAND_JOINTS)
            .map(|r| {
                r.iter()
                    .enumerate()
                    .filter(|(_, w)| **w != 0.0)
                    .map(|(k, w)| (k, *w))
                    .collect()
            })
            .collect();
        let clusters = clusters(&verts, &joints, &weights, posedirs_values.as_deref());
        Ok(FastHand {
            clusters,
            verts,
            joints,
            weights,
            posedirs: hand.posedirs.clone(),
            posedirs_values,
        })
    }

    /// Calls `f(vertex, rest, posed, near)` for every vertex of one row (chain, translation `t`,
    /// blend offsets) that lies inside the box of at least one of `parts`, with `near` listing
    /// those parts as (part, posed - part position, position in the part's frame). Whole groups
    /// of vertices are skipped when a bound on where they can be (from their joints' posed
    /// positions) misses every box; what is skipped could not have been inside.
    pub fn visit(
        &self,
        chain: &Chain,
        t: V3,
        blend: Option<&[f32]>,
        parts: &[PartFrame],
        mut f: impl FnMut(usize, V3, V3, &[(usize, V3, V3)]),
    ) {
        let mut near: Vec<(usize, V3, V3)> = Vec::with_capacity(parts.len());
        let mut live: Vec<usize> = Vec::with_capacity(parts.len());
        let (mut rest, mut posed): ([Vec<f32>; 3], [Vec<f32>; 3]) = Default::default();
        let mut hit: Vec<bool> = Vec::new();
        for c in &self.clusters {
            live.clear();
            for (pi, p) in parts.iter().enumerate() {
                let [lo, hi] = p.inside;
                let mut blo = [f32::INFINITY; 3];
                let mut bhi = [f32::NEG_INFINITY; 3];
                for &(k, reach) in &c.reach {
                    let centre = apply_t(&p.r, sub(add3(chain.pos[k], t), p.t));
                    for a in 0..3 {
                        blo[a] = blo[a].min(centre[a] - reach);
                        bhi[a] = bhi[a].max(centre[a] + reach);
                    }
                }
                if (0..3).all(|a| bhi[a] >= lo[a] && blo[a] <= hi[a]) {
                    live.push(pi);
                }
            }
            if live.is_empty() {
                continue;
            }
            self.skin_cluster(c, chain, t, blend, &mut rest, &mut posed);
            any_inside(&posed, &live, parts, &mut hit);
            for (i, &vi) in c.verts.iter().enumerate() {
                if !hit[i] {
                    continue;
                }
                let vi = vi as usize;
                let v = [posed[0][i], posed[1][i], posed[2][i]];
                let rest = [rest[0][i], rest[1][i], rest[2][i]];
                near.clear();
                for &pi in &live {
                    let p = &parts[pi];
                    let q = sub(v, p.t);
                    let local = apply_t(&p.r, q);
                    let [lo, hi] = p.inside;
                    if (0..3).all(|a| local[a] >= lo[a] && local[a] <= hi[a]) {
                        near.push((pi, q, local));
                    }
                }
                if !near.is_empty() {
                    f(vi, rest, v, &near);
                }
            }
        }
    }

    /// The rest (blend offsets added) and posed positions of cluster `c`'s vertices, one array
    /// per axis: [`FastHand::rest`] and [`FastHand::skin`] over the cluster at once. Why: per
    /// vertex, the skinning was 15% of a guided request's samples in scalar code; over arrays of
    /// vertices and with the joints outermost, it vectorises. The sums run in the same order
    /// (joints ascending, the products as `apply`'s), so the positions are the same bit for bit.
    fn skin_cluster(
        &self,
        c: &Cluster,
        chain: &Chain,
        t: V3,
        blend: Option<&[f32]>,
        rest: &mut [Vec<f32>; 3],
        posed: &mut [Vec<f32>; 3],
    ) {
        let n = c.verts.len();
        for a in 0..3 {
            rest[a].clear();
            rest[a].extend(c.verts.iter().map(|&vi| {
                let vi = vi as usize;
                self.verts[vi][a] + blend.map_or(0.0, |b| b[vi * 3 + a])
            }));
            posed[a].clear();
            posed[a].resize(n, t[a]);
        }
        let [rx, ry, rz] = &*rest;
        crate::util::wide(
            #[inline(always)]
            || {
                for (k, w) in &c.skin {
                    let (r, o) = (&chain.rot[*k], &chain.off[*k]);
                    for (a, out) in posed.iter_mut().enumerate() {
                        let (m0, m1, m2, oa) = (r[a * 3], r[a * 3 + 1], r[a * 3 + 2], o[a]);
                        for ((((p, w), x), y), z) in out.iter_mut().zip(w).zip(rx).zip(ry).zip(rz) {
                            *p += w * ((m0 * x + m1 * y + m2 * z) + oa);
                        }
                    }
                }
            },
        )
    }

    /// Number of vertices.
    pub fn num_vertices(&self) -> usize {
        self.verts.len()
    }

    /// The rest position of the wrist joint.
    pub fn wrist_rest(&self) -> V3 {
        self.joints[0]
    }

    /// The pose blend shapes' offsets `[row][vertex * 3 + axis]` for local rotations `locals`
    /// (row-major `[row][joint]`); None for a model without them.
    pub fn blend(&self, locals: &[[M3; HAND_JOINTS]]) -> Result<Option<Vec<f32>>> {
        let Some(pd) = &self.posedirs else {
            return Ok(None);
        };
        let n = locals.len();
        let mut feat = Vec::with_capacity(n * (HAND_JOINTS - 1) * 9);
        for l in locals {
            for m in &l[1..] {
                for (i, x) in m.iter().enumerate() {
                    feat.push(x - if i % 4 == 0 { 1.0 } else { 0.0 });
                }
            }
        }
        let feat = Tensor::from_vec(feat, (n, (HAND_JOINTS - 1) * 9), pd.device())?;
        Ok(Some(
            feat.matmul(&pd.to_dtype(DType::F32)?)?
                .flatten_all()?
                .to_vec1()?,
        ))
    }

    /// The kinematic chain of one row's local rotations.
    pub fn chain(&self, local: &[M3; HAND_JOINTS]) -> Chain {
        let mut rot = [[0f32; 9]; HAND_JOINTS];
        let mut pos = [[0f32; 3]; HAND_JOINTS];
        for k in 0..HAND_JOINTS {
            if k == 0 {
                rot[0] = local[0];
                pos[0] = self.joints[0];
            } else {
                let p = PARENTS[k];
                let rel = sub(self.joints[k], self.joints[p]);
                let m = apply(&rot[p], rel);
                pos[k] = [m[0] + pos[p][0], m[1] + pos[p][1], m[2] + pos[p][2]];
                rot[k] = mul(&rot[p], &local[k]);
            }
        }
        let mut off = [[0f32; 3]; HAND_JOINTS];
        for k in 0..HAND_JOINTS {
            off[k] = sub(pos[k], apply(&rot[k], self.joints[k]));
        }
        Chain { rot, pos, off }
    }

    /// Vertex `vi`'s rest position with the blend offsets of its row (`blend`, when given).
    pub fn rest(&self, vi: usize, blend: Option<&[f32]>) -> V3 {
        let v0 = self.verts[vi];
        match blend {
            Some(b) => [
                v0[0] + b[vi * 3],
                v0[1] + b[vi * 3 + 1],
                v0[2] + b[vi * 3 + 2],
            ],
            None => v0,
        }
    }

    /// Vertex `vi` (rest position `v`) skinned by `chain`, then translated by `t`.
    pub fn skin(&self, vi: usize, v: V3, chain: &Chain, t: V3) -> V3 {
        let mut acc = t;
        for &(k, wk) in &self.weights[vi] {
            let m = apply(&chain.rot[k], v);
            for c in 0..3 {
                acc[c] += wk * (m[c] + chain.off[k][c]);
            }
        }
        acc
    }

    /// The backward pass of one row's posing: from the loss's gradients w.r.t. posed vertices
    /// (`hits`), its gradients w.r.t. the local joint rotations and the wrist position.
    pub fn backward(
        &self,
        local: &[M3; HAND_JOINTS],
        chain: &Chain,
        hits: &[Hit],
    ) -> ([M3; HAND_JOINTS], V3) {
        let mut d_rot = [[0f32; 9]; HAND_JOINTS]; // d global rotations
        let mut d_pos = [[0f32; 3]; HAND_JOINTS]; // d global positions
        let mut d_wrist = [0f32; 3];
        let nf = (HAND_JOINTS - 1) * 9;
        let mut d_feat = vec![
            0f32;
            if self.posedirs_values.is_some() {
                nf
            } else {
                0
            }
        ];
        let nv3 = self.verts.len() * 3;
        for h in hits {
            let g = h.grad;
            for c in 0..3 {
                d_wrist[c] += g[c];
            }
            let mut d_rest = [0f32; 3];
            for &(k, wk) in &self.weights[h.vertex] {
                // v = t + sum_k w_k (G_k rest + G_pos_k - G_k J_k)
                add_outer(&mut d_rot[k], wk, g, sub(h.rest, self.joints[k]));
                for c in 0..3 {
                    d_pos[k][c] += wk * g[c];
                }
                if self.posedirs_values.is_some() {
                    let r = apply_t(&chain.rot[k], g);
                    for c in 0..3 {
                        d_rest[c] += wk * r[c];
                    }
                }
            }
            if let Some(pd) = &self.posedirs_values {
                for (m, d) in d_feat.iter_mut().enumerate() {
                    let row = &pd[m * nv3 + h.vertex * 3..m * nv3 + h.vertex * 3 + 3];
                    *d += d_rest[0] * row[0] + d_rest[1] * row[1] + d_rest[2] * row[2];
                }
            }
        }
        // The chain backwards (children have larger indices than their parents).
        let mut d_local = [[0f32; 9]; HAND_JOINTS];
        for k in (1..HAND_JOINTS).rev() {
            let p = PARENTS[k];
            let rel = sub(self.joints[k], self.joints[p]);
            // pos_k = G_p rel + pos_p; G_k = G_p R_k
            let dp = d_pos[k];
            add_outer(&mut d_rot[p], 1.0, dp, rel);
            for c in 0..3 {
                d_pos[p][c] += dp[c];
            }
            let dg = d_rot[k];
            let a = mul_nt(&dg, &local[k]);
            for (x, y) in d_rot[p].iter_mut().zip(a) {
                *x += y;
            }
            d_local[k] = mul_tn(&chain.rot[p], &dg);
        }
        d_local[0] = d_rot[0];
        if !d_feat.is_empty() {
            for k in 1..HAND_JOINTS {
                for i in 0..9 {
                    d_local[k][i] += d_feat[(k - 1) * 9 + i];
                }
            }
        }
        (d_local, d_wrist)
    }

    /// Posed vertices `[row][vertex]` for local rotations `rot` `(N, 16, 3, 3)` and wrist joint
    /// positions `wrist` `(N, 3)`.
    pub fn pose(&self, rot: &Tensor, wrist: &Tensor) -> Result<Vec<Vec<V3>>> {
        let n = rot.dim(0)?;
        let nv = self.verts.len();
        let r: Vec<f32> = rot.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        let w: Vec<f32> = wrist.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        let locals: Vec<[M3; HAND_JOINTS]> = (0..n)
            .map(|row| {
                std::array::from_fn(|k| {
                    r[(row * HAND_JOINTS + k) * 9..(row * HAND_JOINTS + k + 1) * 9]
                        .try_into()
                        .expect("9 values")
                })
            })
            .collect();
        let blend = self.blend(&locals)?;
        let j0 = self.joints[0];
        let mut out = Vec::with_capacity(n);
        for (row, local) in locals.iter().enumerate() {
            let chain = self.chain(local);
            // The translation that puts the wrist joint at the wrist position.
            let t = sub([w[row * 3], w[row * 3 + 1], w[row * 3 + 2]], j0);
            let b = blend.as_ref().map(|b| &b[row * nv * 3..(row + 1) * nv * 3]);
            out.push(
                (0..nv)
                    .map(|vi| self.skin(vi, self.rest(vi, b), &chain, t))
                    .collect(),
            );
        }
        Ok(out)
    }
}

fn add3(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

/// `a - b`.
pub fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// The deepest penetration of any hand vertex into any object part of motion `m`, metres (0 when
/// nothing penetrates or there is no object): the answer's `max_penetration` figure. The hands
/// are posed in f32 ([`FastHand`]) and only vertices that may test inside a part's grid are looked
/// up ([`FastHand::visit`]).
pub fn max_penetration(
    m: &crate::motion::Motion,
    grids: &[super::sdf::SdfGrid],
    right: &HandModel,
    left: &HandModel,
) -> Result<f64> {
    let Some(obj) = &m.object else {
        return Ok(0.0);
    };
    let mut depth: f64 = 0.0;
    for h in &m.hands {
        let model = if h.side == crate::motion::Side::Right {
            right
        } else {
            left
        };
        let dev = model.weights.device();
        let betas = Tensor::from_slice(&h.betas, (1, crate::motion::BETAS), dev)?
            .to_dtype(model.weights.dtype())?;
        let fast = FastHand::new(model, &betas)?;
        let n = h.wrist.len();
        let mut rot = Vec::with_capacity(n * HAND_JOINTS * 9);
        for f in &h.rotations {
            for r in f {
                rot.extend(r.matrix().transpose().iter().map(|v| *v as f32)); // row-major
            }
        }
        let wrist: Vec<f32> = h
            .wrist
            .iter()
            .flat_map(|w| w.iter().map(|v| *v as f32))
            .collect();
        let locals: Vec<[M3; HAND_JOINTS]> = rot
            .chunks_exact(HAND_JOINTS * 9)
            .map(|r| std::array::from_fn(|k| r[k * 9..k * 9 + 9].try_into().expect("9 values")))
            .collect();
        let blend = fast.blend(&locals)?;
        let nv = fast.num_vertices();
        let j0 = fast.wrist_rest();
        for (f, local) in locals.iter().enumerate() {
            let frames: Vec<PartFrame> = obj
                .parts
                .iter()
                .zip(grids)
                .map(|(part, grid)| {
                    let r = part[f].rotation.to_rotation_matrix();
                    PartFrame {
                        r: std::array::from_fn(|i| r[(i / 3, i % 3)] as f32),
                        t: std::array::from_fn(|i| part[f].translation.vector[i] as f32),
                        inside: grid.inside_box(),
                    }
                })
                .collect();
            let t = sub([wrist[f * 3], wrist[f * 3 + 1], wrist[f * 3 + 2]], j0);
            let b = blend.as_ref().map(|b| &b[f * nv * 3..(f + 1) * nv * 3]);
            fast.visit(&fast.chain(local), t, b, &frames, |_, _, _, near| {
                for (pi, _, l) in near {
                    let p = nalgebra::Vector3::new(l[0] as f64, l[1] as f64, l[2] as f64);
                    depth = depth.max(-grids[*pi].signed_distance(&p));
                }
            });
        }
    }
    Ok(depth)
}
#[cfg(test)]
mod tests {
    use super::*;
    use crate::motion::Side;
    use candle_core::Device;

    #[test]
    fn fast_posing_matches_the_hand_model() {
        let mut hand = crate::hand::builtin::builtin(Side::Right)
            .to(DType::F32, &Device::Cpu)
            .unwrap();
        let v = hand.num_vertices();
        // With and without pose blend shapes (the built-in hand has none; MANO has them).
        for blend in [false, true] {
            if blend {
                hand.posedirs = Some(
                    Tensor::randn(0f32, 0.01, ((HAND_JOINTS - 1) * 9, v * 3), &Device::Cpu)
                        .unwrap(),
                );
            }
            let aa = Tensor::randn(0f32, 0.4, (3, HAND_JOINTS, 3), &Device::Cpu).unwrap();
            let rot = crate::motion::rotation::axis_angle_to_matrix(&aa).unwrap();
            let betas = Tensor::randn(0f32, 1.0, (1, 10), &Device::Cpu).unwrap();
            let wrist = Tensor::randn(0f32, 0.2, (3, 3), &Device::Cpu).unwrap();
            let j0 = hand
                .rest_joints(&betas)
                .unwrap()
                .narrow(1, 0, 1)
                .unwrap()
                .squeeze(1)
                .unwrap();
            let full: Vec<f32> = hand
                .forward(
                    &rot,
                    &betas.repeat((3, 1)).unwrap(),
                    &wrist.broadcast_sub(&j0).unwrap(),
                )
                .unwrap()
                .vertices
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let fast = FastHand::new(&hand, &betas)
                .unwrap()
                .pose(&rot, &wrist)
                .unwrap();
            let flat: Vec<f32> = fast.iter().flatten().flatten().copied().collect();
            assert_eq!(flat.len(), full.len());
            let worst = flat
                .iter()
                .zip(&full)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            assert!(worst < 1e-5, "blend {blend}: differs by {worst} m");
        }
    }

    /// The penetration figure equals the one from the f64 hand meshes (the preview's posing) and
    /// every vertex looked up in the grid, on a two-hand grasp of a box over a few frames.
    #[test]
    fn max_penetration_matches_the_f64_meshes_and_full_lookup() {
        use crate::motion::{HandTrack, Motion, ObjectTrack};
        use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};
        let (right, left) = (
            crate::hand::builtin::builtin(Side::Right),
            crate::hand::builtin::builtin(Side::Left),
        );
        let mesh = crate::geometry::tube::slab(
            Vector3::new(-0.05, 0.0, 0.0),
            Vector3::new(0.05, 0.0, 0.0),
            0.05,
            0.05,
            Vector3::z(),
            4,
        );
        let grid = super::super::sdf::SdfGrid::build(&mesh, 0.004, 0.02).unwrap();
        let frames = 4;
        let track = |side, y: f64| HandTrack {
            side,
            rotations: (0..frames)
                .map(|f| {
                    std::array::from_fn(|j| {
                        Rotation3::from_euler_angles(0.05 * f as f64, 0.1 * (j % 3) as f64, 0.0)
                    })
                })
                .collect(),
            wrist: (0..frames)
                .map(|f| Vector3::new(0.0, y, 0.004 * f as f64))
                .collect(),
            betas: [0.0; crate::motion::BETAS],
        };
        let m = Motion {
            fps: 30.0,
            hands: vec![track(Side::Right, 0.0), track(Side::Left, 0.15)],
            object: Some(ObjectTrack {
                parts: vec![
                    (0..frames)
                        .map(|f| {
                            Isometry3::from_parts(
                                Translation3::new(0.05, 0.06 + 0.003 * f as f64, 0.0),
                                UnitQuaternion::from_euler_angles(0.0, 0.0, 0.1),
                            )
                        })
                        .collect(),
                ],
            }),
        };
        let fast = max_penetration(&m, std::slice::from_ref(&grid), &right, &left).unwrap();
        let meshes = crate::render::preview::hand_meshes(&m, None, &right, &left).unwrap();
        let mut full: f64 = 0.0;
        for (f, hands) in meshes.iter().enumerate() {
            let inv = m.object.as_ref().unwrap().parts[0][f].inverse();
            for v in hands.iter().flat_map(|h| &h.vertices) {
                full = full.max(-grid.signed_distance(&(inv * nalgebra::Point3::from(*v)).coords));
            }
        }
        assert!(full > 0.005, "the hands penetrate ({full} m)");
        assert!((fast - full).abs() < 1e-5, "{fast} vs {full} m");
    }
}
