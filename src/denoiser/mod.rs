//! The denoiser G of SIGHT-Fusion: the ReMoDiffuse-style transformer decoder the paper adopts.
//!
//! Timestep embedding (sinusoidal -> Linear -> SiLU -> Linear); text tokens through a linear layer
//! and a 2-layer transformer encoder, projected to condition tokens, their masked mean added to the
//! embedding; the image feature as one more condition token, also added to the embedding; motion
//! frames through a linear layer plus a learned position embedding; then `layers` x (efficient
//! attention over [condition tokens; motion tokens] + FFN, each with a stylization block); a
//! zero-initialised output layer. The network predicts x0. Optionally (not in the paper; the
//! embedded default uses it), each layer also convolves its motion tokens over frames
//! ([`layers::TemporalConv`]).
//!
//! The baselines of the paper's Table 1 share the condition path and differ in the body
//! ([`Arch`]): MDM's softmax transformer encoder over [condition token; motion tokens],
//! MotionDiffuse's efficient self-attention + cross-attention (predicting the noise), and
//! ReMoDiffuse's decoder with retrieved training motions: through its retrieved-motion encoder
//! and retrieval keys and values in the decoder's attention ([`retrieval`]), or, in checkpoints
//! from before that path, as extra condition tokens.

mod fast;
pub mod fastexp;
pub mod gelu;
pub mod layers;
pub mod refiner;
pub mod retrieval;
pub mod text2hoi;

use candle_core::{D, DType, Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder, linear};
use gelu::GeluKind;
use layers::{EfficientAttention, EncoderLayer, EncoderStyle, Ffn, TemporalConv, zero_linear};
pub use retrieval::{Mix, RetrInputs, RetrievalConfig, Retrieved};
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, Ordering};

/// The network family of a model.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    Hash,
    PartialOrd,
    Ord,
    Serialize,
    Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Arch {
    /// SIGHT-Fusion: the ReMoDiffuse-style decoder over text and crop-image condition tokens.
    #[default]
    Sight,
    /// MDM: a softmax transformer encoder; the condition is one prepended token.
    Mdm,
    /// MotionDiffuse: efficient self-attention, cross-attention to the text, FFN; predicts noise.
    #[value(name = "motiondiffuse")]
    MotionDiffuse,
    /// ReMoDiffuse: the decoder conditioned on two retrieved training motions too.
    #[value(name = "remodiffuse")]
    ReMoDiffuse,
    /// Text2HOI: contact estimation on the object's point cloud, then a transformer encoder over
    /// per-frame hand and object tokens conditioned on text, object geometry and contact.
    #[value(name = "text2hoi")]
    Text2Hoi,
}

impl Arch {
    /// The name the paper's tables use.
    pub fn label(self) -> &'static str {
        match self {
            Arch::Sight => "SIGHT-Fusion",
            Arch::Mdm => "MDM",
            Arch::MotionDiffuse => "MotionDiffuse",
            Arch::ReMoDiffuse => "ReMoDiffuse",
            Arch::Text2Hoi => "Text2HOI",
        }
    }

    /// Whether the network predicts the noise (else x0).
    pub fn predicts_noise(self) -> bool {
        self == Arch::MotionDiffuse
    }
}

/// Motion tokens kept per retrieved motion (frames are subsampled to at most this many).
pub const RETRIEVED_TOKENS: usize = 12;

