//! Normalisation of the paper's Sec. 3.1/3.2 and per-feature statistics.
//!
//! The *normalised wrist frame* is the motion's frame translated so that the reference wrist (the right
//! hand's, or the only hand's) is at the origin in the first frame; axes are unchanged. In it, every
//! object part pose is stored relative to the reference wrist of the same frame
//! (`T_rel = T_wrist^-1 * T_part`, with `T_wrist` = global wrist rotation and wrist joint position),
//! as the paper encodes the object relative to the right wrist. [`denormalize`] undoes both steps.

use super::pack::{Packed, SLOT};
use super::{Motion, Side};
use candle_core::{Device, Tensor};
use nalgebra::{Isometry3, Translation3, Vector3};
use std::collections::HashMap;

/// The axes a model's motions are expressed in (the origin is the reference wrist's first-frame
/// position either way).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Axes {
    /// The camera's optical axes, as the paper.
    #[default]
    Camera,
    /// The object base's first-frame axes: a task's motion looks the same from every camera, and
    /// the camera's view is one rotation (the object's first-frame orientation in camera axes),
    /// which the model reads off the image ([`crate::model::present`]).
    Object,
}

impl Axes {
    /// The rotation from these axes to the camera's for motion `m` (camera frame): identity for
    /// camera axes, the object base's first-frame orientation for object axes (identity when the
    /// motion has no object).
    pub fn to_camera(self, m: &Motion) -> nalgebra::Rotation3<f64> {
        match self {
            Axes::Camera => nalgebra::Rotation3::identity(),
            Axes::Object => m
                .object
                .as_ref()
                .and_then(|o| o.parts.first())
                .and_then(|p| p.first())
                .map_or(nalgebra::Rotation3::identity(), |q| {
                    q.rotation.to_rotation_matrix()
                }),
        }
    }
}

/// A motion in the normalised wrist frame, with what is needed to map it back.
#[derive(Clone, Debug, PartialEq)]
pub struct Normalized {
    /// Hands in the normalised wrist frame; object part poses relative to the reference wrist.
    pub motion: Motion,
    /// The reference wrist's first-frame position in the original frame (what was subtracted).
    pub origin: Vector3<f64>,
    /// The hand the object is encoded relative to (None: no hands, object poses only translated).
    pub reference: Option<Side>,
}

fn reference_side(m: &Motion) -> Option<Side> {
    m.hand(Side::Right).or(m.hands.first()).map(|h| h.side)
}

/// Moves `m` into the normalised wrist frame (see the module doc).
pub fn normalize(m: &Motion) -> Normalized {
    let reference = reference_side(m);
    let origin = match reference.and_then(|s| m.hand(s)) {
        Some(h) if !h.wrist.is_empty() => h.wrist[0],
        _ => m
            .object
            .as_ref()
            .and_then(|o| o.parts.first())
            .and_then(|p| p.first())
            .map_or(Vector3::zeros(), |p| p.translation.vector),
    };
    let shift = Translation3::from(-origin);
    let mut out = m.clone();
    for h in &mut out.hands {
        h.wrist.iter_mut().for_each(|w| *w -= origin);
    }
    let ref_hand = reference.and_then(|s| out.hand(s).cloned());
    if let Some(o) = &mut out.object {
        for part in &mut o.parts {
            for (f, pose) in part.iter_mut().enumerate() {
                let shifted = shift * *pose;
                *pose = match &ref_hand {
                    Some(h) => h.wrist_pose(f).inverse() * shifted,
                    None => shifted,
                };
            }
        }
    }
    Normalized {
        motion: out,
        origin,
        reference,
    }
}

/// A motion moved into the answer's frame: translated so that its reference wrist (the right, or
/// the only hand) starts at the origin, axes unchanged. A recorded motion gets there from the
/// camera frame, a sample from the model's approximately placed origin.
pub fn answer_frame(m: &Motion) -> Motion {
    let origin = normalize(m).origin;
    let mut out = m.clone();
    out.translate(&-origin);
    out
}

