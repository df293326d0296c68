//! Text and image encoders behind one interface, and the record of which ones a model uses.
//!
//! - Built-in (the default, [`builtin`]): a word-level embedding over the task vocabulary and a small
//!   CNN over the wrist crop, trained together with the denoiser; no downloads.
//! - Pretrained and frozen, as the paper ([`pretrained`]): the CLIP ViT-B/32 text tower and the
//!   SigLIP base-patch16-224 vision tower, loaded offline from a local directory or the Hugging Face
//!   cache layout. Their features are cached per sequence ([`cache`]).
//! - Which known task a task text asks for ([`task_match`]).
//!
//! A checkpoint stores the [`EncoderSpec`]s it was trained with; loading it with other encoders fails.

pub mod builtin;
pub mod cache;
pub mod pretrained;
pub mod task_match;

use candle_core::{Result, Tensor};
use serde::{Deserialize, Serialize};

/// Text features of a batch: per-token features `(B, L, D)` and a mask `(B, L)` (1 = real token).
pub struct TextFeatures {
    /// Token features.
    pub tokens: Tensor,
    /// Token mask, f32.
    pub mask: Tensor,
}

/// A text encoder: task strings -> token features.
pub trait TextEncoder: Send + Sync {
    /// Encodes a batch of task texts.
    fn encode(&self, texts: &[&str]) -> Result<TextFeatures>;
    /// Token feature width D.
    fn dim(&self) -> usize;
}

/// An image encoder: wrist crops `(B, 3, S, S)` in `[0, 1]` -> features `(B, D)`.
pub trait ImageEncoder: Send + Sync {
    /// Encodes a batch of crops.
    fn encode(&self, crops: &Tensor) -> Result<Tensor>;
    /// Feature width D.
    fn dim(&self) -> usize;
    /// Crop side S the encoder expects.
    fn input_size(&self) -> u32;
}

/// Which text encoder a model uses.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum TextSpec {
    /// The built-in word embedding (weights live in the model checkpoint).
    Builtin {
        /// Known words; others map to the unknown token.
        vocab: Vec<String>,
        /// Embedding width.
        dim: usize,
        /// Tokens per text (longer texts are cut).
        max_tokens: usize,
    },
    /// CLIP's text tower, frozen.
    Clip {
        /// Model name, e.g. openai/clip-vit-base-patch32.
        name: String,
        /// Token feature width.
        dim: usize,
        /// Fingerprint of the weights file (size and content hash).
        fingerprint: String,
    },
}

/// Which image encoder a model uses.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum ImageSpec {
    /// The built-in CNN (weights live in the model checkpoint).
    Builtin {
        /// Crop side, pixels.
        size: u32,
        /// Output feature width.
        dim: usize,
        /// Keep the last feature map's layout (flattened into the output layer) instead of
        /// averaging it: where the object lies around the wrist survives into the feature.
        #[serde(default, skip_serializing_if = "std::ops::Not::not")]
        spatial: bool,
    },
    /// SigLIP's vision tower, frozen.
    Siglip {
        /// Model name, e.g. google/siglip-base-patch16-224.
        name: String,
        /// Feature width.
        dim: usize,
        /// Crop side, pixels.
        size: u32,
        /// Fingerprint of the weights file.
        fingerprint: String,
    },
}

/// Both encoders of a model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderSpec {
    /// Text encoder.
    pub text: TextSpec,
    /// Image encoder.
    pub image: ImageSpec,
}

impl EncoderSpec {
    /// Text token width.
    pub fn text_dim(&self) -> usize {
        match &self.text {
            TextSpec::Builtin { dim, .. } | TextSpec::Clip { dim, .. } => *dim,
        }
    }

    /// Image feature width.
    pub fn image_dim(&self) -> usize {
        match &self.image {
            ImageSpec::Builtin { dim, .. } | ImageSpec::Siglip { dim, .. } => *dim,
        }
    }

    /// Crop side the image encoder expects.
    pub fn crop_size(&self) -> u32 {
        match &self.image {
            ImageSpec::Builtin { size, .. } | ImageSpec::Siglip { size, .. } => *size,
        }
    }

    /// Errors unless `other` (what the user supplied) is the same encoder pair as `self` (what the
    /// checkpoint was trained with).
    pub fn require_same(&self, other: &EncoderSpec) -> std::result::Result<(), String> {
        let describe = |s: &EncoderSpec| {
            format!(
                "{} text + {} image",
                text_name(&s.text),
                image_name(&s.image)
            )
        };
        if self != other {
            return Err(format!(
                "the checkpoint was trained with {} but {} was supplied; use the encoders it was trained with",
                describe(self),
                describe(other)
            ));
        }
        Ok(())
    }
}

fn text_name(t: &TextSpec) -> String {
    match t {
        TextSpec::Builtin { .. } => "built-in".into(),
        TextSpec::Clip {
            name, fingerprint, ..
        } => format!("{name} ({fingerprint})"),
    }
}

fn image_name(t: &ImageSpec) -> String {
    match t {
        ImageSpec::Builtin { .. } => "built-in".into(),
        ImageSpec::Siglip {
            name, fingerprint, ..
        } => format!("{name} ({fingerprint})"),
    }
}
