//! Text2HOI's second stage around its network ([`crate::denoiser::refiner`]): the hand-object
//! geometry of a first-stage sample as the refiner's input (`proc_refiner_input`), the refined
//! sample, and the refiner's losses (`Refiner.get_loss`: L2 to the truth, penetration, joint
//! contact).
//!
//! Everything is in the sample's normalised wrist frame (metres; the origin at the right wrist's
//! first-frame position). Object parts are stored relative to the right wrist, as the packed
//! layout keeps them; the object's points are posed by the first-stage sample and stay fixed
//! (the refiner moves only the hands, as Text2HOI's does).

use super::SightModel;
use crate::denoiser::text2hoi::{POINT_DIM, POINTS};
use crate::motion::pack::SLOT;
use crate::motion::{BETAS, HAND_JOINTS, Side};
use anyhow::{Result, anyhow, bail};
use candle_core::{DType, Tensor};

/// Joints per hand in the refiner's input (MANO's 16 and the 5 fingertips, OpenPose order).
pub const JOINTS: usize = 21;
/// A joint this close to the object (metres) is pulled onto it by the contact loss (Text2HOI:
/// `threshold = 0.02`).
pub const CONTACT_THRESHOLD: f32 = 0.02;
/// Loss weights (Text2HOI's `lambda_simple`, `lambda_penet`, `lambda_contact`).
pub const LAMBDAS: [f64; 3] = [1.0, 1.0, 5.0];

/// Input values per hand token for a hand of `hand` pose values: the pose, 21 joints, their
/// per-axis attention to the nearest object point, the posed points' norms and the contact map.
pub fn input_width(hand: usize) -> usize {
    hand + 2 * JOINTS * 3 + 2 * POINTS
}

/// The geometry of first-stage rows `N = B * F`: per hand [left, right] its refiner input and
/// contact targets, and the posed object points.
pub struct Geometry {
    /// Per hand [left, right]: input `(B, F, input_width)`.
    pub inputs: [Tensor; 2],
    /// Per hand [left, right]: the nearest object point of each coarse joint `(N, 21, 3)`.
    pub targets: [Tensor; 2],
    /// Per hand [left, right]: 1 where the coarse joint is within [`CONTACT_THRESHOLD`] `(N, 21)`.
    pub near: [Vec<f32>; 2],
    /// Posed object points, `N * P * 3` values.
    pub points: Vec<f32>,
}

/// Which sides the layout's hand slots hold, in the refiner's token order [left, right].
const SIDES: [Side; 2] = [Side::Left, Side::Right];

impl SightModel {
    /// The hands the refiner poses: those set by [`SightModel::set_hands`], else the built-in
    /// pair when the model was trained on it.
    pub fn refiner_hands(&self) -> Result<&crate::hand::pair::HandPair> {
        if let Some(h) = self.hands.get() {
            return Ok(h);
        }
        if self.cfg.hand_model() != crate::hand::model_id::HandModelId::Builtin {
            bail!(
                "this Text2HOI model was trained on {}; its refiner needs those hands (--mano)",
                self.cfg.hand_model()
            );
        }
        let pair = crate::hand::pair::HandPair::builtin().to(DType::F32)?;
        Ok(self.hands.get_or_init(|| pair))
    }

    /// Sets the hands the refiner poses (the model's own hand model, from `--mano`).
    pub fn set_hands(&self, hands: &crate::hand::pair::HandPair) -> Result<()> {
        hands.require("the refiner's hands", &self.cfg.hand_model())?;
        let _ = self.hands.set(hands.to(DType::F32)?);
        Ok(())
    }

    fn betas_tensor(&self, n: usize) -> Result<Tensor> {
        let b: Vec<f32> = self.cfg.betas.iter().map(|&b| b as f32).collect();
        Ok(Tensor::from_vec(b, (1, BETAS), &self.device)?.repeat((n, 1))?)
    }