/// Maps a normalised motion back to the frame it came from (or, for a generated one, to the frame
/// whose reference-wrist first-frame position is `n.origin`).
pub fn denormalize(n: &Normalized) -> Motion {
    let mut out = n.motion.clone();
    let ref_hand = n.reference.and_then(|s| n.motion.hand(s).cloned());
    let unshift = Translation3::from(n.origin);
    if let Some(o) = &mut out.object {
        for part in &mut o.parts {
            for (f, pose) in part.iter_mut().enumerate() {
                let in_norm: Isometry3<f64> = match &ref_hand {
                    Some(h) => h.wrist_pose(f) * *pose,
                    None => *pose,
                };
                *pose = unshift * in_norm;
            }
        }
    }
    for h in &mut out.hands {
        h.wrist.iter_mut().for_each(|w| *w += n.origin);
    }
    out
}

/// Standard deviations below this are replaced by 1 (constant features such as finger-slot translations).
const MIN_STD: f64 = 1e-6;
/// Floor of [`NormStats::spread`] (a constant feature's skip coefficients then vanish).
const MIN_SPREAD: f64 = 1e-3;

/// Per-feature means and pooled scales (one for 6D rotation values, one for translations) of
/// packed motions, stored with a model.
#[derive(Clone, Debug, PartialEq)]
pub struct NormStats {
    /// Mean of each of the J * 9 features.
    pub mean: Vec<f32>,
    /// Scale of each feature: its quantity's pooled standard deviation (constant features get 1).
    pub std: Vec<f32>,
    /// Each feature's own standard deviation after standardisation (1 where unknown): how much it
    /// varies in the model's units, for the denoiser's skip connection. Empty in checkpoints
    /// written before it existed.
    pub spread: Vec<f32>,
}

