//! The hand model: MANO (Romero et al., SIGGRAPH Asia 2017) and a built-in stand-in with the same API.
//!
//! [`HandModel::forward`] maps 16 joint rotations (MANO order), 10 shape coefficients and a translation
//! to 778 (MANO) or ~700 (built-in) vertices and 21 joints in OpenPose order, batched and differentiable
//! in candle: shape blend shapes, pose blend shapes, joint regression, then linear blend skinning, as in
//! the reference `smplx`/`manopth` layers. Output is in metres, in the frame the translation is given in
//! (the hand's canonical frame moved by the global rotation about the wrist joint, then by `trans`).
//!
//! The official MANO files are licence-restricted; [`mano::load`] reads a user's own copy, and
//! [`builtin::builtin`] provides a procedural hand so that everything runs without one.

pub mod builtin;
pub mod fake_mano;
pub mod mano;
pub mod model_id;
pub mod pair;
pub mod pickle;
mod pickle_vm;

use crate::motion::rotation::{axis_angle_to_matrix, eye_like};
use crate::motion::{BETAS, HAND_JOINTS, Side};
use candle_core::{D, DType, Device, IndexOp, Result, Tensor};
use std::ops::Range;
use std::path::PathBuf;

/// MANO parent of each joint (joint 0, the wrist, is the root).
pub const PARENTS: [usize; HAND_JOINTS] = [0, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14];

/// MANO joint names in MANO order.
pub const JOINT_NAMES: [&str; HAND_JOINTS] = [
    "wrist", "index1", "index2", "index3", "middle1", "middle2", "middle3", "pinky1", "pinky2",
    "pinky3", "ring1", "ring2", "ring3", "thumb1", "thumb2", "thumb3",
];

/// The 21 OpenPose joints as indices into `[16 MANO joints, 5 tips (thumb, index, middle, ring, pinky)]`.
pub const OPENPOSE_ORDER: [usize; 21] = [
    0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20,
];

/// Fingertip vertex ids of the official right MANO mesh (thumb, index, middle, ring, pinky).
pub const MANO_TIPS_RIGHT: [usize; 5] = [745, 317, 444, 556, 673];
/// Fingertip vertex ids of the official left MANO mesh.
pub const MANO_TIPS_LEFT: [usize; 5] = [745, 317, 445, 556, 673];

/// Where a hand model came from.
#[derive(Clone, Debug, PartialEq)]
pub enum HandSource {
    /// The procedural hand of [`builtin`] (an approximation of MANO).
    BuiltIn,
    /// A MANO model file.
    Mano(PathBuf),
}

/// A MANO-style hand model: template, blend shapes, joint regressor, skinning weights and mesh.
#[derive(Clone, Debug)]
pub struct HandModel {
    /// Left or right.
    pub side: Side,
    /// Origin of the model.
    pub source: HandSource,
    /// Rest-pose vertices `(V, 3)`, metres.
    pub v_template: Tensor,
    /// Shape blend shapes, `(10, V * 3)`: row b is the vertex offset per unit of beta b.
    pub shapedirs: Tensor,
    /// Pose blend shapes `(135, V * 3)` over the flattened `(R - I)` of the 15 finger joints, if any.
    pub posedirs: Option<Tensor>,
    /// Joint regressor `(16, V)`.
    pub j_regressor: Tensor,
    /// Skinning weights `(V, 16)`.
    pub weights: Tensor,
    /// Triangles (outward-facing, counter-clockwise).
    pub faces: Vec<[u32; 3]>,
    /// Face ranges of the closed parts the mesh is made of (one range for a single-surface mesh).
    pub components: Vec<Range<usize>>,
    /// Fingertip vertex ids (thumb, index, middle, ring, pinky).
    pub tips: [usize; 5],
    /// MANO `hands_mean`: the mean finger pose (45 axis-angle values).
    pub hands_mean: Vec<f64>,
    /// When false, `hands_mean` is added to the finger axis-angles in [`HandModel::forward_axis_angle`].
    /// HOI4D and H2O use true (the default).
    pub flat_hand_mean: bool,
}

/// Result of a forward pass.
#[derive(Clone, Debug)]
pub struct HandOutput {
    /// Posed vertices `(B, V, 3)`, metres.
    pub vertices: Tensor,
    /// Posed joints in OpenPose order `(B, 21, 3)`, metres.
    pub joints: Tensor,
    /// Posed MANO joints `(B, 16, 3)`, metres.
    pub mano_joints: Tensor,
}

