//! The denoiser G of SIGHT-Fusion: the ReMoDiffuse-style transformer decoder the paper adopts.
//!
//! Timestep embedding (sinusoidal -> Linear -> SiLU -> Linear); text tokens through a linear layer
//! and a 2-layer transformer encoder, projected to condition tokens, their masked mean added to the
//! embedding; the image feature as one more condition token, also added to the embedding; motion
//! frames through a linear layer plus a learned position embedding; then `layers` x (efficient
//! attention over [condition tokens; motion tokens] + FFN, each with a stylization block); a
//! zero-initialised output layer. The network predicts x0.

pub mod layers;

use candle_core::{D, DType, Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder, linear};
use layers::{EfficientAttention, EncoderLayer, Ffn, zero_linear};
use serde::{Deserialize, Serialize};

/// Sizes of the denoiser.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DenoiserConfig {
    /// Latent width.
    pub latent: usize,
    /// Decoder layers.
    pub layers: usize,
    /// Attention heads.
    pub heads: usize,
    /// FFN hidden width.
    pub ff: usize,
    /// Timestep embedding width.
    pub time_embed: usize,
    /// Width of the text encoder on top of the text tokens.
    pub text_latent: usize,
    /// Layers of that text encoder.
    pub text_layers: usize,
    /// Longest sequence (size of the position embedding).
    pub max_frames: usize,
    /// Probability of dropping each condition during training (for classifier-free guidance).
    pub cond_drop: f64,
}

impl DenoiserConfig {
    /// The paper's sizes (ReMoDiffuse's public config): latent 512, 4 layers, 8 heads, ff 1024,
    /// timestep embedding 2048, text latent 256.
    pub fn paper() -> Self {
        DenoiserConfig { latent: 512, layers: 4, heads: 8, ff: 1024, time_embed: 2048, text_latent: 256, text_layers: 2, max_frames: 196, cond_drop: 0.1 }
    }

    /// A small configuration that trains on 2 CPU cores in minutes.
    pub fn small() -> Self {
        DenoiserConfig { latent: 128, layers: 4, heads: 4, ff: 256, time_embed: 256, text_latent: 64, text_layers: 2, max_frames: 196, cond_drop: 0.1 }
    }
}

/// What the denoiser is conditioned on, for a batch of B.
pub struct Conditions {
    /// Text token features `(B, L, Dt)`.
    pub text: Tensor,
    /// Text token mask `(B, L)`, f32; all zero drops the text.
    pub text_mask: Tensor,
    /// Image features `(B, Di)`.
    pub image: Tensor,
    /// Image mask `(B,)`, f32; zero drops the image.
    pub image_mask: Tensor,
}

/// Sinusoidal embedding `(B, dim)` of timesteps `(B,)`.
pub fn timestep_embedding(t: &Tensor, dim: usize) -> Result<Tensor> {
    let half = dim / 2;
    let freqs: Vec<f32> = (0..half).map(|i| (-(10000f64.ln()) * i as f64 / half as f64).exp() as f32).collect();
    let freqs = Tensor::from_vec(freqs, (1, half), t.device())?;
    let args = t.to_dtype(DType::F32)?.unsqueeze(1)?.broadcast_mul(&freqs)?;
    Tensor::cat(&[args.cos()?, args.sin()?], 1)
}

/// The denoiser network.
pub struct Denoiser {
    cfg: DenoiserConfig,
    time1: Linear,
    time2: Linear,
    text_in: Linear,
    text_layers: Vec<EncoderLayer>,
    text_tokens: Linear,
    text_emb: Linear,
    image_token: Linear,
    image_emb: Linear,
    joint_embed: Linear,
    pos: Tensor,
    attn: Vec<EfficientAttention>,
    ffn: Vec<Ffn>,
    out: Linear,
}

