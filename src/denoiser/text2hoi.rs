//! The Text2HOI baseline (Cha et al., CVPR 2024; github.com/JunukCha/Text2HOI,
//! `lib/networks/texthom.py`, `cvae.py`, `pointnet.py`), at this project's sizes.
//!
//! Inputs: the task text and the object's canonical point cloud `(B, P, 4)` (x, y, z in the part's
//! own frame, metres, and the part index). A PointNet (shared per-point MLP, max pool) gives
//! per-point and global features; the *contact estimator* predicts each point's probability of
//! being touched from [object scale, per-point feature, global feature, pooled text]
//! (`proc_cond_contact_estimator`); the object condition is [global feature, contact map, scale,
//! centroid] (`proc_obj_feat_final`), embedded and added to the timestep embedding with the pooled
//! text, as `TextHOM.forward` does. The denoiser is TextHOM's: a softmax transformer encoder over
//! [condition token; right hand, left hand, object token of frame 1; ... of frame F], with
//! sinusoidal frame positions shared by a frame's three tokens and a sinusoidal instance encoding
//! (`PositionalEncoding`, `HandObjectEncoding`), and per-instance output layers whose hand outputs
//! also see the frame's object token (`CondOutFC`). It predicts x0. Training feeds the ground-truth
//! contact map (as `train_texthom.py` does) and trains the estimator alongside; sampling uses the
//! estimated map. Simplifications are listed in `docs/deviations.md`.

use super::layers::{EncoderLayer, EncoderStyle, zero_linear};
use super::timestep_embedding;
use candle_core::{D, DType, Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder, linear};

/// Points of the canonical object point cloud (Text2HOI: 1024).
pub const POINTS: usize = 64;
/// Values per point: x, y, z (part frame, metres) and the part index.
pub const POINT_DIM: usize = 4;
/// PointNet per-point feature width (Text2HOI: 64 local + 1024 global).
const LOCAL: usize = 32;
/// PointNet global feature width.
const GLOBAL: usize = 128;

/// PointNet, the contact estimator and the object embedding.
pub struct ObjectBranch {
    pn1: Linear,
    pn2: Linear,
    pn3: Linear,
    contact: Vec<Linear>,
    obj_emb: Linear,
}

impl ObjectBranch {
    /// A branch for text features of width `text_dim` and an embedding of width `emb`.
    pub fn new(text_dim: usize, emb: usize, vb: VarBuilder) -> Result<Self> {
        let cin = 1 + LOCAL + GLOBAL + text_dim;
        // The estimator's decoder widths [512, 256, 128, 1], scaled down by 4.
        let dims = [cin, 128, 64, 32, 1];
        Ok(ObjectBranch {
            pn1: linear(3, LOCAL, vb.pp("pointnet.1"))?,
            pn2: linear(LOCAL, 64, vb.pp("pointnet.2"))?,
            pn3: linear(64, GLOBAL, vb.pp("pointnet.3"))?,
            contact: dims
                .windows(2)
                .enumerate()
                .map(|(i, w)| linear(w[0], w[1], vb.pp(format!("contact.{i}"))))
                .collect::<Result<_>>()?,
            obj_emb: linear(GLOBAL + POINTS + 4, emb, vb.pp("embed_obj"))?,
        })
    }

    /// Centred, scale-normalised points `(B, P, 3)`, scale `(B, 1)` and centroid `(B, 3)`.
    fn normalise(points: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let xyz = points.narrow(D::Minus1, 0, 3)?;
        let cent = xyz.mean_keepdim(1)?; // (B, 1, 3)
        let c = xyz.broadcast_sub(&cent)?;
        let scale = c
            .sqr()?
            .sum_keepdim(D::Minus1)?
            .sqrt()?
            .max_keepdim(1)?
            .clamp(1e-4, f64::MAX)?; // (B, 1, 1)
        Ok((
            c.broadcast_div(&scale)?,
            scale.squeeze(2)?,
            cent.squeeze(1)?,
        ))
    }

    /// Per-point features `(B, P, LOCAL)`, global feature `(B, GLOBAL)`, scale and centroid.
    fn pointnet(&self, points: &Tensor) -> Result<(Tensor, Tensor, Tensor, Tensor)> {
        let (p, scale, cent) = Self::normalise(points)?;
        let local = self.pn1.forward(&p)?.relu()?;
        let g = self
            .pn3
            .forward(&self.pn2.forward(&local)?.relu()?)?
            .max(1)?;
        Ok((local, g, scale, cent))
    }