impl HandModel {
    /// Number of vertices V.
    pub fn num_vertices(&self) -> usize {
        self.v_template.dim(0).unwrap_or(0)
    }

    /// The dtype of the model's tensors.
    pub fn dtype(&self) -> DType {
        self.v_template.dtype()
    }

    /// A copy with every tensor converted to `dtype` on `device`.
    pub fn to(&self, dtype: DType, device: &Device) -> Result<HandModel> {
        let c = |t: &Tensor| t.to_device(device)?.to_dtype(dtype);
        Ok(HandModel {
            v_template: c(&self.v_template)?,
            shapedirs: c(&self.shapedirs)?,
            posedirs: self.posedirs.as_ref().map(c).transpose()?,
            j_regressor: c(&self.j_regressor)?,
            weights: c(&self.weights)?,
            ..self.clone()
        })
    }

    /// A short human-readable description, for logs.
    pub fn describe(&self) -> String {
        match &self.source {
            HandSource::BuiltIn => format!(
                "built-in {} hand ({} vertices, an approximation of MANO)",
                self.side,
                self.num_vertices()
            ),
            HandSource::Mano(p) => format!("MANO {} hand from {}", self.side, p.display()),
        }
    }

    /// Rest-pose vertices `(B, V, 3)` for shape coefficients `betas` `(B, 10)`.
    pub fn shaped_vertices(&self, betas: &Tensor) -> Result<Tensor> {
        let b = betas.dim(0)?;
        let v = self.num_vertices();
        let offsets = betas.matmul(&self.shapedirs)?.reshape((b, v, 3))?;
        self.v_template.unsqueeze(0)?.broadcast_add(&offsets)
    }

    /// Rest-pose MANO joints `(B, 16, 3)` for `betas` `(B, 10)`. Joint 0 is the wrist: a hand posed with
    /// translation `trans` has its wrist at `rest_joints[0] + trans`.
    pub fn rest_joints(&self, betas: &Tensor) -> Result<Tensor> {
        self.j_regressor
            .broadcast_matmul(&self.shaped_vertices(betas)?)
    }

    /// The translation `(N, 3)` that puts the wrist joint of a hand of shape `betas` `(1, 10)` at
    /// `wrist` `(N, 3)`.
    pub fn wrist_translation(&self, betas: &Tensor, wrist: &Tensor) -> Result<Tensor> {
        let j0 = self.rest_joints(betas)?.narrow(1, 0, 1)?.squeeze(1)?;
        wrist.broadcast_sub(&j0)
    }

    /// Forward pass from axis-angle pose `(B, 48)` (global rotation, then 15 finger joints), as MANO's
    /// `pose` parameter; `hands_mean` is added to the fingers unless `flat_hand_mean`.
    pub fn forward_axis_angle(
        &self,
        pose: &Tensor,
        betas: &Tensor,
        trans: &Tensor,
    ) -> Result<HandOutput> {
        let b = pose.dim(0)?;
        let pose = if self.flat_hand_mean {
            pose.clone()
        } else {
            let mut mean = vec![0.0; 3];
            mean.extend(&self.hands_mean);
            let mean = Tensor::new(mean.as_slice(), pose.device())?.to_dtype(pose.dtype())?;
            pose.broadcast_add(&mean)?
        };
        let rot = axis_angle_to_matrix(&pose.reshape((b, HAND_JOINTS, 3))?)?;
        self.forward(&rot, betas, trans)
    }

    /// Forward pass from local joint rotation matrices `(B, 16, 3, 3)` (MANO order), `betas` `(B, 10)`
    /// and translation `trans` `(B, 3)`. Differentiable in all three inputs.
    pub fn forward(&self, rot: &Tensor, betas: &Tensor, trans: &Tensor) -> Result<HandOutput> {
        let v_shaped = self.shaped_vertices(betas)?;
        let joints = self.j_regressor.broadcast_matmul(&v_shaped)?; // (B, 16, 3)
        let v_posed = self.pose_blend(rot, v_shaped, None)?;
        let (a, g_pos) = self.chain(rot, &joints)?;
        let vertices = skin(&a, &v_posed, &self.weights, trans)?;
        let mano_joints = g_pos.broadcast_add(&trans.unsqueeze(1)?)?;
        let tip_ids = Tensor::new(&self.tips.map(|x| x as u32), rot.device())?;
        let tips = vertices.index_select(&tip_ids, 1)?;
        let all = Tensor::cat(&[&mano_joints, &tips], 1)?;
        let order = Tensor::new(&OPENPOSE_ORDER.map(|x| x as u32), rot.device())?;
        let joints21 = all.index_select(&order, 1)?;
        Ok(HandOutput {
            vertices,
            joints: joints21,
            mano_joints,
        })
    }

