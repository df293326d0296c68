//! The guidance's first pass: posing the hand for every row without autograd, in plain f32 with
//! sparse skinning weights, to find which hand vertices penetrate before anything is
//! differentiated. Computes exactly what [`HandModel::forward`] computes.

use crate::hand::{HandModel, PARENTS};
use crate::motion::HAND_JOINTS;
use candle_core::{DType, Result, Tensor};

type M3 = [f32; 9];

fn mul(a: &M3, b: &M3) -> M3 {
    let mut o = [0f32; 9];
    for r in 0..3 {
        for c in 0..3 {
            o[r * 3 + c] = a[r * 3] * b[c] + a[r * 3 + 1] * b[3 + c] + a[r * 3 + 2] * b[6 + c];
        }
    }
    o
}

fn apply(a: &M3, v: [f32; 3]) -> [f32; 3] {
    [
        a[0] * v[0] + a[1] * v[1] + a[2] * v[2],
        a[3] * v[0] + a[4] * v[1] + a[5] * v[2],
        a[6] * v[0] + a[7] * v[1] + a[8] * v[2],
    ]
}

/// A hand model with fixed shape, ready for fast posing.
pub struct FastHand {
    /// Shaped rest vertices.
    verts: Vec<[f32; 3]>,
    /// Rest joints.
    joints: [[f32; 3]; HAND_JOINTS],
    /// Per vertex, its joints with nonzero weight.
    weights: Vec<Vec<(usize, f32)>>,
    /// Pose blend shapes `(135, V * 3)`, if the model has them.
    posedirs: Option<Tensor>,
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
        Ok(FastHand {
            verts: v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            joints,
            weights: w
                .chunks_exact(HAND_JOINTS)
                .map(|r| {
                    r.iter()
                        .enumerate()
                        .filter(|(_, w)| **w != 0.0)
                        .map(|(k, w)| (k, *w))
                        .collect()
                })
                .collect(),
            posedirs: hand.posedirs.clone(),
        })
    }

    /// Posed vertices `[row][vertex]` for local rotations `rot` `(N, 16, 3, 3)` and wrist joint
    /// positions `wrist` `(N, 3)`.
    pub fn pose(&self, rot: &Tensor, wrist: &Tensor) -> Result<Vec<Vec<[f32; 3]>>> {
        let n = rot.dim(0)?;
        let nv = self.verts.len();
        let r: Vec<f32> = rot.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        let w: Vec<f32> = wrist.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        let blend: Option<Vec<f32>> = match &self.posedirs {
            Some(pd) => {
                let fingers = rot.narrow(1, 1, HAND_JOINTS - 1)?;
                let eye = Tensor::eye(3, fingers.dtype(), fingers.device())?;
                let feat = fingers
                    .broadcast_sub(&eye)?
                    .reshape((n, (HAND_JOINTS - 1) * 9))?;
                Some(
                    feat.matmul(&pd.to_dtype(feat.dtype())?)?
                        .to_dtype(DType::F32)?
                        .flatten_all()?
                        .to_vec1()?,
                )
            }
            None => None,
        };
        let j0 = self.joints[0];
        let mut out = Vec::with_capacity(n);
        for row in 0..n {
            let local = |k: usize| -> M3 {
                r[(row * HAND_JOINTS + k) * 9..(row * HAND_JOINTS + k + 1) * 9]
                    .try_into()
                    .expect("9 values")
            };
            let mut g_rot = [[0f32; 9]; HAND_JOINTS];
            let mut g_pos = [[0f32; 3]; HAND_JOINTS];
            for k in 0..HAND_JOINTS {
                if k == 0 {
                    g_rot[0] = local(0);
                    g_pos[0] = j0;
                } else {
                    let p = PARENTS[k];
                    let rel = [
                        self.joints[k][0] - self.joints[p][0],
                        self.joints[k][1] - self.joints[p][1],
                        self.joints[k][2] - self.joints[p][2],
                    ];
                    let m = apply(&g_rot[p], rel);
                    g_pos[k] = [m[0] + g_pos[p][0], m[1] + g_pos[p][1], m[2] + g_pos[p][2]];
                    g_rot[k] = mul(&g_rot[p], &local(k));
                }
            }
            // Skinning transform x -> G_rot x + (G_pos - G_rot J_rest), then the translation that
            // puts the wrist joint at the wrist position.
            let mut off = [[0f32; 3]; HAND_JOINTS];
            for k in 0..HAND_JOINTS {
                let m = apply(&g_rot[k], self.joints[k]);
                off[k] = [g_pos[k][0] - m[0], g_pos[k][1] - m[1], g_pos[k][2] - m[2]];
            }
            let t = [
                w[row * 3] - j0[0],
                w[row * 3 + 1] - j0[1],
                w[row * 3 + 2] - j0[2],
            ];
            let mut vs = Vec::with_capacity(nv);
            for (vi, v0) in self.verts.iter().enumerate() {
                let v = match &blend {
                    Some(b) => [
                        v0[0] + b[row * nv * 3 + vi * 3],
                        v0[1] + b[row * nv * 3 + vi * 3 + 1],
                        v0[2] + b[row * nv * 3 + vi * 3 + 2],
                    ],
                    None => *v0,
                };
                let mut acc = t;
                for &(k, wk) in &self.weights[vi] {
                    let m = apply(&g_rot[k], v);
                    for c in 0..3 {
                        acc[c] += wk * (m[c] + off[k][c]);
                    }
                }
                vs.push(acc);
            }
            out.push(vs);
        }
        Ok(out)
    }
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
}