/// The layers between the motion embedding and the output layer.
enum Body {
    /// Efficient attention over [condition; motion] + FFN per layer (SIGHT, ReMoDiffuse).
    Decoder {
        attn: Vec<EfficientAttention>,
        conv: Vec<TemporalConv>,
        ffn: Vec<Ffn>,
    },
    /// MDM: the embedding becomes one token in front of the motion; softmax encoder layers.
    Encoder {
        token: Linear,
        layers: Vec<EncoderLayer>,
    },
    /// MotionDiffuse: self-attention over the motion, cross-attention to the condition, FFN.
    SelfCross {
        sa: Vec<EfficientAttention>,
        ca: Vec<EfficientAttention>,
        ffn: Vec<Ffn>,
    },
    /// Text2HOI: per-frame hand and object tokens, softmax encoder ([`text2hoi::Body`]).
    Text2Hoi(text2hoi::Body),
}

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
    /// x0 = c_skip x_t + c_out output, with EDM's coefficients for each value's spread, instead of
    /// the output alone ([`crate::diffusion::Schedule::x0_from_skip`]); false in the paper.
    #[serde(default)]
    pub skip: bool,
    /// Which values get the skip: all, or only the trajectory (each wrist and object part; the
    /// fingers keep the plain x0 output).
    #[serde(default)]
    pub skip_values: SkipValues,
    /// Taps of a depthwise convolution over frames added to each decoder layer (0: none, the
    /// paper; [`layers::TemporalConv`]).
    #[serde(default)]
    pub temporal_kernel: usize,
    /// Add the pooled text to the timestep embedding (the SIGHT paper's figure, MDM,
    /// MotionDiffuse); ReMoDiffuse's public config (`use_text_proj=False`) does not.
    #[serde(default = "yes")]
    pub text_time: bool,
    /// FFN width of the text encoder (0: twice its width; ReMoDiffuse: 2048).
    #[serde(default)]
    pub text_ff: usize,
    /// A layer norm after the text encoder (ReMoDiffuse's `text_ln`).
    #[serde(default)]
    pub text_final_norm: bool,
    /// Every softmax encoder layer (the text encoder; MDM's and Text2HOI's bodies) post-norm,
    /// as PyTorch's `nn.TransformerEncoderLayer` in the cited code; else pre-norm.
    #[serde(default)]
    pub post_norm: bool,
    /// Condition tokens get key and value projections of their own in the decoder's attention
    /// (ReMoDiffuse's `key_text` / `value_text`); else one projection over [condition; motion].
    #[serde(default)]
    pub split_kv: bool,
    /// The GELU of every FFN.
    #[serde(default)]
    pub gelu: GeluKind,
    /// The motion tokens' position embedding.
    #[serde(default)]
    pub positions: Positions,
    /// Dropout in training: in the softmax encoder layers and, for MDM, on the position-encoded
    /// input (MDM: 0.1; ReMoDiffuse: 0).
    #[serde(default)]
    pub dropout: f64,
    /// ReMoDiffuse's retrieval path as its official code has it (None: the retrieved motions
    /// are raw condition tokens, as in checkpoints from before it; ignored by other families).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub retrieval: Option<RetrievalConfig>,
}

/// serde's default for flags that are on unless a file says otherwise.
fn yes() -> bool {
    true
}

/// A position embedding over frames.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Positions {
    /// A learned table (ReMoDiffuse's `sequence_embedding`).
    #[default]
    Learned,
    /// The fixed sinusoidal table of "Attention is all you need" (MDM's `PositionalEncoding`,
    /// which also covers its condition token in front of the frames).
    Sinusoidal,
}

/// The values [`DenoiserConfig::skip`] applies to.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SkipValues {
    /// Every value.
    #[default]
    All,
    /// Each hand's wrist slot and every object-part slot.
    Trajectory,
}

impl DenoiserConfig {
    /// The paper's sizes and ReMoDiffuse's public config: latent 512, 4 layers, 8 heads, ff 1024,
    /// timestep embedding 2048, text latent 256; its text encoder (post-norm, FFN 2048, a final
    /// norm, no pooled text in the timestep embedding), separate condition key / value
    /// projections and the exact GELU.
    pub fn paper() -> Self {
        DenoiserConfig {
            latent: 512,
            layers: 4,
            heads: 8,
            ff: 1024,
            time_embed: 2048,
            text_latent: 256,
            text_layers: 2,
            max_frames: 196,
            cond_drop: 0.1,
            skip: false,
            skip_values: SkipValues::All,
            temporal_kernel: 0,
            text_time: false,
            text_ff: 2048,
            text_final_norm: true,
            post_norm: true,
            split_kv: true,
            gelu: GeluKind::Erf,
            positions: Positions::Learned,
            dropout: 0.0,
            retrieval: None,
        }
    }