    /// The posed positions `(B, N, 3)` of only the vertices `ids` (N indices), as [`HandModel::forward`]
    /// computes them: the same chain, skinning just those rows (guidance differentiates only the
    /// vertices that penetrate).
    pub fn forward_vertices(
        &self,
        rot: &Tensor,
        betas: &Tensor,
        trans: &Tensor,
        ids: &Tensor,
    ) -> Result<Tensor> {
        let v_shaped = self.shaped_vertices(betas)?;
        let joints = self.j_regressor.broadcast_matmul(&v_shaped)?;
        let v_posed = self.pose_blend(rot, v_shaped.index_select(ids, 1)?, Some(ids))?;
        let (a, _) = self.chain(rot, &joints)?;
        skin(&a, &v_posed, &self.weights.index_select(ids, 0)?, trans)
    }

    /// Adds the pose blend shapes (MANO's (R - I) of the 15 finger joints) to shaped vertices
    /// `(B, N, 3)`, which are the vertices `ids` when given.
    fn pose_blend(&self, rot: &Tensor, v_shaped: Tensor, ids: Option<&Tensor>) -> Result<Tensor> {
        let Some(pd) = &self.posedirs else {
            return Ok(v_shaped);
        };
        let (b, n) = (rot.dim(0)?, v_shaped.dim(1)?);
        let pd = match ids {
            Some(ids) => pd
                .reshape(((HAND_JOINTS - 1) * 9, self.num_vertices(), 3))?
                .index_select(ids, 1)?
                .reshape(((HAND_JOINTS - 1) * 9, n * 3))?,
            None => pd.clone(),
        };
        let fingers = rot.narrow(1, 1, HAND_JOINTS - 1)?;
        let feat = (&fingers - eye_like(&fingers)?)?.reshape((b, (HAND_JOINTS - 1) * 9))?;
        v_shaped + feat.matmul(&pd)?.reshape((b, n, 3))?
    }

    /// The kinematic chain: per joint the skinning transform `x -> G_rot x + (G_pos - G_rot J_rest)`
    /// as 12 values `(B, 16, 12)`, and the global joint positions `(B, 16, 3)`.
    fn chain(&self, rot: &Tensor, joints: &Tensor) -> Result<(Tensor, Tensor)> {
        let b = rot.dim(0)?;
        let mut g_rot: Vec<Tensor> = Vec::with_capacity(HAND_JOINTS);
        let mut g_pos: Vec<Tensor> = Vec::with_capacity(HAND_JOINTS);
        for j in 0..HAND_JOINTS {
            let r = rot.i((.., j))?;
            let jp = joints.i((.., j))?;
            if j == 0 {
                g_rot.push(r);
                g_pos.push(jp);
            } else {
                let p = PARENTS[j];
                let rel = (jp - joints.i((.., p))?)?.unsqueeze(2)?;
                g_pos.push((g_rot[p].matmul(&rel)?.squeeze(2)? + &g_pos[p])?);
                g_rot.push(g_rot[p].matmul(&r)?);
            }
        }
        // stack along dim 1 yields a strided layout that matmul refuses for B > 1.
        let g_rot = Tensor::stack(&g_rot, 1)?.contiguous()?; // (B, 16, 3, 3)
        let g_pos = Tensor::stack(&g_pos, 1)?.contiguous()?; // (B, 16, 3)
        let moved_rest = g_rot.matmul(&joints.unsqueeze(3)?)?.squeeze(3)?;
        let a_t = (&g_pos - moved_rest)?;
        Ok((
            Tensor::cat(&[g_rot.reshape((b, HAND_JOINTS, 9))?, a_t], 2)?,
            g_pos,
        ))
    }

