//! The present-state head: what the image shows now, read off the crop and the task.
//!
//! A small MLP over `[image feature, pooled text feature]` predicts the first frame's trajectory
//! values (each hand's wrist slot and every object part's slot, standardised), trained with an
//! auxiliary loss beside the diffusion loss so that the image encoder must encode where the
//! object is relative to the wrist and how the hand is turned. At sampling, the predicted first
//! frame is written into every step's x0 prediction (inpainting of the known frame, as MDM
//! edits motions): the forecast starts where the image says, and the denoiser shapes the rest of
//! the path from it. Not in the paper; off unless the training config asks for it.

use crate::denoiser::Conditions;
use crate::motion::normalize::NormStats;
use crate::motion::pack::{Layout, SLOT};
use candle_core::{D, DType, Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder, linear};
use serde::{Deserialize, Serialize};

/// Settings of the present-state head (`"present"` in a training config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PresentConfig {
    /// Weight of the auxiliary loss (mean squared error in standardised units).
    #[serde(default = "one")]
    pub weight: f64,
    /// Hidden width of the MLP.
    #[serde(default = "hidden")]
    pub hidden: usize,
    /// Write the predicted first frame into every sampling step's x0 prediction.
    #[serde(default = "yes")]
    pub inpaint: bool,
    /// How the prediction enters the sample.
    #[serde(default)]
    pub mode: Anchor,
    /// Weight of the rotation to camera axes within the head's loss (object-axes models), beside
    /// the first frame's values at weight 1.
    #[serde(default = "one")]
    pub rotation_weight: f64,
}

/// How the predicted first frame constrains a sample.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Anchor {
    /// Each trajectory value's whole path moves by the difference between the prediction and the
    /// step's own first frame: the first frame lands on the prediction and the path keeps its
    /// shape (a network that misplaces the path's level misplaces every frame alike).
    Shift,
    /// Only the first frame's values are overwritten (MDM's inpainting of known frames).
    #[default]
    Frame,
}

fn one() -> f64 {
    1.0
}
fn hidden() -> usize {
    128
}
fn yes() -> bool {
    true
}

impl Default for PresentConfig {
    fn default() -> Self {
        PresentConfig {
            weight: one(),
            hidden: hidden(),
            inpaint: yes(),
            mode: Anchor::Frame,
            rotation_weight: one(),
        }
    }
}

/// The first frame's trajectory values of `layout`: indices into a frame's `features()` values.
pub fn present_values(layout: &Layout) -> Vec<usize> {
    layout
        .trajectory_values()
        .into_iter()
        .enumerate()
        .filter_map(|(i, t)| t.then_some(i))
        .collect()
}

/// The head: `[image, text] -> hidden -> GELU -> values` (then, for an object-axes model, the
/// rotation from its axes to the camera's as 6 more values).
pub struct PresentHead {
    hidden: Linear,
    out: Linear,
    /// Indices of the predicted values within a frame.
    pub values: Vec<usize>,
    /// Whether the last 6 outputs are the rotation to camera axes (object-axes models).
    pub axes: bool,
    rotation_weight: f64,
    /// Standardised value of the reference wrist's translation (x, y, z) in the first frame, which
    /// is zero by the normalised frame's definition: written exactly rather than predicted.
    origin: Vec<(usize, f32)>,
}

impl PresentHead {
    /// A head under `vb` (`present.hidden`, `present.out`) for features of widths `image_dim` and
    /// `text_dim`, predicting `layout`'s first-frame trajectory values.
    pub fn new(
        cfg: &PresentConfig,
        layout: &Layout,
        axes: crate::motion::normalize::Axes,
        stats: &NormStats,
        image_dim: usize,
        text_dim: usize,
        vb: VarBuilder,
    ) -> Result<PresentHead> {
        let values = present_values(layout);
        let axes = axes == crate::motion::normalize::Axes::Object;
        let hidden = linear(image_dim + text_dim, cfg.hidden, vb.pp("hidden"))?;
        let out = linear(
            cfg.hidden,
            values.len() + if axes { 6 } else { 0 },
            vb.pp("out"),
        )?;
        let origin = match layout.hand_slot(crate::motion::Side::Right) {
            Some(s) => (0..3)
                .map(|a| {
                    let i = s * SLOT + 6 + a;
                    (i, (0.0 - stats.mean[i]) / stats.std[i])
                })
                .collect(),
            None => Vec::new(),
        };
        Ok(PresentHead {
            hidden,
            out,
            values,
            axes,
            rotation_weight: cfg.rotation_weight,
            origin,
        })
    }

