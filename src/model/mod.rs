//! A SIGHT-Fusion model as trained and shipped: its configuration, encoders, denoiser and
//! normalisation statistics, with checkpoint I/O ([`checkpoint`]) and inference helpers.
//!
//! Generated motions are in the *normalised wrist frame*: the axes of the input image's camera
//! optical frame (+x right, +y down, +z forward), origin at the right wrist's first-frame position.

pub mod checkpoint;
pub mod infer;
pub mod output;
pub mod present;
pub mod refine;
pub mod sanity;

use crate::denoiser::{Arch, Conditions, Denoiser, DenoiserConfig};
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
    /// Network family.
    pub arch: Arch,
    /// Whether the crop image conditions the model (false for the text-only baselines).
    #[serde(default = "yes")]
    pub image_cond: bool,
    /// Whether the task text conditions the model (false for a model trained on the image alone,
    /// Table 3's "Img." rows).
    #[serde(default = "yes")]
    pub text_cond: bool,
    /// ReMoDiffuse's retrieval bank: per task, the training sequences whose motions it holds.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub bank: Vec<BankTask>,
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
    /// The hand model of the training data (absent in older checkpoints: the built-in hand).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hand_model: Option<crate::hand::model_id::HandModelId>,
    /// Completed epochs.
    pub epoch: usize,
    /// Completed optimiser steps.
    pub step: usize,
    /// Text2HOI's second stage, when trained (`train::refiner`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refiner: Option<crate::denoiser::refiner::RefinerConfig>,
    /// The present-state head ([`present`]), when trained with one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub present: Option<present::PresentConfig>,
    /// The axes the model's motions are in (camera axes in older checkpoints).
    #[serde(default, skip_serializing_if = "is_camera")]
    pub axes: crate::motion::normalize::Axes,
}

fn is_camera(a: &crate::motion::normalize::Axes) -> bool {
    *a == crate::motion::normalize::Axes::Camera
}

fn yes() -> bool {
    true
}

/// One task's entries of a retrieval bank.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BankTask {
    /// Task text.
    pub task: String,
    /// Training sequence ids, in the order of the bank tensor's rows.
    pub ids: Vec<String>,
}

impl ModelConfig {
    /// The name of the model in tables: the family's, with "-I" for an image-conditioned baseline.
    pub fn label(&self) -> String {
        match (self.arch, self.image_cond, self.text_cond) {
            (Arch::Text2Hoi, ..) => Arch::Text2Hoi.label().into(),
            (Arch::Sight, true, true) => Arch::Sight.label().into(),
            (Arch::Sight, false, _) => "SIGHT-Fusion (text only)".into(),
            (Arch::Sight, true, false) => "SIGHT-Fusion (image only)".into(),
            (a, true, false) => format!("{} (image only)", a.label()),
            (a, true, true) => format!("{}-I", a.label()),
            (a, false, _) => a.label().into(),
        }
    }

    /// The hand model the model was trained with (the built-in hand when not recorded).
    pub fn hand_model(&self) -> crate::hand::model_id::HandModelId {
        self.hand_model.clone().unwrap_or_default()
    }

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
    /// ReMoDiffuse's retrieval bank: per entry of `cfg.bank`, standardised motions `(n, F, feats)`.
    pub bank: Vec<Tensor>,
    /// Text2HOI's refiner (its variables are in `varmap` under `refiner.`).
    pub refiner: Option<crate::denoiser::refiner::Refiner>,
    /// The hands the refiner poses (f32); the built-in pair unless set ([`SightModel::set_hands`]).
    pub hands: std::sync::OnceLock<crate::hand::pair::HandPair>,
    /// The present-state head, when the config has one.
    pub present: Option<present::PresentHead>,
}