    /// Checks the shapes and index ranges of every field; `what` names the source in errors.
    pub fn validate(&self, what: &str) -> std::result::Result<(), String> {
        let v = self.num_vertices();
        let expect = |name: &str, t: &Tensor, dims: &[usize]| -> std::result::Result<(), String> {
            if t.dims() != dims {
                return Err(format!(
                    "{what}: field '{name}' has shape {:?}, expected {dims:?}",
                    t.dims()
                ));
            }
            Ok(())
        };
        if self.v_template.rank() != 2 || self.v_template.dim(1).ok() != Some(3) || v == 0 {
            return Err(format!(
                "{what}: field 'v_template' has shape {:?}, expected (V, 3)",
                self.v_template.dims()
            ));
        }
        expect("shapedirs", &self.shapedirs, &[BETAS, v * 3])?;
        if let Some(p) = &self.posedirs {
            expect("posedirs", p, &[(HAND_JOINTS - 1) * 9, v * 3])?;
        }
        expect("J_regressor", &self.j_regressor, &[HAND_JOINTS, v])?;
        expect("weights", &self.weights, &[v, HAND_JOINTS])?;
        if let Some(f) = self.faces.iter().flatten().find(|&&i| i as usize >= v) {
            return Err(format!(
                "{what}: field 'f' refers to vertex {f} but there are {v} vertices"
            ));
        }
        if let Some(t) = self.tips.iter().find(|&&t| t >= v) {
            return Err(format!(
                "{what}: fingertip vertex {t} is out of range for {v} vertices"
            ));
        }
        if self.hands_mean.len() != 45 {
            return Err(format!(
                "{what}: field 'hands_mean' has {} values, expected 45",
                self.hands_mean.len()
            ));
        }
        let finite = |name: &str, t: &Tensor| -> std::result::Result<(), String> {
            let s = t
                .to_dtype(DType::F64)
                .and_then(|t| t.abs()?.sum_all()?.to_scalar::<f64>())
                .map_err(|e| e.to_string())?;
            if !s.is_finite() {
                return Err(format!(
                    "{what}: field '{name}' contains NaN or infinite values"
                ));
            }
            Ok(())
        };
        finite("v_template", &self.v_template)?;
        finite("shapedirs", &self.shapedirs)?;
        finite("J_regressor", &self.j_regressor)?;
        finite("weights", &self.weights)?;
        if let Some(p) = &self.posedirs {
            finite("posedirs", p)?;
        }
        Ok(())
    }
}

impl HandModel {
    /// Poses the hand along a [`crate::motion::HandTrack`] (rotations, wrist positions, betas) at
    /// the given frames (all when None), in f64; the output is in the track's frame.
    pub fn forward_track(
        &self,
        h: &crate::motion::HandTrack,
        frames: Option<&[usize]>,
    ) -> Result<HandOutput> {
        let (m, rot, betas, trans) = self.track_inputs(h, frames)?;
        m.forward(&rot, &betas, &trans)
    }

    /// The 21 OpenPose-order joints `[frame][joint]` of [`HandModel::forward_track`] (all frames),
    /// computed in plain f64 without skinning every vertex: the kinematic chain per frame and the
    /// five fingertip vertices only (the answer's JSON needs just these).
    pub fn forward_track_joints(&self, h: &crate::motion::HandTrack) -> Result<Vec<Vec<[f64; 3]>>> {
        use nalgebra::{Matrix3, Vector3};
        let m = self.to(DType::F64, &Device::Cpu)?;
        let betas = Tensor::from_slice(&h.betas, (1, BETAS), &Device::Cpu)?;
        let v_shaped = m.shaped_vertices(&betas)?.squeeze(0)?; // (V, 3)
        let j: Vec<f64> = m.rest_joints(&betas)?.flatten_all()?.to_vec1()?;
        let rest: Vec<Vector3<f64>> = j.chunks_exact(3).map(Vector3::from_column_slice).collect();
        let ids = Tensor::new(&m.tips.map(|x| x as u32), &Device::Cpu)?;
        let tip_rest: Vec<f64> = v_shaped.index_select(&ids, 0)?.flatten_all()?.to_vec1()?;
        let tip_w: Vec<f64> = m.weights.index_select(&ids, 0)?.flatten_all()?.to_vec1()?;
        // Pose blend shapes of the tips: (135, 5 * 3).
        let nf = (HAND_JOINTS - 1) * 9;
        let tip_pd: Option<Vec<f64>> = match &m.posedirs {
            Some(pd) => Some(
                pd.reshape((nf, m.num_vertices(), 3))?
                    .index_select(&ids, 1)?
                    .flatten_all()?
                    .to_vec1()?,
            ),
            None => None,
        };
        let mut out = Vec::with_capacity(h.wrist.len());
        for (rots, wrist) in h.rotations.iter().zip(&h.wrist) {
            let trans = wrist - rest[0];
            let mut g_rot = [Matrix3::<f64>::identity(); HAND_JOINTS];
            let mut g_pos = [Vector3::<f64>::zeros(); HAND_JOINTS];
            for k in 0..HAND_JOINTS {
                let r = *rots[k].matrix();
                if k == 0 {
                    g_rot[0] = r;
                    g_pos[0] = rest[0];
                } else {
                    let p = PARENTS[k];
                    g_pos[k] = g_rot[p] * (rest[k] - rest[p]) + g_pos[p];
                    g_rot[k] = g_rot[p] * r;
                }
            }
            let mut all: Vec<[f64; 3]> = g_pos.iter().map(|p| (p + trans).into()).collect();
            for t in 0..5 {
                let mut v = Vector3::from_column_slice(&tip_rest[t * 3..t * 3 + 3]);
                if let Some(pd) = &tip_pd {
                    for (k, r) in rots.iter().enumerate().skip(1) {
                        let r = r.matrix() - Matrix3::identity();
                        for i in 0..9 {
                            let f = r[(i / 3, i % 3)];
                            let row = ((k - 1) * 9 + i) * 15 + t * 3;
                            v += Vector3::from_column_slice(&pd[row..row + 3]) * f;
                        }
                    }
                }
                let mut acc = trans;
                for k in 0..HAND_JOINTS {
                    let w = tip_w[t * HAND_JOINTS + k];
                    if w != 0.0 {
                        acc += (g_rot[k] * (v - rest[k]) + g_pos[k]) * w;
                    }
                }
                all.push(acc.into());
            }
            out.push(OPENPOSE_ORDER.iter().map(|&i| all[i]).collect());
        }
        Ok(out)
    }