    /// Posed hand `side` of de-standardised rows `raw` `(N, J, 9)`: vertices `(N, V, 3)` and
    /// joints `(N, 21, 3)`, differentiable in `raw`.
    fn posed_hand(&self, raw: &Tensor, side: Side) -> Result<(Tensor, Tensor)> {
        let n = raw.dim(0)?;
        let model = self.refiner_hands()?.side(side);
        let (rot, wrist) = self.cfg.layout.hand_rows(raw, side)?;
        let trans = model.wrist_translation(&self.betas_tensor(1)?, &wrist)?;
        let out = model.forward(&rot, &self.betas_tensor(n)?, &trans)?;
        Ok((out.vertices, out.joints))
    }

    /// De-standardised rows `(N, J, 9)` of standardised `x` `(B, F, feats)`.
    fn raw_rows(&self, x: &Tensor) -> Result<Tensor> {
        let (b, f, feats) = x.dims3()?;
        Ok(self
            .stats
            .invert_tensor(&x.reshape((b * f, feats))?)?
            .reshape((b * f, self.cfg.layout.joints(), SLOT))?)
    }

    /// Per object part, its pose (R `(N, 3, 3)`, t `(N, 3)`) in the frame of raw rows `(N, J, 9)`.
    fn object_poses(&self, raw: &Tensor) -> Result<Vec<(Tensor, Tensor)>> {
        Ok(self
            .cfg
            .layout
            .part_poses(raw, self.cfg.layout.object_parts)?)
    }

    /// `refined` `(B, F, feats)` (standardised) with its object slots re-expressed relative to
    /// its own right wrist so that the object keeps the pose it has in `coarse`: the refiner
    /// moves the hands, not the object.
    fn keep_object(&self, coarse: &Tensor, refined: &Tensor) -> Result<Tensor> {
        let (b, f, feats) = refined.dims3()?;
        let poses = self.object_poses(&self.raw_rows(coarse)?)?;
        let raw = self.raw_rows(refined)?;
        let (rot, wrist) = self.cfg.layout.hand_rows(&raw, Side::Right)?;
        let r_w = rot.narrow(1, 0, 1)?.squeeze(1)?;
        let r_t = r_w.t()?.contiguous()?;
        let layout = &self.cfg.layout;
        let mut slots: Vec<Tensor> = (0..layout.joints())
            .map(|j| raw.narrow(1, j, 1))
            .collect::<candle_core::Result<_>>()?;
        for (p, (r_o, t_o)) in poses.iter().enumerate() {
            let r_rel = r_t.matmul(r_o)?;
            let t_rel = r_t.matmul(&(t_o - &wrist)?.unsqueeze(2)?)?.squeeze(2)?;
            let slot = Tensor::cat(
                &[crate::motion::rotation::matrix_to_rot6d(&r_rel)?, t_rel],
                1,
            )?;
            slots[layout.part_slot(p).expect("p < parts")] = slot.unsqueeze(1)?;
        }
        let raw = Tensor::cat(&slots, 1)?.reshape((b * f, feats))?;
        Ok(self.stats.apply_tensor(&raw)?.reshape((b, f, feats))?)
    }

    /// The object's points `(B, P, 4)` posed by de-standardised rows `raw` `(B * F, J, 9)`:
    /// `B * F * P * 3` values.
    fn posed_points(&self, raw: &Tensor, points: &Tensor) -> Result<Vec<f32>> {
        let n = raw.dim(0)?;
        let f = n / points.dim(0)?;
        let poses: Vec<(Vec<f32>, Vec<f32>)> = self
            .object_poses(raw)?
            .iter()
            .map(|(r, t)| {
                Ok((
                    r.flatten_all()?.to_vec1::<f32>()?,
                    t.flatten_all()?.to_vec1::<f32>()?,
                ))
            })
            .collect::<Result<_>>()?;
        let pts: Vec<f32> = points.flatten_all()?.to_vec1()?;
        let np = points.dim(1)?;
        let mut out = Vec::with_capacity(n * np * 3);
        for row in 0..n {
            let bi = row / f;
            for k in 0..np {
                let q = &pts[(bi * np + k) * POINT_DIM..(bi * np + k + 1) * POINT_DIM];
                let part = (q[3].max(0.0) as usize).min(poses.len().saturating_sub(1));
                let (r, t) = (
                    &poses[part].0[row * 9..row * 9 + 9],
                    &poses[part].1[row * 3..],
                );
                for i in 0..3 {
                    out.push(r[i * 3] * q[0] + r[i * 3 + 1] * q[1] + r[i * 3 + 2] * q[2] + t[i]);
                }
            }
        }
        Ok(out)
    }