    /// The estimated contact map `(B, P)` in [0, 1] for points `(B, P, 4)` and pooled text `(B, Dt)`.
    pub fn contact_map(&self, points: &Tensor, text: &Tensor) -> Result<Tensor> {
        let (local, g, scale, _) = self.pointnet(points)?;
        self.contact_from(&local, &g, &scale, text)
    }

    fn contact_from(
        &self,
        local: &Tensor,
        g: &Tensor,
        scale: &Tensor,
        text: &Tensor,
    ) -> Result<Tensor> {
        let (b, p, _) = local.dims3()?;
        let cond = Tensor::cat(
            &[
                scale.unsqueeze(1)?.broadcast_as((b, p, 1))?.contiguous()?,
                local.clone(),
                g.unsqueeze(1)?.broadcast_as((b, p, GLOBAL))?.contiguous()?,
                text.unsqueeze(1)?
                    .broadcast_as((b, p, text.dim(1)?))?
                    .contiguous()?,
            ],
            2,
        )?;
        let mut h = cond;
        for (i, l) in self.contact.iter().enumerate() {
            h = l.forward(&h)?;
            if i + 1 < self.contact.len() {
                h = candle_nn::ops::leaky_relu(&h, 0.2)?;
            }
        }
        candle_nn::ops::sigmoid(&h.squeeze(2)?)
    }

    /// The object's part of the embedding `(B, E)`: [global feature, contact map, scale, centroid]
    /// through a linear layer; `contact` is the ground truth in training, else the estimate.
    pub fn embedding(
        &self,
        points: &Tensor,
        text: &Tensor,
        contact: Option<&Tensor>,
    ) -> Result<Tensor> {
        let (local, g, scale, cent) = self.pointnet(points)?;
        let map = match contact {
            Some(c) => c.clone(),
            None => self.contact_from(&local, &g, &scale, text)?,
        };
        self.obj_emb
            .forward(&Tensor::cat(&[&g, &map, &scale, &cent], 1)?)
    }
}

/// TextHOM's body: per-frame hand and object tokens through a softmax transformer encoder.
pub struct Body {
    token: Linear,
    in_r: Linear,
    in_l: Linear,
    in_o: Linear,
    layers: Vec<EncoderLayer>,
    out_r: Linear,
    out_l: Linear,
    out_o: Linear,
    /// Values per hand and of the object in the packed frame.
    hand: usize,
    object: usize,
    latent: usize,
}

impl Body {
    /// A body of width `latent` for frames of `hand` values per hand (right then left) and then
    /// `object` object values, conditioned on an embedding of width `emb`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        latent: usize,
        heads: usize,
        ff: usize,
        layers: usize,
        emb: usize,
        hand: usize,
        object: usize,
        style: EncoderStyle,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(Body {
            token: linear(emb, latent, vb.pp("cond_token"))?,
            in_r: linear(hand, latent, vb.pp("init_fc_rhand"))?,
            in_l: linear(hand, latent, vb.pp("init_fc_lhand"))?,
            in_o: linear(object, latent, vb.pp("init_fc_obj"))?,
            layers: (0..layers)
                .map(|i| EncoderLayer::new(latent, heads, ff, style, vb.pp(format!("encoder.{i}"))))
                .collect::<Result<_>>()?,
            out_r: zero_linear(2 * latent, hand, vb.pp("out_fc_rhand"))?,
            out_l: zero_linear(2 * latent, hand, vb.pp("out_fc_lhand"))?,
            out_o: zero_linear(latent, object, vb.pp("out_fc_obj"))?,
            hand,
            object,
            latent,
        })
    }

    /// x0 `(B, F, 2 hand + object)` from noisy `x`, the embedding `emb` `(B, E)` and a frame mask;
    /// `train` turns the encoder's dropout on.
    pub fn forward(
        &self,
        x: &Tensor,
        emb: &Tensor,
        frame_mask: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        let (b, f, _) = x.dims3()?;
        let (c, h) = (self.latent, self.hand);
        let dev = x.device();
        let frames: Vec<f32> = (0..f).map(|i| (i + 1) as f32).collect();
        let pos = timestep_embedding(&Tensor::from_vec(frames, f, dev)?, c)?; // (F, C)
        // HandObjectEncoding: fixed sinusoids at positions 1, 5000/3 and 2 * 5000/3.
        let inst = timestep_embedding(&Tensor::new(&[1f32, 1666.0, 3333.0], dev)?, c)?; // (3, C)
        let toks = [
            self.in_r.forward(&x.narrow(2, 0, h)?)?,
            self.in_l.forward(&x.narrow(2, h, h)?)?,
            self.in_o.forward(&x.narrow(2, 2 * h, self.object)?)?,
        ];
        let toks: Vec<Tensor> = toks
            .iter()
            .enumerate()
            .map(|(i, t)| {
                t.broadcast_add(&pos.unsqueeze(0)?)?
                    .broadcast_add(&inst.get(i)?.reshape((1, 1, c))?)
            })
            .collect::<Result<_>>()?;
        let seq = Tensor::stack(&toks, 2)?.reshape((b, 3 * f, c))?; // r1 l1 o1 r2 ...
        let cond = self.token.forward(emb)?.unsqueeze(1)?;
        let mut z = Tensor::cat(&[&cond, &seq], 1)?;
        let m = frame_mask
            .unsqueeze(2)?
            .repeat((1, 1, 3))?
            .reshape((b, 3 * f))?;
        let mask = Tensor::cat(&[&Tensor::ones((b, 1), DType::F32, dev)?, &m], 1)?;
        for l in &self.layers {
            z = l.forward(&z, &mask, train)?;
        }
        let out = z.narrow(1, 1, 3 * f)?.reshape((b, f, 3, c))?;
        let (r, l, o) = (
            out.narrow(2, 0, 1)?.squeeze(2)?,
            out.narrow(2, 1, 1)?.squeeze(2)?,
            out.narrow(2, 2, 1)?.squeeze(2)?,
        );
        Tensor::cat(
            &[
                self.out_r.forward(&Tensor::cat(&[&r, &o], 2)?)?,
                self.out_l.forward(&Tensor::cat(&[&l, &o], 2)?)?,
                self.out_o.forward(&o)?,
            ],
            2,
        )
    }
}