    /// [`HandModel::forward_track`]'s f64 model and inputs: rotations `(B, 16, 3, 3)`, betas
    /// `(B, 10)` and the translation `(B, 3)` that puts the wrist joint at the track's wrist.
    fn track_inputs(
        &self,
        h: &crate::motion::HandTrack,
        frames: Option<&[usize]>,
    ) -> Result<(HandModel, Tensor, Tensor, Tensor)> {
        let all: Vec<usize> = (0..h.wrist.len()).collect();
        let frames = frames.unwrap_or(&all);
        let m = self.to(DType::F64, &Device::Cpu)?;
        let b = frames.len();
        let betas = Tensor::from_slice(&h.betas, (1, BETAS), &Device::Cpu)?;
        let j0: Vec<f64> = m.rest_joints(&betas)?.flatten_all()?.to_vec1()?;
        let mut rot = Vec::with_capacity(b * HAND_JOINTS * 9);
        let mut trans = Vec::with_capacity(b * 3);
        for &f in frames {
            for r in &h.rotations[f] {
                rot.extend(r.matrix().transpose().iter().copied()); // row-major
            }
            trans.extend((0..3).map(|k| h.wrist[f][k] - j0[k]));
        }
        Ok((
            m,
            Tensor::from_vec(rot, (b, HAND_JOINTS, 3, 3), &Device::Cpu)?,
            betas.repeat((b, 1))?,
            Tensor::from_vec(trans, (b, 3), &Device::Cpu)?,
        ))
    }
}

/// Loads the hand model a user configured: MANO from `mano` when given, else the built-in hand.
pub fn load_hand(mano: Option<&std::path::Path>, side: Side) -> anyhow::Result<HandModel> {
    match mano {
        Some(p) => Ok(mano::load(p, side, true)?),
        None => {
            tracing::info!(
                "no MANO file configured: using the built-in {side} hand (an approximation of MANO)"
            );
            Ok(builtin::builtin(side))
        }
    }
}

/// Linear blend skinning: per-joint transforms `a` `(B, 16, 12)`, posed rest vertices `(B, N, 3)`,
/// their weights `(N, 16)`, then the translation `(B, 3)`.
fn skin(a: &Tensor, v_posed: &Tensor, weights: &Tensor, trans: &Tensor) -> Result<Tensor> {
    let (b, n) = (v_posed.dim(0)?, v_posed.dim(1)?);
    let t = weights.broadcast_matmul(a)?; // (B, N, 12)
    let t_rot = t.narrow(2, 0, 9)?.reshape((b, n, 3, 3))?;
    let t_tr = t.narrow(2, 9, 3)?;
    let skinned = t_rot
        .broadcast_mul(&v_posed.unsqueeze(2)?)?
        .sum(D::Minus1)?;
    (skinned + t_tr)?.broadcast_add(&trans.unsqueeze(1)?)
}

#[cfg(test)]
mod tests;