    /// The refiner's inputs and contact targets for first-stage samples `x` `(B, F, feats)`
    /// (standardised), object points `(B, P, 4)` and contact maps `(B, P)`.
    pub fn refiner_geometry(
        &self,
        x: &Tensor,
        points: &Tensor,
        contact: &Tensor,
    ) -> Result<Geometry> {
        let (b, f, feats) = x.dims3()?;
        let (n, np) = (b * f, points.dim(1)?);
        if np != POINTS || contact.dims() != [b, np] {
            bail!(
                "refiner: {np} object points and a contact map of shape {:?} for {b} samples; Text2HOI takes {POINTS}",
                contact.dims()
            );
        }
        let x = x.detach();
        let raw = self.raw_rows(&x)?;
        let posed = self.posed_points(&raw, points)?;
        let norms: Vec<f32> = posed
            .chunks(3)
            .map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt())
            .collect();
        let map: Vec<f32> = contact.flatten_all()?.to_vec1()?;
        let rows = x.reshape((n, feats))?;
        let hand_w = HAND_JOINTS * SLOT;
        let mut inputs = Vec::new();
        let mut targets = Vec::new();
        let mut nears = Vec::new();
        for side in SIDES {
            let (_, joints) = self.posed_hand(&raw, side)?;
            let joints: Vec<f32> = joints.flatten_all()?.to_vec1()?;
            let s = self.cfg.layout.hand_slot(side).expect("posed above") * SLOT;
            let pose: Vec<f32> = rows.narrow(1, s, hand_w)?.flatten_all()?.to_vec1()?;
            let width = input_width(hand_w);
            let mut input = Vec::with_capacity(n * width);
            let mut target = Vec::with_capacity(n * JOINTS * 3);
            let mut near = Vec::with_capacity(n * JOINTS);
            for row in 0..n {
                let pts = &posed[row * np * 3..(row + 1) * np * 3];
                let js = &joints[row * JOINTS * 3..(row + 1) * JOINTS * 3];
                input.extend_from_slice(&pose[row * hand_w..(row + 1) * hand_w]);
                input.extend_from_slice(js);
                let mut attn = Vec::with_capacity(JOINTS * 3);
                for j in js.chunks(3) {
                    let (k, d2) = nearest(j, pts);
                    let q = &pts[k * 3..k * 3 + 3];
                    // exp(-50 x the squared per-axis distance), as `proc_refiner_input`.
                    attn.extend((0..3).map(|i| (-50.0 * (j[i] - q[i]).powi(2)).exp()));
                    target.extend_from_slice(q);
                    near.push((d2.sqrt() < CONTACT_THRESHOLD) as u8 as f32);
                }
                input.extend(attn);
                input.extend_from_slice(&norms[row * np..(row + 1) * np]);
                input.extend_from_slice(&map[(row / f) * np..(row / f + 1) * np]);
            }
            inputs.push(Tensor::from_vec(input, (b, f, width), &self.device)?);
            targets.push(Tensor::from_vec(target, (n, JOINTS, 3), &self.device)?);
            nears.push(near);
        }
        let [il, ir]: [Tensor; 2] = inputs.try_into().expect("two sides");
        let [tl, tr]: [Tensor; 2] = targets.try_into().expect("two sides");
        let [nl, nr]: [Vec<f32>; 2] = nears.try_into().expect("two sides");
        Ok(Geometry {
            inputs: [il, ir],
            targets: [tl, tr],
            near: [nl, nr],
            points: posed,
        })
    }

    /// First-stage samples `x` `(B, F, feats)` with the refiner's offsets added to the hands'
    /// slots (standardised), given their geometry and hand masks `[left, right]` `(B, F)`.
    pub fn refined(
        &self,
        x: &Tensor,
        geo: &Geometry,
        masks: &[Tensor; 2],
        train: bool,
    ) -> Result<Tensor> {
        let refiner = self
            .refiner
            .as_ref()
            .ok_or_else(|| anyhow!("this model has no refiner"))?;
        let (off_l, off_r) =
            refiner.forward(&geo.inputs[0], &geo.inputs[1], &masks[0], &masks[1], train)?;
        let hand_w = HAND_JOINTS * SLOT;
        let mut out = x.detach();
        for (side, off) in [(Side::Left, off_l), (Side::Right, off_r)] {
            let s = self.cfg.layout.hand_slot(side).expect("posed") * SLOT;
            let feats = out.dim(2)?;
            let hand = (out.narrow(2, s, hand_w)? + off)?;
            let mut parts = Vec::new();
            if s > 0 {
                parts.push(out.narrow(2, 0, s)?);
            }
            parts.push(hand);
            if s + hand_w < feats {
                parts.push(out.narrow(2, s + hand_w, feats - s - hand_w)?);
            }
            out = Tensor::cat(&parts, 2)?;
        }
        Ok(out)
    }

    /// Refines first-stage samples `x` `(K, F, feats)` (standardised) of objects `points`
    /// `(K, P, 4)` with contact maps `(K, P)`; `left[i]` says whether sample i has a left hand.
    pub fn refine(
        &self,
        x: &Tensor,
        points: &Tensor,
        contact: &Tensor,
        left: &[bool],
    ) -> Result<Tensor> {
        let (k, f, _) = x.dims3()?;
        let geo = self.refiner_geometry(x, points, contact)?;
        let l: Vec<f32> = left
            .iter()
            .flat_map(|&l| std::iter::repeat_n(l as u8 as f32, f))
            .collect();
        let masks = [
            Tensor::from_vec(l, (k, f), &self.device)?,
            Tensor::ones((k, f), DType::F32, &self.device)?,
        ];
        let refined = self.refined(x, &geo, &masks, false)?.detach();
        self.keep_object(x, &refined)
    }

    /// The refiner's losses `[simple, penetration, contact]` for refined rows `refined`
    /// `(B, F, feats)` against the truth `x0` with its mask `(B, F, feats)`, given the coarse
    /// rows' geometry and per-hand validity `[left, right]` (`N` values, hand and object
    /// present).
    pub fn refiner_losses(
        &self,
        refined: &Tensor,
        x0: &Tensor,
        mask: &Tensor,
        geo: &Geometry,
        valid: &[Vec<f32>; 2],
    ) -> Result<[Tensor; 3]> {
        let (b, f, _) = refined.dims3()?;
        let n = b * f;
        let hand_w = HAND_JOINTS * SLOT;
        let dev = &self.device;
        let mut simple = Tensor::zeros((), DType::F32, dev)?;
        let mut pen = Tensor::zeros((), DType::F32, dev)?;
        let mut cont = Tensor::zeros((), DType::F32, dev)?;
        let raw = self.raw_rows(refined)?;
        let np = POINTS;
        for (h, side) in SIDES.into_iter().enumerate() {
            let s = self.cfg.layout.hand_slot(side).expect("posed") * SLOT;
            let m = mask.narrow(2, s, hand_w)?;
            // On raw values (6D rotations, metres), as Text2HOI's L2 is on raw MANO parameters:
            // on standardised ones it would outweigh the penetration and contact terms 100-fold.
            let std = Tensor::from_slice(&self.stats.std[s..s + hand_w], (1, 1, hand_w), dev)?;
            let d =
                (refined.narrow(2, s, hand_w)? - x0.narrow(2, s, hand_w)?)?.broadcast_mul(&std)?;
            let denom = m.sum_all()?.to_scalar::<f32>()?;
            if denom > 0.0 {
                simple = (simple + ((d.sqr()? * &m)?.sum_all()? / denom as f64)?)?;
            }
            if valid[h].iter().all(|&v| v == 0.0) {
                continue;
            }
            let (verts, joints) = self.posed_hand(&raw, side)?;
            // Penetration: object points inside the hand, at their distance to the nearest
            // hand vertex (`get_penet_hand_obj_loss`); the inside test uses the vertex normal.
            let v = verts.dim(1)?;
            let vv: Vec<f32> = verts.detach().flatten_all()?.to_vec1()?;
            let faces = &self.refiner_hands()?.side(side).faces;
            let (mut ids, mut pts) = (Vec::new(), Vec::new());
            for row in 0..n {
                if valid[h][row] == 0.0 {
                    continue;
                }
                let hv = &vv[row * v * 3..(row + 1) * v * 3];
                let normals = vertex_normals(hv, faces);
                for q in geo.points[row * np * 3..(row + 1) * np * 3].chunks(3) {
                    let (k, _) = nearest(q, hv);
                    let nk = &normals[k * 3..k * 3 + 3];
                    let dot: f32 = (0..3).map(|i| (q[i] - hv[k * 3 + i]) * nk[i]).sum();
                    if dot < 0.0 {
                        ids.push((row * v + k) as u32);
                        pts.extend_from_slice(q);
                    }
                }
            }
            if !ids.is_empty() {
                let m = ids.len();
                let hit = verts
                    .reshape((n * v, 3))?
                    .index_select(&Tensor::from_vec(ids, m, dev)?, 0)?;
                let d = (hit - Tensor::from_vec(pts, (m, 3), dev)?)?;
                let dist = (d.sqr()?.sum(1)? + 1e-12)?.sqrt()?;
                pen = (pen + dist.mean_all()?)?;
            }
            // Contact: joints that came within 2 cm pulled onto their nearest object point (L1).
            let w: Vec<f32> = geo.near[h]
                .iter()
                .enumerate()
                .map(|(i, &near)| near * valid[h][i / JOINTS])
                .collect();
            let total: f32 = w.iter().sum();
            if total > 0.0 {
                let w = Tensor::from_vec(w, (n, JOINTS, 1), dev)?;
                let l1 = (joints - &geo.targets[h])?.abs()?.broadcast_mul(&w)?;
                cont = (cont + (l1.sum_all()? / (3.0 * total as f64))?)?;
            }
        }
        Ok([simple, pen, cont])
    }
}

