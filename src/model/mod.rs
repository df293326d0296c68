//! A SIGHT-Fusion model as trained and shipped: its configuration, encoders, denoiser and
//! normalisation statistics, with checkpoint I/O ([`checkpoint`]) and inference helpers.
//!
//! Generated motions are in the *normalised wrist frame*: the axes of the input image's camera
//! optical frame (+x right, +y down, +z forward), origin at the right wrist's first-frame position.

pub mod checkpoint;
pub mod infer;
pub mod output;

use crate::denoiser::{Conditions, Denoiser, DenoiserConfig};
use crate::diffusion::{DiffusionConfig, Schedule};
use crate::encode::builtin::{BuiltinImage, BuiltinText};
use crate::encode::pretrained::{ClipText, SiglipImage};
use crate::encode::{EncoderSpec, ImageEncoder, ImageSpec, TextEncoder, TextSpec};
use crate::motion::normalize::NormStats;
use crate::motion::pack::Layout;
use crate::vision::CropConfig;
use anyhow::{Result, anyhow};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The `format` of a model config.
pub const MODEL_FORMAT: &str = "sight-model";
/// The model format version this build reads and writes.
pub const MODEL_VERSION: u32 = 1;

/// What the training data said about a task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskInfo {
    /// Whether the task's object is articulated.
    pub articulated: bool,
    /// Share of its training sequences with two hands.
    pub two_hands: f64,
    /// Training sequences.
    pub count: usize,
}

/// Where the training data came from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataFingerprint {
    /// Dataset directory as given.
    pub dir: String,
    /// Training sequences used.
    pub sequences: usize,
    /// FNV-1a hash of the dataset index file.
    pub index_hash: String,
}

/// Everything about a model except its weights (`config.json` of a checkpoint).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Always "sight-model".
    pub format: String,
    /// Format version.
    pub version: u32,
    /// Architecture ("sight").
    pub arch: String,
    /// Denoiser sizes.
    pub denoiser: DenoiserConfig,
    /// Diffusion schedule.
    pub diffusion: DiffusionConfig,
    /// Slot layout of the motion tensor.
    pub layout: Layout,
    /// Frames per sequence.
    pub frames: usize,
    /// Frames per second.
    pub fps: f64,
    /// Encoders trained with.
    pub encoders: EncoderSpec,
    /// Wrist crop.
    pub crop: CropConfig,
    /// Default classifier-free guidance scale.
    pub cfg_scale: f64,
    /// Mean shape coefficients of the training hands (used for outputs).
    pub betas: [f64; crate::motion::BETAS],
    /// Tasks seen in training.
    pub tasks: BTreeMap<String, TaskInfo>,
    /// Training data.
    pub data: DataFingerprint,
    /// Completed epochs.
    pub epoch: usize,
    /// Completed optimiser steps.
    pub step: usize,
}

impl ModelConfig {
    /// Values per frame of the motion tensor.
    pub fn features(&self) -> usize {
        self.layout.features()
    }
}

/// The pretrained encoders a user supplies for a model that uses them.
#[derive(Clone, Debug, Default)]
pub struct PretrainedPaths {
    /// CLIP directory or hub name.
    pub clip: Option<String>,
    /// SigLIP directory or hub name.
    pub siglip: Option<String>,
}

/// A model ready to train or sample.
pub struct SightModel {
    /// Configuration.
    pub cfg: ModelConfig,
    /// Trainable parameters (denoiser and built-in encoders).
    pub varmap: VarMap,
    /// The denoiser.
    pub denoiser: Denoiser,
    /// Text encoder.
    pub text: Box<dyn TextEncoder>,
    /// Image encoder.
    pub image: Box<dyn ImageEncoder>,
    /// Normalisation statistics of the motion features.
    pub stats: NormStats,
    /// Diffusion schedule.
    pub schedule: Schedule,
    /// Device.
    pub device: Device,
}

impl SightModel {
    /// Builds a model with freshly initialised parameters. Pretrained encoders are loaded from
    /// `pretrained` when the config asks for them, and must match the recorded fingerprints.
    pub fn new(cfg: ModelConfig, stats: NormStats, pretrained: &PretrainedPaths) -> Result<SightModel> {
        if stats.features() != cfg.features() {
            return Err(anyhow!("statistics have {} features but the layout has {}", stats.features(), cfg.features()));
        }
        let device = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &device);
        let (text, text_spec): (Box<dyn TextEncoder>, TextSpec) = match &cfg.encoders.text {
            TextSpec::Builtin { vocab, dim, max_tokens } => (Box::new(BuiltinText::new(vocab, *dim, *max_tokens, vb.pp("text"))?), cfg.encoders.text.clone()),
            TextSpec::Clip { name, .. } => {
                let src = pretrained.clip.clone().unwrap_or_else(|| name.clone());
                let (m, spec) = ClipText::load(&src, &device)?;
                (Box::new(m), spec)
            }
        };
        let (image, image_spec): (Box<dyn ImageEncoder>, ImageSpec) = match &cfg.encoders.image {
            ImageSpec::Builtin { size, dim } => (Box::new(BuiltinImage::new(*size, *dim, vb.pp("image"))?), cfg.encoders.image.clone()),
            ImageSpec::Siglip { name, .. } => {
                let src = pretrained.siglip.clone().unwrap_or_else(|| name.clone());
                let (m, spec) = SiglipImage::load(&src, &device)?;
                (Box::new(m), spec)
            }
        };
        cfg.encoders.require_same(&EncoderSpec { text: text_spec, image: image_spec }).map_err(|e| anyhow!(e))?;
        let denoiser = Denoiser::new(&cfg.denoiser, cfg.features(), text.dim(), image.dim(), vb.pp("denoiser"))?;
        let schedule = Schedule::new(&cfg.diffusion);
        Ok(SightModel { cfg, varmap, denoiser, text, image, stats, schedule, device })
    }

    /// Encodes task texts and crops `(B, 3, S, S)` into denoiser conditions (all present).
    pub fn conditions(&self, texts: &[&str], crops: &Tensor) -> Result<Conditions> {
        let t = self.text.encode(texts)?;
        let image = self.image.encode(crops)?;
        let image_mask = Tensor::ones(texts.len(), DType::F32, &self.device)?;
        Ok(Conditions { text: t.tokens, text_mask: t.mask, image, image_mask })
    }

    /// Number of trainable parameters.
    pub fn parameters(&self) -> usize {
        self.varmap.all_vars().iter().map(|v| v.elem_count()).sum()
    }
}

/// FNV-1a of bytes, as hex.
pub fn fnv_hex(bytes: &[u8]) -> String {
    format!("{:016x}", crate::util::fnv1a(crate::util::FNV_OFFSET, bytes))
}