    /// A small configuration that trains on 2 CPU cores in minutes.
    pub fn small() -> Self {
        DenoiserConfig {
            latent: 128,
            layers: 4,
            heads: 4,
            ff: 256,
            time_embed: 256,
            text_latent: 64,
            text_layers: 2,
            max_frames: 196,
            cond_drop: 0.1,
            skip: false,
            skip_values: SkipValues::All,
            temporal_kernel: 0,
            text_time: true,
            text_ff: 0,
            text_final_norm: false,
            post_norm: false,
            split_kv: false,
            gelu: GeluKind::Tanh,
            positions: Positions::Learned,
            dropout: 0.0,
            retrieval: None,
        }
    }

    /// The arrangement of its softmax encoder layers.
    pub fn encoder_style(&self) -> EncoderStyle {
        EncoderStyle {
            post_norm: self.post_norm,
            gelu: self.gelu,
            dropout: self.dropout as f32,
        }
    }
}

/// The fixed sinusoidal position table `(rows, dim)`: `sin(p / 10000^(2i/dim))` at even and
/// `cos` at odd channels.
pub fn sinusoidal_positions(rows: usize, dim: usize) -> Vec<f32> {
    let mut pe = vec![0f32; rows * dim];
    for p in 0..rows {
        for i in (0..dim).step_by(2) {
            let arg = p as f64 * (-(10000f64.ln()) * i as f64 / dim as f64).exp();
            pe[p * dim + i] = arg.sin() as f32;
            if i + 1 < dim {
                pe[p * dim + i + 1] = arg.cos() as f32;
            }
        }
    }
    pe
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
    /// Retrieved motions and their text (ReMoDiffuse only). The raw-token path drops them with
    /// the text; the retrieval path by their own mask.
    pub retrieved: Option<Retrieved>,
    /// The object's canonical point cloud `(B, P, 4)` (Text2HOI only; [`text2hoi::POINTS`]); the
    /// image mask gates it, as Text2HOI's condition masking drops it.
    pub object: Option<Tensor>,
    /// The ground-truth contact map `(B, P)` to condition on instead of the estimate (training).
    pub contact: Option<Tensor>,
}

/// Encoded conditions ([`Denoiser::encode_conditions`]): condition tokens `(B, N, C)`, their
/// mask `(B, N)`, the condition part of the embedding `(B, E)` and, on the retrieval path, the
/// retrieved tokens.
pub type Encoded = (Tensor, Tensor, Tensor, Option<RetrInputs>);

/// Sinusoidal embedding `(B, dim)` of timesteps `(B,)`.
pub fn timestep_embedding(t: &Tensor, dim: usize) -> Result<Tensor> {
    let half = dim / 2;
    let freqs: Vec<f32> = (0..half)
        .map(|i| (-(10000f64.ln()) * i as f64 / half as f64).exp() as f32)
        .collect();
    let freqs = Tensor::from_vec(freqs, (1, half), t.device())?;
    let args = t
        .to_dtype(DType::F32)?
        .unsqueeze(1)?
        .broadcast_mul(&freqs)?;
    Tensor::cat(&[args.cos()?, args.sin()?], 1)
}

/// The denoiser network.
pub struct Denoiser {
    cfg: DenoiserConfig,
    arch: Arch,
    time1: Linear,
    time2: Linear,
    text_in: Linear,
    text_layers: Vec<EncoderLayer>,
    text_tokens: Linear,
    /// The pooled text's part of the embedding (None: [`DenoiserConfig::text_time`] off).
    text_emb: Option<Linear>,
    text_ln: Option<candle_nn::LayerNorm>,
    image_token: Linear,
    image_emb: Linear,
    joint_embed: Linear,
    pos: Tensor,
    /// Row of `pos` the first frame takes (1 when MDM's sinusoidal table also covers its token).
    pos_offset: usize,
    /// Dropout is on (set by the trainer).
    training: AtomicBool,
    /// The fused pass's transposed weights, built on its first call ([`fast::Weights`]).
    fused: std::sync::Mutex<Option<std::sync::Arc<fast::Weights>>>,
    retrieved_embed: Option<Linear>,
    /// The retrieved-motion encoder (ReMoDiffuse with [`DenoiserConfig::retrieval`]).
    retrieval: Option<retrieval::RetrievalEncoder>,
    object: Option<text2hoi::ObjectBranch>,
    body: Body,
    out: Linear,
}

