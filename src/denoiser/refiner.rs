//! Text2HOI's refiner network (`lib/networks/refiner.py`, `Refiner`): a transformer encoder over
//! per-frame [left, right] hand tokens of a first-stage sample and its hand-object geometry,
//! returning offsets to each hand's pose. The input features come from
//! [`crate::model::refine`]; training is [`crate::train::refiner`].

use super::layers::{EncoderLayer, EncoderStyle, zero_linear};
use super::timestep_embedding;
use candle_core::{DType, Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder, linear};
use serde::{Deserialize, Serialize};

/// The refiner's sizes, recorded in the model config of a checkpoint that has one.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RefinerConfig {
    /// Token width (Text2HOI: 512).
    pub latent: usize,
    /// Attention heads (Text2HOI: 4).
    pub heads: usize,
    /// FFN width (Text2HOI: 1024).
    pub ff: usize,
    /// Encoder layers (Text2HOI: 8).
    pub layers: usize,
    /// Dropout in training (Text2HOI: 0.1).
    pub dropout: f32,
    /// Post-norm layers (PyTorch's, which Text2HOI uses), as the first stage has them.
    #[serde(default)]
    pub post_norm: bool,
    /// The FFN's GELU, as the first stage has it.
    #[serde(default)]
    pub gelu: super::gelu::GeluKind,
    /// Input values per hand token.
    pub input: usize,
    /// Pose values per hand (the offsets' width).
    pub hand: usize,
    /// Optimiser steps it was trained for (0: untrained, so its offsets are zero).
    #[serde(default)]
    pub trained: usize,
}

/// The network: per-hand input and output layers around a shared encoder.
pub struct Refiner {
    in_l: Linear,
    in_r: Linear,
    layers: Vec<EncoderLayer>,
    out_l: Linear,
    out_r: Linear,
    latent: usize,
}

impl Refiner {
    /// A refiner of `cfg`'s sizes; the output layers start at zero (`zero_initialized: True`), so
    /// an untrained refiner returns its input pose.
    pub fn new(cfg: &RefinerConfig, vb: VarBuilder) -> Result<Self> {
        let style = EncoderStyle {
            post_norm: cfg.post_norm,
            gelu: cfg.gelu,
            dropout: cfg.dropout,
        };
        Ok(Refiner {
            in_l: linear(cfg.input, cfg.latent, vb.pp("init_fc_lhand"))?,
            in_r: linear(cfg.input, cfg.latent, vb.pp("init_fc_rhand"))?,
            layers: (0..cfg.layers)
                .map(|i| {
                    EncoderLayer::new(
                        cfg.latent,
                        cfg.heads,
                        cfg.ff,
                        style,
                        vb.pp(format!("encoder.{i}")),
                    )
                })
                .collect::<Result<_>>()?,
            out_l: zero_linear(cfg.latent, cfg.hand, vb.pp("out_fc_lhand"))?,
            out_r: zero_linear(cfg.latent, cfg.hand, vb.pp("out_fc_rhand"))?,
            latent: cfg.latent,
        })
    }

    /// Offsets `(B, F, hand)` for the left and the right hand from their inputs `(B, F, input)`
    /// and presence masks `(B, F)` (an absent hand's tokens are not attended to). The tokens run
    /// l1 r1 l2 r2 ...: frame positions are shared by a frame's two tokens (`PositionalEncoding`),
    /// and each hand adds its own instance sinusoid (`HandObjectEncoding`).
    pub fn forward(
        &self,
        in_l: &Tensor,
        in_r: &Tensor,
        mask_l: &Tensor,
        mask_r: &Tensor,
        train: bool,
    ) -> Result<(Tensor, Tensor)> {
        let (b, f, _) = in_l.dims3()?;
        let c = self.latent;
        let dev = in_l.device();
        let frames: Vec<f32> = (0..f).map(|i| i as f32).collect();
        let pos = timestep_embedding(&Tensor::from_vec(frames, f, dev)?, c)?.unsqueeze(0)?;
        let inst = timestep_embedding(&Tensor::new(&[1f32, 1666.0], dev)?, c)?; // (2, C)
        let tok = |l: &Linear, x: &Tensor, i: usize| -> Result<Tensor> {
            l.forward(x)?
                .broadcast_add(&pos)?
                .broadcast_add(&inst.get(i)?.reshape((1, 1, c))?)
        };
        let seq = Tensor::stack(&[tok(&self.in_l, in_l, 0)?, tok(&self.in_r, in_r, 1)?], 2)?
            .reshape((b, 2 * f, c))?;
        let mask = Tensor::stack(&[mask_l, mask_r], 2)?
            .reshape((b, 2 * f))?
            .to_dtype(DType::F32)?;
        let mut z = seq;
        for l in &self.layers {
            z = l.forward(&z, &mask, train)?;
        }
        let z = z.reshape((b, f, 2, c))?;
        Ok((
            self.out_l.forward(&z.narrow(2, 0, 1)?.squeeze(2)?)?,
            self.out_r.forward(&z.narrow(2, 1, 1)?.squeeze(2)?)?,
        ))
    }
}