    /// Predicted first-frame values `(B, V)` from the conditions' image features and pooled text,
    /// as their masks leave them (a dropped or untrained condition reads as zeros).
    pub fn forward(&self, cond: &Conditions) -> Result<Tensor> {
        let m = cond.text_mask.to_dtype(DType::F32)?.unsqueeze(D::Minus1)?;
        let count = m.sum(1)?.clamp(1.0, f64::MAX)?;
        let text = cond.text.broadcast_mul(&m)?.sum(1)?.broadcast_div(&count)?;
        let image = cond
            .image
            .broadcast_mul(&cond.image_mask.to_dtype(DType::F32)?.unsqueeze(1)?)?;
        let x = Tensor::cat(&[&image, &text], 1)?;
        self.out.forward(&self.hidden.forward(&x)?.gelu()?)
    }

    /// The auxiliary loss: masked mean squared error of the prediction against the first frame
    /// of standardised `x0` `(B, F, feats)` under its presence `mask` (same shape), plus, for an
    /// object-axes head, `rotation_weight` x the mean squared error of its rotation against
    /// `to_camera` `(B, 6)`.
    pub fn loss(
        &self,
        pred: &Tensor,
        x0: &Tensor,
        mask: &Tensor,
        to_camera: &Tensor,
    ) -> Result<Tensor> {
        let v = self.values.len();
        let first = self.first_frame_loss(&pred.narrow(1, 0, v)?, x0, mask)?;
        if !self.axes {
            return Ok(first);
        }
        first + ((pred.narrow(1, v, 6)? - to_camera)?.sqr()?.mean_all()? * self.rotation_weight)?
    }

    /// The rotation from the model's axes to the camera's, per row of a prediction `(B, V)`
    /// (None for a camera-axes head).
    pub fn to_camera(&self, pred: &Tensor) -> Result<Option<Vec<nalgebra::Rotation3<f64>>>> {
        if !self.axes {
            return Ok(None);
        }
        let r: Vec<Vec<f32>> = pred.narrow(1, self.values.len(), 6)?.to_vec2()?;
        Ok(Some(
            r.iter()
                .map(|v| {
                    crate::motion::rotation::rotation_from_rot6d(&std::array::from_fn(|i| {
                        v[i] as f64
                    }))
                })
                .collect(),
        ))
    }

    fn first_frame_loss(&self, pred: &Tensor, x0: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let idx = Tensor::from_vec(
            self.values.iter().map(|&i| i as u32).collect::<Vec<_>>(),
            self.values.len(),
            x0.device(),
        )?;
        let target = x0
            .narrow(1, 0, 1)?
            .squeeze(1)?
            .contiguous()?
            .index_select(&idx, 1)?;
        let m = mask
            .narrow(1, 0, 1)?
            .squeeze(1)?
            .contiguous()?
            .index_select(&idx, 1)?;
        let se = ((pred - target)?.sqr()? * &m)?.sum_all()?;
        se / m.sum_all()?.to_scalar::<f32>()?.max(1.0) as f64
    }

    /// The constraint a prediction `(B, V)` puts on samples of `frames` frames of `features`
    /// values, for [`Anchoring::apply`].
    pub fn anchoring(
        &self,
        pred: &Tensor,
        frames: usize,
        features: usize,
        mode: Anchor,
    ) -> Result<Anchoring> {
        let (mask, values) = self.inpainting(pred, frames, features)?;
        Ok(Anchoring {
            mode,
            paths: mask.narrow(1, 0, 1)?,
            first: values.narrow(1, 0, 1)?,
            mask,
            values,
        })
    }