impl SightModel {
    /// Builds a model with freshly initialised parameters. Pretrained encoders are loaded from
    /// `pretrained` when the config asks for them, and must match the recorded fingerprints.
    pub fn new(
        cfg: ModelConfig,
        stats: NormStats,
        pretrained: &PretrainedPaths,
    ) -> Result<SightModel> {
        if stats.features() != cfg.features() {
            return Err(anyhow!(
                "statistics have {} features but the layout has {}",
                stats.features(),
                cfg.features()
            ));
        }
        let device = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &device);
        let (text, text_spec): (Box<dyn TextEncoder>, TextSpec) = match &cfg.encoders.text {
            TextSpec::Builtin {
                vocab,
                dim,
                max_tokens,
            } => (
                Box::new(BuiltinText::new(vocab, *dim, *max_tokens, vb.pp("text"))?),
                cfg.encoders.text.clone(),
            ),
            TextSpec::Clip { name, .. } => {
                let src = pretrained.clip.clone().unwrap_or_else(|| name.clone());
                let (m, spec) = ClipText::load(&src, &device)?;
                (Box::new(m), spec)
            }
        };
        let (image, image_spec): (Box<dyn ImageEncoder>, ImageSpec) = match &cfg.encoders.image {
            ImageSpec::Builtin { size, dim, spatial } => (
                Box::new(BuiltinImage::new(*size, *dim, *spatial, vb.pp("image"))?),
                cfg.encoders.image.clone(),
            ),
            ImageSpec::Siglip { name, .. } => {
                let src = pretrained.siglip.clone().unwrap_or_else(|| name.clone());
                let (m, spec) = SiglipImage::load(&src, &device)?;
                (Box::new(m), spec)
            }
        };
        cfg.encoders
            .require_same(&EncoderSpec {
                text: text_spec,
                image: image_spec,
            })
            .map_err(|e| anyhow!(e))?;
        let denoiser = Denoiser::new(
            &cfg.denoiser,
            cfg.arch,
            cfg.features(),
            text.dim(),
            image.dim(),
            vb.pp("denoiser"),
        )?;
        let schedule = Schedule::new(&cfg.diffusion);
        let refiner = cfg
            .refiner
            .as_ref()
            .map(|r| crate::denoiser::refiner::Refiner::new(r, vb.pp("refiner")))
            .transpose()?;
        let present = cfg
            .present
            .as_ref()
            .map(|p| {
                present::PresentHead::new(
                    p,
                    &cfg.layout,
                    cfg.axes,
                    &stats,
                    image.dim(),
                    text.dim(),
                    vb.pp("present"),
                )
            })
            .transpose()?;
        Ok(SightModel {
            cfg,
            varmap,
            denoiser,
            text,
            image,
            stats,
            schedule,
            device,
            bank: Vec::new(),
            refiner,
            hands: std::sync::OnceLock::new(),
            present,
        })
    }

    /// Encodes task texts and crops `(B, 3, S, S)` into denoiser conditions (the image only if the
    /// model is image-conditioned; retrieved motions for ReMoDiffuse).
    pub fn conditions(&self, texts: &[&str], crops: &Tensor) -> Result<Conditions> {
        let t = self.text.encode(texts)?;
        let image = self.image.encode(crops)?;
        // Before `text_mask` consumes the mask: the retrieved text is the raw encoder output.
        let retrieved = self.retrieve(texts, &t.tokens, &t.mask, &[], None)?;
        Ok(Conditions {
            text: t.tokens,
            text_mask: self.text_mask(t.mask)?,
            image,
            image_mask: self.image_mask(texts.len())?,
            retrieved,
            object: None,
            contact: None,
        })
    }

    /// The text mask as the model uses it: as encoded, or zeros for a model trained without text.
    pub fn text_mask(&self, mask: Tensor) -> Result<Tensor> {
        Ok(if self.cfg.text_cond {
            mask
        } else {
            mask.zeros_like()?
        })
    }

    /// The image mask of a batch of `b`: ones, or zeros for a text-only model.
    pub fn image_mask(&self, b: usize) -> Result<Tensor> {
        Ok(Tensor::full(
            if self.cfg.image_cond { 1f32 } else { 0f32 },
            b,
            &self.device,
        )?)
    }

    /// ReMoDiffuse's retrieved motions `(B, 2, F, feats)` for tasks (None for other families),
    /// with their entry's text: the query's own `tokens` / `mask` (raw encoder output) where the
    /// entry is the task's, else the entry's task encoded. The bank entry is the task's own, else
    /// the one whose text feature is closest in cosine. Training passes each example's id in
    /// `exclude` (its own motion is not retrieved) and an `rng` to draw two of the entry's
    /// motions (distinct on the retrieval path, as the official top-2); inference takes the
    /// first two.
    pub fn retrieve(
        &self,
        texts: &[&str],
        tokens: &Tensor,
        mask: &Tensor,
        exclude: &[&str],
        mut rng: Option<&mut dyn rand::RngCore>,
    ) -> Result<Option<crate::denoiser::Retrieved>> {
        if self.cfg.arch != Arch::ReMoDiffuse {
            return Ok(None);
        }
        if self.bank.is_empty() {
            return Err(anyhow!(
                "this ReMoDiffuse model has an empty retrieval bank"
            ));
        }
        if tokens.dim(0)? != texts.len() || mask.dim(0)? != texts.len() {
            return Err(anyhow!(
                "{} texts with {} token rows",
                texts.len(),
                tokens.dim(0)?
            ));
        }
        let encoder = self.cfg.denoiser.retrieval.is_some();
        let (mut rows, mut text, mut text_mask) = (Vec::new(), Vec::new(), Vec::new());
        for (i, task) in texts.iter().enumerate() {
            let e = match self.cfg.bank.iter().position(|b| b.task == *task) {
                Some(e) => e,
                None => self.nearest_bank_task(task)?,
            };
            let ids = &self.cfg.bank[e].ids;
            let mut pool: Vec<usize> = (0..ids.len())
                .filter(|&k| exclude.get(i).is_none_or(|x| ids[k] != *x))
                .collect();
            if pool.is_empty() {
                pool = (0..ids.len()).collect();
            }
            let pick: Vec<u32> = match rng.as_deref_mut() {
                // A partial Fisher-Yates shuffle: two distinct motions unless the pool has one.
                Some(r) if encoder => {
                    let n = pool.len().min(2);
                    for j in 0..n {
                        let s = rand::Rng::random_range(r, j..pool.len());
                        pool.swap(j, s);
                    }
                    (0..2).map(|k| pool[k % n] as u32).collect()
                }
                // The raw-token path keeps its draws with replacement (and so its seeds' runs).
                Some(r) => (0..2)
                    .map(|_| pool[rand::Rng::random_range(r, 0..pool.len())] as u32)
                    .collect(),
                None => (0..2).map(|k| pool[k % pool.len()] as u32).collect(),
            };
            rows.push(self.bank[e].index_select(&Tensor::new(pick.as_slice(), &self.device)?, 0)?);
            if !encoder {
                continue;
            }
            if self.cfg.bank[e].task == *task {
                text.push(tokens.get(i)?);
                text_mask.push(mask.get(i)?);
            } else {
                let f = self.text.encode(&[self.cfg.bank[e].task.as_str()])?;
                text.push(f.tokens.squeeze(0)?);
                text_mask.push(f.mask.squeeze(0)?);
            }
        }
        let b = texts.len();
        let (text, text_mask) = if encoder {
            // A model trained without text sees none through the retrieval either.
            (
                Tensor::stack(&text, 0)?,
                self.text_mask(Tensor::stack(&text_mask, 0)?)?,
            )
        } else {
            // The raw-token path reads only the motions.
            (tokens.clone(), mask.clone())
        };
        Ok(Some(crate::denoiser::Retrieved {
            motions: Tensor::stack(&rows, 0)?,
            text,
            text_mask,
            mask: Tensor::ones(b, DType::F32, &self.device)?,
        }))
    }

    fn nearest_bank_task(&self, task: &str) -> Result<usize> {
        let pooled = |t: &[&str]| -> Result<Tensor> {
            let f = self.text.encode(t)?;
            let m = f.mask.unsqueeze(2)?;
            Ok(f.tokens
                .broadcast_mul(&m)?
                .sum(1)?
                .broadcast_div(&m.sum(1)?.clamp(1.0, f64::MAX)?)?)
        };
        let names: Vec<&str> = self.cfg.bank.iter().map(|b| b.task.as_str()).collect();
        let q = pooled(&[task])?;
        let k = pooled(&names)?;
        let cos = k.matmul(&q.t()?)?.squeeze(1)?.broadcast_div(
            &(k.sqr()?.sum(1)?.sqrt()? * q.sqr()?.sum_all()?.sqrt()?.to_scalar::<f32>()? as f64)?
                .clamp(1e-12, f64::MAX)?,
        )?;
        Ok(cos.argmax(0)?.to_scalar::<u32>()? as usize)
    }

    /// Number of trainable parameters.
    pub fn parameters(&self) -> usize {
        self.varmap.all_vars().iter().map(|v| v.elem_count()).sum()
    }
}

/// FNV-1a of bytes, as hex.
pub fn fnv_hex(bytes: &[u8]) -> String {
    format!(
        "{:016x}",
        crate::util::fnv1a(crate::util::FNV_OFFSET, bytes)
    )
}