impl NormStats {
    /// Statistics over every frame of every packed motion; a slot contributes only where present.
    /// All motions must share a layout.
    pub fn compute<'a>(items: impl IntoIterator<Item = &'a Packed>) -> Result<NormStats, String> {
        let mut sum: Vec<f64> = Vec::new();
        let mut sq: Vec<f64> = Vec::new();
        let mut count: Vec<f64> = Vec::new();
        let mut layout = None;
        for p in items {
            let n = p.layout.features();
            match &layout {
                None => {
                    layout = Some(p.layout.clone());
                    sum = vec![0.0; n];
                    sq = vec![0.0; n];
                    count = vec![0.0; n];
                }
                Some(l) if *l != p.layout => {
                    return Err(format!("mixed layouts {l:?} and {:?}", p.layout));
                }
                _ => {}
            }
            for f in 0..p.frames {
                for (i, &v) in p.data[f * n..(f + 1) * n].iter().enumerate() {
                    if p.present[i / SLOT] {
                        sum[i] += v as f64;
                        sq[i] += (v as f64) * (v as f64);
                        count[i] += 1.0;
                    }
                }
            }
        }
        if layout.is_none() {
            return Err("no motions to compute statistics from".into());
        }
        // Per-feature means; one pooled scale per quantity (6D rotation values, translations):
        // per-feature scales would blow the fingers' tiny variations up to the wrist's size and
        // make them dominate the loss, while the wrist path is what the task decides.
        let mut mean = vec![0f32; sum.len()];
        let mut var = vec![0f64; sum.len()];
        let (mut pooled, mut weight) = ([0f64; 2], [0f64; 2]);
        for i in 0..sum.len() {
            if count[i] == 0.0 {
                continue;
            }
            let m = sum[i] / count[i];
            mean[i] = m as f32;
            var[i] = (sq[i] / count[i] - m * m).max(0.0);
            if var[i].sqrt() >= MIN_STD {
                let g = usize::from(i % SLOT >= 6);
                pooled[g] += var[i] * count[i];
                weight[g] += count[i];
            }
        }
        let scale: Vec<f32> = (0..2)
            .map(|g| {
                if weight[g] > 0.0 {
                    (pooled[g] / weight[g]).sqrt().max(MIN_STD) as f32
                } else {
                    1.0
                }
            })
            .collect();
        let std: Vec<f32> = (0..sum.len())
            .map(|i| {
                if count[i] == 0.0 || var[i].sqrt() < MIN_STD {
                    1.0
                } else {
                    scale[usize::from(i % SLOT >= 6)]
                }
            })
            .collect();
        let spread = (0..sum.len())
            .map(|i| {
                if count[i] == 0.0 {
                    1.0
                } else {
                    (var[i].sqrt() / std[i] as f64).max(MIN_SPREAD) as f32
                }
            })
            .collect();
        Ok(NormStats { mean, std, spread })
    }

    /// Number of features.
    pub fn features(&self) -> usize {
        self.mean.len()
    }

    /// `(x - mean) / std` in place over rows of `features()` values.
    pub fn apply(&self, data: &mut [f32]) {
        let n = self.features();
        for (i, v) in data.iter_mut().enumerate() {
            *v = (*v - self.mean[i % n]) / self.std[i % n];
        }
    }

    /// `x * std + mean` in place, the inverse of [`NormStats::apply`].
    pub fn invert(&self, data: &mut [f32]) {
        let n = self.features();
        for (i, v) in data.iter_mut().enumerate() {
            *v = *v * self.std[i % n] + self.mean[i % n];
        }
    }

    /// `(x - mean) / std` on a tensor whose last dim is `features()` (differentiable).
    pub fn apply_tensor(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (m, s) = self.tensors(x.device(), x.dtype())?;
        x.broadcast_sub(&m)?.broadcast_div(&s)
    }

    /// `x * std + mean` on a tensor whose last dim is `features()` (differentiable).
    pub fn invert_tensor(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (m, s) = self.tensors(x.device(), x.dtype())?;
        x.broadcast_mul(&s)?.broadcast_add(&m)
    }

    fn tensors(
        &self,
        dev: &Device,
        dtype: candle_core::DType,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        Ok((
            Tensor::new(self.mean.as_slice(), dev)?.to_dtype(dtype)?,
            Tensor::new(self.std.as_slice(), dev)?.to_dtype(dtype)?,
        ))
    }

    /// The statistics as named tensors (`norm.mean`, `norm.std`) for a safetensors checkpoint.
    pub fn to_named_tensors(&self) -> candle_core::Result<HashMap<String, Tensor>> {
        let (m, s) = self.tensors(&Device::Cpu, candle_core::DType::F32)?;
        let mut t = HashMap::from([("norm.mean".to_string(), m), ("norm.std".to_string(), s)]);
        if !self.spread.is_empty() {
            t.insert(
                "norm.spread".to_string(),
                Tensor::new(self.spread.as_slice(), &Device::Cpu)?,
            );
        }
        Ok(t)
    }

    /// Reads statistics written by [`NormStats::to_named_tensors`], validating them.
    pub fn from_named_tensors(t: &HashMap<String, Tensor>) -> Result<NormStats, String> {
        let get = |k: &str| -> Result<Vec<f32>, String> {
            let v = t.get(k).ok_or_else(|| format!("missing tensor '{k}'"))?;
            v.to_dtype(candle_core::DType::F32)
                .and_then(|v| v.flatten_all()?.to_vec1())
                .map_err(|e| format!("tensor '{k}': {e}"))
        };
        let mean = get("norm.mean")?;
        let std = get("norm.std")?;
        if mean.len() != std.len() {
            return Err(format!(
                "norm.mean has {} values but norm.std {}",
                mean.len(),
                std.len()
            ));
        }
        if let Some(i) = std.iter().position(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(format!(
                "norm.std[{i}] = {} is not a positive number",
                std[i]
            ));
        }
        if let Some(i) = mean.iter().position(|m| !m.is_finite()) {
            return Err(format!("norm.mean[{i}] is not finite"));
        }
        let spread = if t.contains_key("norm.spread") {
            get("norm.spread")?
        } else {
            Vec::new()
        };
        if !spread.is_empty() && spread.len() != mean.len() {
            return Err(format!(
                "norm.spread has {} values but norm.mean {}",
                spread.len(),
                mean.len()
            ));
        }
        if let Some(i) = spread.iter().position(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(format!(
                "norm.spread[{i}] = {} is not a positive number",
                spread[i]
            ));
        }
        Ok(NormStats { mean, std, spread })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motion::pack::tests::{assert_motion_close, test_motion};
    use crate::motion::pack::{Layout, pack};

    #[test]
    fn normalize_roundtrip_every_case() {
        for (sides, parts) in [
            (vec![Side::Right], 1),
            (vec![Side::Right], 2),
            (vec![Side::Right, Side::Left], 2),
            (vec![Side::Left], 1),
            (vec![], 1),
        ] {
            let m = test_motion(&sides, parts, 9);
            let n = normalize(&m);
            if let Some(s) = n.reference {
                assert!(
                    n.motion.hand(s).unwrap().wrist[0].norm() < 1e-12,
                    "reference wrist at origin in frame 0"
                );
            }
            assert_motion_close(&denormalize(&n), &m, 1e-9);
        }
    }

    #[test]
    fn object_is_relative_to_right_wrist() {
        let m = test_motion(&[Side::Left, Side::Right], 1, 4);
        let n = normalize(&m);
        assert_eq!(n.reference, Some(Side::Right));
        let r = m.hand(Side::Right).unwrap();
        for f in 0..4 {
            // The relative pose composed with the wrist pose gives the original pose.
            let rel = n.motion.object.as_ref().unwrap().parts[0][f];
            let world = r.wrist_pose(f) * rel;
            let orig = m.object.as_ref().unwrap().parts[0][f];
            assert!((world.to_homogeneous() - orig.to_homogeneous()).abs().max() < 1e-9);
        }
    }

    #[test]
    fn stats_roundtrip_and_constant_features() {
        let layout = Layout::full();
        let a = pack(&test_motion(&[Side::Right], 2, 5), &layout).unwrap();
        let b = pack(&test_motion(&[Side::Right], 1, 5), &layout).unwrap();
        let stats = NormStats::compute([&a, &b]).unwrap();
        assert_eq!(stats.features(), layout.features());
        // Finger-slot translations are constant zero: std 1, mean 0.
        assert_eq!(stats.std[SLOT + 6], 1.0);
        assert_eq!(stats.mean[SLOT + 6], 0.0);
        // Each present feature's spread is its own std in standardised units; round trip keeps it.
        assert_eq!(stats.spread.len(), stats.mean.len());
        assert!(stats.spread.iter().all(|s| *s > 0.0));
        assert_eq!(
            stats.spread[SLOT + 6],
            MIN_SPREAD as f32,
            "a constant feature gets the floor"
        );
        assert_eq!(
            NormStats::from_named_tensors(&stats.to_named_tensors().unwrap()).unwrap(),
            stats
        );
        // The varying features of one quantity share one scale.
        let rot: Vec<f32> = (0..layout.features())
            .filter(|i| i % SLOT < 6 && stats.std[*i] != 1.0)
            .map(|i| stats.std[i])
            .collect();
        assert!(
            !rot.is_empty() && rot.iter().all(|s| *s == rot[0]),
            "{rot:?}"
        );
        let mut d = a.data.clone();
        stats.apply(&mut d);
        stats.invert(&mut d);
        for (x, y) in d.iter().zip(&a.data) {
            assert!((x - y).abs() < 1e-6);
        }
        let t = a
            .to_tensor(&Device::Cpu)
            .unwrap()
            .reshape((5, layout.features()))
            .unwrap();
        let back = stats
            .invert_tensor(&stats.apply_tensor(&t).unwrap())
            .unwrap();
        let diff = (back - t)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(diff < 1e-6);
        let named = stats.to_named_tensors().unwrap();
        assert_eq!(NormStats::from_named_tensors(&named).unwrap(), stats);
        let mut broken = named.clone();
        broken.insert(
            "norm.std".into(),
            Tensor::zeros(stats.features(), candle_core::DType::F32, &Device::Cpu).unwrap(),
        );
        assert!(
            NormStats::from_named_tensors(&broken)
                .unwrap_err()
                .contains("norm.std[0]")
        );
        assert!(
            NormStats::compute([
                &a,
                &pack(
                    &test_motion(&[Side::Right], 1, 5),
                    &Layout::of(&test_motion(&[Side::Right], 1, 5))
                )
                .unwrap()
            ])
            .is_err()
        );
    }
}