impl Denoiser {
    /// Builds the network of family `arch` for `feats` values per frame, text tokens of width
    /// `text_dim` and image features of width `image_dim`, with parameters under `vb`.
    pub fn new(
        cfg: &DenoiserConfig,
        arch: Arch,
        feats: usize,
        text_dim: usize,
        image_dim: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let (c, e) = (cfg.latent, cfg.time_embed);
        let style = cfg.encoder_style();
        let text_ff = match cfg.text_ff {
            0 => cfg.text_latent * 2,
            f => f,
        };
        let text_layers = (0..cfg.text_layers)
            .map(|i| {
                EncoderLayer::new(
                    cfg.text_latent,
                    4.min(cfg.text_latent / 16).max(1),
                    text_ff,
                    style,
                    vb.pp(format!("text_encoder.{i}")),
                )
            })
            .collect::<Result<_>>()?;
        let pos_offset = usize::from(arch == Arch::Mdm && cfg.positions == Positions::Sinusoidal);
        let pos = match cfg.positions {
            Positions::Learned => vb.get_with_hints(
                (cfg.max_frames, c),
                "sequence_embedding",
                candle_nn::Init::Randn {
                    mean: 0.0,
                    stdev: 1.0,
                },
            )?,
            Positions::Sinusoidal => {
                let rows = cfg.max_frames + pos_offset;
                Tensor::from_vec(sinusoidal_positions(rows, c), (rows, c), vb.device())?
                    .to_dtype(vb.dtype())?
            }
        };
        // New variables only when the option is on, so checkpoints from before it still load.
        let retr = arch == Arch::ReMoDiffuse && cfg.retrieval.is_some();
        let decoder = |name: &str, retr: bool| -> Result<(Vec<EfficientAttention>, Vec<Ffn>)> {
            Ok((
                (0..cfg.layers)
                    .map(|i| {
                        EfficientAttention::new(
                            c,
                            cfg.heads,
                            e,
                            cfg.split_kv,
                            retr,
                            vb.pp(format!("decoder.{i}.{name}")),
                        )
                    })
                    .collect::<Result<_>>()?,
                (0..cfg.layers)
                    .map(|i| Ffn::new(c, cfg.ff, e, cfg.gelu, vb.pp(format!("decoder.{i}.ffn"))))
                    .collect::<Result<_>>()?,
            ))
        };
        let body = match arch {
            Arch::Sight | Arch::ReMoDiffuse => {
                let (attn, ffn) = decoder("sa", retr)?;
                let conv = match cfg.temporal_kernel {
                    0 => Vec::new(),
                    k => (0..cfg.layers)
                        .map(|i| TemporalConv::new(c, k, e, vb.pp(format!("decoder.{i}.conv"))))
                        .collect::<Result<_>>()?,
                };
                Body::Decoder { attn, conv, ffn }
            }
            Arch::Mdm => Body::Encoder {
                token: linear(e, c, vb.pp("cond_token"))?,
                layers: (0..cfg.layers)
                    .map(|i| {
                        EncoderLayer::new(
                            c,
                            cfg.heads,
                            cfg.ff,
                            style,
                            vb.pp(format!("encoder.{i}")),
                        )
                    })
                    .collect::<Result<_>>()?,
            },
            Arch::MotionDiffuse => {
                let (sa, ffn) = decoder("sa", false)?;
                let ca = (0..cfg.layers)
                    .map(|i| {
                        EfficientAttention::new(
                            c,
                            cfg.heads,
                            e,
                            false,
                            false,
                            vb.pp(format!("decoder.{i}.ca")),
                        )
                    })
                    .collect::<Result<_>>()?;
                Body::SelfCross { sa, ca, ffn }
            }
            Arch::Text2Hoi => {
                let hand = crate::motion::HAND_JOINTS * crate::motion::pack::SLOT;
                if feats < 2 * hand + 1 {
                    candle_core::bail!(
                        "Text2HOI needs both hands and an object in the layout ({feats} values per frame)"
                    );
                }
                Body::Text2Hoi(text2hoi::Body::new(
                    c,
                    cfg.heads,
                    cfg.ff,
                    cfg.layers,
                    e,
                    hand,
                    feats - 2 * hand,
                    style,
                    vb.pp("texthom"),
                )?)
            }
        };
        Ok(Denoiser {
            cfg: cfg.clone(),
            arch,
            time1: linear(c, e, vb.pp("time_embed.0"))?,
            time2: linear(e, e, vb.pp("time_embed.2"))?,
            text_in: linear(text_dim, cfg.text_latent, vb.pp("text_pre_proj"))?,
            text_layers,
            text_tokens: linear(cfg.text_latent, c, vb.pp("text_proj"))?,
            text_emb: if cfg.text_time {
                Some(linear(cfg.text_latent, e, vb.pp("text_emb"))?)
            } else {
                None
            },
            text_ln: if cfg.text_final_norm {
                Some(candle_nn::layer_norm(
                    cfg.text_latent,
                    1e-5,
                    vb.pp("text_ln"),
                )?)
            } else {
                None
            },
            image_token: linear(image_dim, c, vb.pp("image_proj"))?,
            image_emb: linear(image_dim, e, vb.pp("image_emb"))?,
            joint_embed: linear(feats, c, vb.pp("joint_embed"))?,
            pos,
            pos_offset,
            training: AtomicBool::new(false),
            fused: Default::default(),
            retrieved_embed: if arch == Arch::ReMoDiffuse && !retr {
                Some(linear(feats, c, vb.pp("retrieved_embed"))?)
            } else {
                None
            },
            retrieval: match (&cfg.retrieval, retr) {
                (Some(rc), true) => Some(retrieval::RetrievalEncoder::new(
                    rc,
                    c,
                    cfg.heads,
                    cfg.ff,
                    cfg.gelu,
                    cfg.max_frames,
                    feats,
                    text_dim,
                    vb.pp("retrieval"),
                )?),
                _ => None,
            },
            object: if arch == Arch::Text2Hoi {
                Some(text2hoi::ObjectBranch::new(
                    cfg.text_latent,
                    e,
                    vb.pp("object"),
                )?)
            } else {
                None
            },
            body,
            out: zero_linear(c, feats, vb.pp("out"))?,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &DenoiserConfig {
        &self.cfg
    }

    /// The network family.
    pub fn arch(&self) -> Arch {
        self.arch
    }

    /// Turns training behaviour (dropout) on or off (and drops the sampling pass's weight
    /// copies: a trainer changes the weights).
    pub fn set_training(&self, on: bool) {
        self.training.store(on, Ordering::Relaxed);
        self.weights_changed();
    }

    /// Drops the copies of the weights the fused sampling pass keeps; whoever sets a parameter
    /// of a network that has sampled calls this (the optimiser's step, a checkpoint load).
    pub fn weights_changed(&self) {
        *self.fused.lock().unwrap_or_else(|e| e.into_inner()) = None;
    }

    /// Whether training behaviour (dropout) is on.
    pub fn training(&self) -> bool {
        self.training.load(Ordering::Relaxed)
    }

    /// Condition tokens `(B, N, C)`, their mask `(B, N)`, the condition part of the embedding
    /// `(B, E)` and the retrieved tokens ([`Encoded`]). Depends only on the conditions, so
    /// samplers compute it once per request.
    pub fn encode_conditions(&self, c: &Conditions) -> Result<Encoded> {
        let (t, pooled) = self.text_features(c)?;
        let has_text = c.text_mask.max(D::Minus1)?.unsqueeze(1)?;
        let im = c.image_mask.unsqueeze(1)?;
        let second = match &self.object {
            // Text2HOI conditions on the object's geometry and contact, not on the image.
            Some(branch) => {
                let points = c.object.as_ref().ok_or_else(|| {
                    candle_core::Error::Msg(
                        "Text2HOI needs the object's point cloud (its mesh)".into(),
                    )
                })?;
                branch.embedding(points, &pooled, c.contact.as_ref())?
            }
            None => self.image_emb.forward(&c.image)?,
        };
        let mut emb = second.broadcast_mul(&im)?;
        if let Some(text_emb) = &self.text_emb {
            emb = (emb + text_emb.forward(&pooled)?.broadcast_mul(&has_text)?)?;
        }
        let mut tokens = vec![
            self.text_tokens.forward(&t)?,
            self.image_token.forward(&c.image)?.unsqueeze(1)?,
        ];
        let mut mask = vec![c.text_mask.clone(), c.image_mask.unsqueeze(1)?];
        let mut retr = None;
        if let Some(enc) = &self.retrieval {
            let r = c.retrieved.as_ref().ok_or_else(|| {
                candle_core::Error::Msg("this ReMoDiffuse network needs retrieved motions".into())
            })?;
            retr = Some(enc.forward(r, c.text.dim(0)?)?);
        } else if let (Some(r), Some(embed)) = (&c.retrieved, &self.retrieved_embed) {
            let r = &r.motions;
            let (b, n, f, _) = r.dims4()?;
            let stride = f.div_ceil(RETRIEVED_TOKENS).max(1);
            let idx: Vec<u32> = (0..f).step_by(stride).map(|i| i as u32).collect();
            let keep = Tensor::new(idx.as_slice(), r.device())?;
            let sub = r.index_select(&keep, 2)?; // (B, R, F', feats)
            let pos = self
                .pos
                .narrow(0, self.pos_offset, f)?
                .index_select(&keep, 0)?; // (F', C)
            let tok = embed.forward(&sub)?.broadcast_add(&pos)?.reshape((
                b,
                n * idx.len(),
                self.cfg.latent,
            ))?;
            mask.push(has_text.broadcast_as((b, n * idx.len()))?.contiguous()?);
            tokens.push(tok);
        }
        Ok((Tensor::cat(&tokens, 1)?, Tensor::cat(&mask, 1)?, emb, retr))
    }

    /// Text2HOI's estimated contact map `(B, P)` for the conditions' object (None for other
    /// families).
    pub fn contact_map(&self, c: &Conditions) -> Result<Option<Tensor>> {
        let (Some(branch), Some(points)) = (&self.object, &c.object) else {
            return Ok(None);
        };
        let (_, pooled) = self.text_features(c)?;
        Ok(Some(branch.contact_map(points, &pooled)?))
    }

    /// The text encoder's tokens `(B, L, Dt)` and their masked mean `(B, Dt)`.
    fn text_features(&self, c: &Conditions) -> Result<(Tensor, Tensor)> {
        let mut t = self.text_in.forward(&c.text)?;
        for l in &self.text_layers {
            t = l.forward(&t, &c.text_mask, self.training())?;
        }
        if let Some(ln) = &self.text_ln {
            t = ln.forward(&t)?;
        }
        let m = c.text_mask.unsqueeze(D::Minus1)?;
        let count = m.sum(1)?.clamp(1.0, f64::MAX)?;
        let pooled = t.broadcast_mul(&m)?.sum(1)?.broadcast_div(&count)?; // masked mean
        Ok((t, pooled))
    }

    /// Predicts x0 `(B, F, feats)` from noisy `x` `(B, F, feats)` at timesteps `t` `(B,)`, with
    /// encoded conditions from [`Denoiser::encode_conditions`] and a frame mask `(B, F)`.
    pub fn forward_encoded(
        &self,
        x: &Tensor,
        t: &Tensor,
        cond: &Encoded,
        frame_mask: &Tensor,
    ) -> Result<Tensor> {
        let (_, f, _) = x.dims3()?;
        if f > self.cfg.max_frames {
            candle_core::bail!(
                "{f} frames exceed the model's {} frames",
                self.cfg.max_frames
            );
        }
        let te = self.time2.forward(&candle_nn::ops::silu(
            &self
                .time1
                .forward(&timestep_embedding(t, self.cfg.latent)?)?,
        )?)?;
        let emb = (te + &cond.2)?;
        let train = self.training();
        if let Body::Text2Hoi(body) = &self.body {
            return body.forward(x, &emb, frame_mask, train);
        }
        let mut h = self
            .joint_embed
            .forward(x)?
            .broadcast_add(&self.pos.narrow(0, self.pos_offset, f)?.unsqueeze(0)?)?;
        match &self.body {
            Body::Decoder { attn, conv, ffn } => {
                for (i, (a, ff)) in attn.iter().zip(ffn).enumerate() {
                    h = a.forward(&h, frame_mask, &cond.0, &cond.1, cond.3.as_ref(), &emb)?;
                    if let Some(cv) = conv.get(i) {
                        h = cv.forward(&h, frame_mask, &emb)?;
                    }
                    h = ff.forward(&h, &emb)?;
                }
            }
            Body::Encoder { token, layers } => {
                let mut tok = token.forward(&emb)?.unsqueeze(1)?;
                if self.pos_offset == 1 {
                    tok = tok.broadcast_add(&self.pos.narrow(0, 0, 1)?.unsqueeze(0)?)?;
                }
                let mut z = Tensor::cat(&[&tok, &h], 1)?;
                z = self::layers::dropout(&z, self.cfg.dropout as f32, train)?;
                let mask =
                    Tensor::cat(&[&frame_mask.narrow(1, 0, 1)?.ones_like()?, frame_mask], 1)?;
                for l in layers {
                    z = l.forward(&z, &mask, train)?;
                }
                h = z.narrow(1, 1, f)?;
            }
            Body::SelfCross { sa, ca, ffn } => {
                let (b, c) = (h.dim(0)?, self.cfg.latent);
                let none = Tensor::zeros((b, 0, c), h.dtype(), h.device())?;
                let none_mask = Tensor::zeros((b, 0), DType::F32, h.device())?;
                for ((s, x), ff) in sa.iter().zip(ca).zip(ffn) {
                    h = s.forward(&h, frame_mask, &none, &none_mask, None, &emb)?;
                    h = x.cross(&h, &cond.0, &cond.1, &emb)?;
                    h = ff.forward(&h, &emb)?;
                }
            }
            Body::Text2Hoi(_) => unreachable!("returned above"),
        }
        self.out.forward(&h)
    }

    /// [`Denoiser::forward_encoded`] for sampling, without autograd: one fused pass per block
    /// on the CPU for the decoder bodies (`fast`), else the candle graph.
    pub fn forward_inference(
        &self,
        x: &Tensor,
        t: &Tensor,
        cond: &Encoded,
        frame_mask: &Tensor,
    ) -> Result<Tensor> {
        if std::env::var_os("SIGHT_UNFUSED").is_none()
            && let Some(y) = fast::forward(self, x, t, cond, frame_mask)?
        {
            return Ok(y);
        }
        self.forward_encoded(x, t, cond, frame_mask)
    }

    /// [`Denoiser::encode_conditions`] then [`Denoiser::forward_encoded`].
    pub fn forward(
        &self,
        x: &Tensor,
        t: &Tensor,
        c: &Conditions,
        frame_mask: &Tensor,
    ) -> Result<Tensor> {
        let enc = self.encode_conditions(c)?;
        self.forward_encoded(x, t, &enc, frame_mask)
    }

    /// Multiply-accumulate count of one forward pass for one sample of `frames` frames with `n_cond`
    /// condition tokens (linear layers, attention products and the temporal convolution's taps;
    /// element-wise ops left out).
    pub fn macs(&self, feats: usize, frames: usize, n_cond: usize) -> u64 {
        let (c, e, h) = (
            self.cfg.latent as u64,
            self.cfg.time_embed as u64,
            self.cfg.heads as u64,
        );
        let (f, n, ff) = (frames as u64, n_cond as u64, self.cfg.ff as u64);
        let dh = c / h;
        let per_layer = f * c * c // query
            + 2 * (f + n) * c * c // key, value
            + (2 * f + n) * h * dh * dh // k^T v over N + F tokens, then q attn over F
            + f * c * ff * 2 // ffn
            + 2 * (2 * e * c + f * c * c); // two stylization blocks
        // The temporal convolution: its taps and a third stylization block per layer.
        let conv = match (self.arch, self.cfg.temporal_kernel as u64) {
            (Arch::Sight | Arch::ReMoDiffuse, k) if k > 0 => f * c * k + 2 * e * c + f * c * c,
            _ => 0,
        };
        f * feats as u64 * c * 2 + self.cfg.layers as u64 * (per_layer + conv) + c * e + e * e
    }
}