/// The index and squared distance of the point of `pts` (x, y, z triples) nearest to `q`.
fn nearest(q: &[f32], pts: &[f32]) -> (usize, f32) {
    let mut best = (0, f32::INFINITY);
    for (k, p) in pts.chunks_exact(3).enumerate() {
        let d = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
        if d < best.1 {
            best = (k, d);
        }
    }
    best
}

/// Area-weighted vertex normals (unit, or zero for an isolated vertex) of vertices `v` (x, y, z
/// triples) of a mesh with `faces` (outward, counter-clockwise).
fn vertex_normals(v: &[f32], faces: &[[u32; 3]]) -> Vec<f32> {
    let mut out = vec![0f32; v.len()];
    for f in faces {
        let p = |i: usize| {
            [
                v[f[i] as usize * 3],
                v[f[i] as usize * 3 + 1],
                v[f[i] as usize * 3 + 2],
            ]
        };
        let (a, b, c) = (p(0), p(1), p(2));
        let (e1, e2) = (
            [b[0] - a[0], b[1] - a[1], b[2] - a[2]],
            [c[0] - a[0], c[1] - a[1], c[2] - a[2]],
        );
        let nrm = [
            e1[1] * e2[2] - e1[2] * e2[1],
            e1[2] * e2[0] - e1[0] * e2[2],
            e1[0] * e2[1] - e1[1] * e2[0],
        ];
        for &i in f {
            for c in 0..3 {
                out[i as usize * 3 + c] += nrm[c];
            }
        }
    }
    for n in out.chunks_mut(3) {
        let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        if l > 0.0 {
            n.iter_mut().for_each(|x| *x /= l);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_and_normals_of_a_tetrahedron() {
        // A tetrahedron with outward faces: the normal at the apex points up and out.
        let v = [0f32, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        let faces = [[0u32, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]];
        let n = vertex_normals(&v, &faces);
        assert!(n[11] > 0.5, "apex normal {:?}", &n[9..12]);
        assert!(
            n[0] < 0.0 && n[1] < 0.0 && n[2] < 0.0,
            "origin normal {:?}",
            &n[0..3]
        );
        let (k, d2) = nearest(&[0.9, 0.1, 0.0], &v);
        assert_eq!(k, 1);
        assert!((d2 - 0.02).abs() < 1e-6, "{d2}");
    }
}