/// Binary cross-entropy plus Dice loss of an estimated contact map against the ground truth, as
/// `train_contact_estimator.py` (mean over points instead of the sum, without the CVAE's KL term).
pub fn contact_loss(pred: &Tensor, truth: &Tensor) -> Result<Tensor> {
    let p = pred.clamp(1e-6, 1.0 - 1e-6)?;
    let bce = ((truth * p.log()?)? + ((1.0 - truth)? * (1.0 - &p)?.log()?)?)?
        .mean_all()?
        .neg()?;
    let inter = (pred * truth)?.sum_all()?;
    let denom = (pred.sum_all()? + truth.sum_all()?)?.clamp(1e-6, f64::MAX)?;
    let dice = (1.0 - ((inter * 2.0)? / denom)?)?;
    bce + dice
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use candle_nn::VarMap;

    #[test]
    fn shapes_and_contact_range() {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let br = ObjectBranch::new(16, 32, vb.pp("o")).unwrap();
        let pts = Tensor::randn(0f32, 0.05, (2, POINTS, POINT_DIM), &Device::Cpu).unwrap();
        let text = Tensor::randn(0f32, 1.0, (2, 16), &Device::Cpu).unwrap();
        let map = br.contact_map(&pts, &text).unwrap();
        assert_eq!(map.dims(), &[2, POINTS]);
        let v: Vec<f32> = map.flatten_all().unwrap().to_vec1().unwrap();
        assert!(v.iter().all(|x| *x > 0.0 && *x < 1.0));
        assert_eq!(br.embedding(&pts, &text, None).unwrap().dims(), &[2, 32]);
        let body = Body::new(16, 2, 32, 2, 32, 5, 3, EncoderStyle::default(), vb.pp("b")).unwrap();
        let x = Tensor::randn(0f32, 1.0, (2, 7, 13), &Device::Cpu).unwrap();
        let emb = Tensor::randn(0f32, 1.0, (2, 32), &Device::Cpu).unwrap();
        let m = Tensor::ones((2, 7), DType::F32, &Device::Cpu).unwrap();
        assert_eq!(
            body.forward(&x, &emb, &m, false).unwrap().dims(),
            &[2, 7, 13]
        );
        // The loss is small for a matching map and large for an inverted one.
        let t = Tensor::new(&[[1f32, 0.0, 1.0, 0.0]], &Device::Cpu).unwrap();
        let good = contact_loss(
            &Tensor::new(&[[0.99f32, 0.01, 0.99, 0.01]], &Device::Cpu).unwrap(),
            &t,
        )
        .unwrap();
        let bad = contact_loss(
            &Tensor::new(&[[0.01f32, 0.99, 0.01, 0.99]], &Device::Cpu).unwrap(),
            &t,
        )
        .unwrap();
        assert!(good.to_scalar::<f32>().unwrap() < 0.1);
        assert!(bad.to_scalar::<f32>().unwrap() > 2.0);
    }
}