    /// A mask `(1, F, feats)` of the values inpainting writes and the values `(B, F, feats)` it
    /// writes there, from a prediction `(B, V)`, for `frames` frames of `features` values.
    pub fn inpainting(
        &self,
        pred: &Tensor,
        frames: usize,
        features: usize,
    ) -> Result<(Tensor, Tensor)> {
        let b = pred.dim(0)?;
        let v = self.values.len();
        let p: Vec<f32> = pred.narrow(1, 0, v)?.flatten_all()?.to_vec1()?;
        let mut vals = vec![0f32; b * frames * features];
        let mut mask = vec![0f32; frames * features];
        for (j, &i) in self.values.iter().enumerate() {
            mask[i] = 1.0;
            for r in 0..b {
                vals[r * frames * features + i] = p[r * v + j];
            }
        }
        for &(i, z) in &self.origin {
            for r in 0..b {
                vals[r * frames * features + i] = z;
            }
        }
        let dev = pred.device();
        Ok((
            Tensor::from_vec(mask, (1, frames, features), dev)?,
            Tensor::from_vec(vals, (b, frames, features), dev)?,
        ))
    }
}

/// A predicted first frame, ready to constrain each sampling step's x0.
pub struct Anchoring {
    mode: Anchor,
    /// `(1, F, feats)`: the first frame's predicted values.
    mask: Tensor,
    /// `(B, F, feats)`: the prediction at those places.
    values: Tensor,
    /// `(1, 1, feats)`: which values are constrained (in every frame, for a shift).
    paths: Tensor,
    /// `(B, 1, feats)`: the predicted first frame.
    first: Tensor,
}

impl Anchoring {
    /// `x0` `(B, F, feats)` constrained to start at the prediction.
    pub fn apply(&self, x0: &Tensor) -> Result<Tensor> {
        match self.mode {
            Anchor::Frame => inpaint(x0, &self.mask, &self.values),
            Anchor::Shift => {
                let delta = ((&self.first - x0.narrow(1, 0, 1)?)?.broadcast_mul(&self.paths))?;
                x0.broadcast_add(&delta)
            }
        }
    }
}