impl Denoiser {
    /// Builds the network for `feats` values per frame, text tokens of width `text_dim` and image
    /// features of width `image_dim`, with parameters under `vb`.
    pub fn new(cfg: &DenoiserConfig, feats: usize, text_dim: usize, image_dim: usize, vb: VarBuilder) -> Result<Self> {
        let (c, e) = (cfg.latent, cfg.time_embed);
        let text_layers = (0..cfg.text_layers)
            .map(|i| EncoderLayer::new(cfg.text_latent, 4.min(cfg.text_latent / 16).max(1), cfg.text_latent * 2, vb.pp(format!("text_encoder.{i}"))))
            .collect::<Result<_>>()?;
        let pos = vb.get_with_hints((cfg.max_frames, c), "sequence_embedding", candle_nn::Init::Randn { mean: 0.0, stdev: 1.0 })?;
        Ok(Denoiser {
            cfg: cfg.clone(),
            time1: linear(c, e, vb.pp("time_embed.0"))?,
            time2: linear(e, e, vb.pp("time_embed.2"))?,
            text_in: linear(text_dim, cfg.text_latent, vb.pp("text_pre_proj"))?,
            text_layers,
            text_tokens: linear(cfg.text_latent, c, vb.pp("text_proj"))?,
            text_emb: linear(cfg.text_latent, e, vb.pp("text_emb"))?,
            image_token: linear(image_dim, c, vb.pp("image_proj"))?,
            image_emb: linear(image_dim, e, vb.pp("image_emb"))?,
            joint_embed: linear(feats, c, vb.pp("joint_embed"))?,
            pos,
            attn: (0..cfg.layers).map(|i| EfficientAttention::new(c, cfg.heads, e, vb.pp(format!("decoder.{i}.sa")))).collect::<Result<_>>()?,
            ffn: (0..cfg.layers).map(|i| Ffn::new(c, cfg.ff, e, vb.pp(format!("decoder.{i}.ffn")))).collect::<Result<_>>()?,
            out: zero_linear(c, feats, vb.pp("out"))?,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &DenoiserConfig {
        &self.cfg
    }

    /// Condition tokens `(B, N, C)`, their mask `(B, N)` and the condition part of the embedding
    /// `(B, E)`. Depends only on the conditions, so samplers compute it once per request.
    pub fn encode_conditions(&self, c: &Conditions) -> Result<(Tensor, Tensor, Tensor)> {
        let mut t = self.text_in.forward(&c.text)?;
        for l in &self.text_layers {
            t = l.forward(&t, &c.text_mask)?;
        }
        let m = c.text_mask.unsqueeze(D::Minus1)?;
        let count = m.sum(1)?.clamp(1.0, f64::MAX)?;
        let pooled = t.broadcast_mul(&m)?.sum(1)?.broadcast_div(&count)?; // masked mean
        let has_text = c.text_mask.max(D::Minus1)?.unsqueeze(1)?;
        let im = c.image_mask.unsqueeze(1)?;
        let emb = (self.text_emb.forward(&pooled)?.broadcast_mul(&has_text)? + self.image_emb.forward(&c.image)?.broadcast_mul(&im)?)?;
        let tokens = Tensor::cat(&[self.text_tokens.forward(&t)?, self.image_token.forward(&c.image)?.unsqueeze(1)?], 1)?;
        let mask = Tensor::cat(&[c.text_mask.clone(), c.image_mask.unsqueeze(1)?], 1)?;
        Ok((tokens, mask, emb))
    }

    /// Predicts x0 `(B, F, feats)` from noisy `x` `(B, F, feats)` at timesteps `t` `(B,)`, with
    /// encoded conditions from [`Denoiser::encode_conditions`] and a frame mask `(B, F)`.
    pub fn forward_encoded(&self, x: &Tensor, t: &Tensor, cond: &(Tensor, Tensor, Tensor), frame_mask: &Tensor) -> Result<Tensor> {
        let (_, f, _) = x.dims3()?;
        if f > self.cfg.max_frames {
            candle_core::bail!("{f} frames exceed the model's {} frames", self.cfg.max_frames);
        }
        let te = self.time2.forward(&candle_nn::ops::silu(&self.time1.forward(&timestep_embedding(t, self.cfg.latent)?)?)?)?;
        let emb = (te + &cond.2)?;
        let mut h = self.joint_embed.forward(x)?.broadcast_add(&self.pos.narrow(0, 0, f)?.unsqueeze(0)?)?;
        for (a, ff) in self.attn.iter().zip(&self.ffn) {
            h = a.forward(&h, frame_mask, &cond.0, &cond.1, &emb)?;
            h = ff.forward(&h, &emb)?;
        }
        self.out.forward(&h)
    }

    /// [`Denoiser::encode_conditions`] then [`Denoiser::forward_encoded`].
    pub fn forward(&self, x: &Tensor, t: &Tensor, c: &Conditions, frame_mask: &Tensor) -> Result<Tensor> {
        let enc = self.encode_conditions(c)?;
        self.forward_encoded(x, t, &enc, frame_mask)
    }

    /// Multiply-accumulate count of one forward pass for one sample of `frames` frames with `n_cond`
    /// condition tokens (linear layers and attention products; element-wise ops left out).
    pub fn macs(&self, feats: usize, frames: usize, n_cond: usize) -> u64 {
        let (c, e, h) = (self.cfg.latent as u64, self.cfg.time_embed as u64, self.cfg.heads as u64);
        let (f, n, ff) = (frames as u64, n_cond as u64, self.cfg.ff as u64);
        let dh = c / h;
        let per_layer = f * c * c // query
            + 2 * (f + n) * c * c // key, value
            + (2 * f + n) * h * dh * dh // k^T v over N + F tokens, then q attn over F
            + f * c * ff * 2 // ffn
            + 2 * (2 * e * c + f * c * c); // two stylization blocks
        f * feats as u64 * c * 2 + self.cfg.layers as u64 * per_layer + c * e + e * e
    }
}