/// `x0` `(B, F, feats)` with the values under `mask` `(1, F, feats)` replaced by `values`.
pub fn inpaint(x0: &Tensor, mask: &Tensor, values: &Tensor) -> Result<Tensor> {
    let keep = (1.0 - mask)?;
    x0.broadcast_mul(&keep)? + values.broadcast_mul(mask)?
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use candle_nn::VarMap;

    fn head() -> (PresentHead, Layout, NormStats) {
        let layout = Layout::full();
        let n = layout.features();
        let stats = NormStats {
            mean: (0..n).map(|i| 0.01 * i as f32).collect(),
            std: vec![0.5; n],
            spread: vec![1.0; n],
        };
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let h = PresentHead::new(
            &PresentConfig::default(),
            &layout,
            crate::motion::normalize::Axes::Camera,
            &stats,
            8,
            4,
            vb,
        )
        .unwrap();
        (h, layout, stats)
    }

    #[test]
    fn predicts_every_trajectory_value_of_the_first_frame() {
        let (h, layout, _) = head();
        // Two wrists and two object parts, 9 values each.
        assert_eq!(h.values.len(), 36);
        assert!(h.values.iter().all(|&i| layout.trajectory_values()[i]));
        let cond = Conditions {
            text: Tensor::ones((3, 2, 4), DType::F32, &Device::Cpu).unwrap(),
            text_mask: Tensor::ones((3, 2), DType::F32, &Device::Cpu).unwrap(),
            image: Tensor::ones((3, 8), DType::F32, &Device::Cpu).unwrap(),
            image_mask: Tensor::ones(3, DType::F32, &Device::Cpu).unwrap(),
            retrieved: None,
            object: None,
            contact: None,
        };
        assert_eq!(h.forward(&cond).unwrap().dims(), &[3, 36]);
    }

    #[test]
    fn loss_and_inpainting_act_on_the_first_frame_only() {
        let (h, layout, stats) = head();
        let (b, f, n) = (2, 5, layout.features());
        let x0 = Tensor::rand(-1f32, 1f32, (b, f, n), &Device::Cpu).unwrap();
        let mask = Tensor::ones((b, f, n), DType::F32, &Device::Cpu).unwrap();
        let first: Vec<Vec<f32>> = x0
            .narrow(1, 0, 1)
            .unwrap()
            .squeeze(1)
            .unwrap()
            .to_vec2()
            .unwrap();
        let exact: Vec<f32> = first
            .iter()
            .flat_map(|r| h.values.iter().map(|&i| r[i]).collect::<Vec<_>>())
            .collect();
        let pred = Tensor::from_vec(exact, (b, h.values.len()), &Device::Cpu).unwrap();
        let none = Tensor::zeros((b, 6), DType::F32, &Device::Cpu).unwrap();
        let l = h
            .loss(&pred, &x0, &mask, &none)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(l.abs() < 1e-10, "{l}");
        let off = (&pred + 0.5).unwrap();
        let l = h
            .loss(&off, &x0, &mask, &none)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!((l - 0.25).abs() < 1e-5, "{l}");
        // Inpainting writes the prediction into frame 0's trajectory values, the reference
        // wrist's translation as exact zero (in metres), and leaves every other value alone.
        let (m, v) = h.inpainting(&off, f, n).unwrap();
        let out: Vec<Vec<Vec<f32>>> = inpaint(&x0, &m, &v).unwrap().to_vec3().unwrap();
        let orig: Vec<Vec<Vec<f32>>> = x0.to_vec3().unwrap();
        let wrist_t = layout.hand_slot(crate::motion::Side::Right).unwrap() * SLOT + 6;
        for r in 0..b {
            for fr in 0..f {
                for i in 0..n {
                    let (o, x) = (out[r][fr][i], orig[r][fr][i]);
                    if fr > 0 || !h.values.contains(&i) {
                        assert_eq!(o, x);
                    } else if (wrist_t..wrist_t + 3).contains(&i) {
                        assert!((o * stats.std[i] + stats.mean[i]).abs() < 1e-6);
                    } else {
                        assert!((o - (x + 0.5)).abs() < 1e-6);
                    }
                }
            }
        }
    }

    #[test]
    fn an_object_axes_head_reads_the_rotation_to_camera_axes() {
        let layout = Layout::full();
        let n = layout.features();
        let stats = NormStats {
            mean: vec![0.0; n],
            std: vec![1.0; n],
            spread: vec![1.0; n],
        };
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let h = PresentHead::new(
            &PresentConfig::default(),
            &layout,
            crate::motion::normalize::Axes::Object,
            &stats,
            8,
            4,
            vb,
        )
        .unwrap();
        let r = nalgebra::Rotation3::from_euler_angles(0.4, -0.3, 1.2);
        let six = crate::motion::rotation::rot6d_from_rotation(&r);
        let v = h.values.len();
        let mut row = vec![0f32; v + 6];
        for (i, x) in six.iter().enumerate() {
            row[v + i] = *x as f32;
        }
        let pred = Tensor::from_vec(row, (1, v + 6), &Device::Cpu).unwrap();
        let back = h.to_camera(&pred).unwrap().unwrap();
        assert!((back[0].inverse() * r).angle() < 1e-5);
        // The loss adds the rotation's squared error to the first frame's.
        let x0 = Tensor::zeros((1, 3, n), DType::F32, &Device::Cpu).unwrap();
        let mask = Tensor::ones((1, 3, n), DType::F32, &Device::Cpu).unwrap();
        let target = Tensor::from_vec(
            six.iter().map(|x| *x as f32 + 0.1).collect::<Vec<_>>(),
            (1, 6),
            &Device::Cpu,
        )
        .unwrap();
        let l = h
            .loss(&pred, &x0, &mask, &target)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!((l - 0.01).abs() < 1e-5, "{l}");
    }
}
