//! The paper's frozen encoders, loaded offline: CLIP ViT-B/32's text tower (Radford et al. 2021) and
//! SigLIP base-patch16-224's vision tower (Zhai et al. 2023), through candle-transformers'
//! implementations, so checkpoints from the Hugging Face hub load without conversion.
//!
//! A model is found as a directory holding `config.json`, `model.safetensors` (and, for CLIP,
//! `tokenizer.json`), or by hub name in the Hugging Face cache layout
//! (`$HF_HUB_CACHE`, `$HF_HOME/hub` or `~/.cache/huggingface/hub`:
//! `models--ORG--NAME/snapshots/<rev>/`, `<rev>` from `refs/main`). Nothing is downloaded.

use super::{ImageEncoder, ImageSpec, TextEncoder, TextFeatures, TextSpec};
use anyhow::{Context, Result, anyhow, bail};
use candle_core::{DType, Device, Tensor};
use candle_nn::{Module, VarBuilder};
use candle_transformers::models::clip::text_model::{
    Activation, ClipTextConfig, ClipTextTransformer,
};
use candle_transformers::models::siglip;
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// Default hub names.
pub const CLIP_NAME: &str = "openai/clip-vit-base-patch32";
/// Default hub name of the SigLIP model.
pub const SIGLIP_NAME: &str = "google/siglip-base-patch16-224";

fn hub_cache() -> Option<PathBuf> {
    if let Ok(p) = std::env::var("HF_HUB_CACHE") {
        return Some(PathBuf::from(p));
    }
    if let Ok(p) = std::env::var("HF_HOME") {
        return Some(PathBuf::from(p).join("hub"));
    }
    std::env::var("HOME")
        .ok()
        .map(|h| PathBuf::from(h).join(".cache/huggingface/hub"))
}

/// Finds a model directory from a path or a hub name (see the module doc).
pub fn resolve(spec: &str) -> Result<PathBuf> {
    let p = Path::new(spec);
    if p.is_dir() {
        return Ok(p.to_path_buf());
    }
    let cache = hub_cache().ok_or_else(|| {
        anyhow!("'{spec}' is not a directory and no Hugging Face cache location is known")
    })?;
    let repo = cache.join(format!("models--{}", spec.replace('/', "--")));
    let snapshots = repo.join("snapshots");
    let rev = std::fs::read_to_string(repo.join("refs/main"))
        .ok()
        .map(|s| s.trim().to_string());
    let dir = match rev {
        Some(r) if snapshots.join(&r).is_dir() => snapshots.join(r),
        _ => std::fs::read_dir(&snapshots)
            .ok()
            .and_then(|mut d| d.find_map(|e| e.ok().map(|e| e.path()).filter(|p| p.is_dir())))
            .ok_or_else(|| anyhow!("'{spec}' is neither a directory nor in the Hugging Face cache at {} (it cannot be downloaded here)", repo.display()))?,
    };
    Ok(dir)
}

/// A short fingerprint of a weights file: its size and an FNV-1a hash of its first and last MiB.
pub fn fingerprint(path: &Path) -> Result<String> {
    use std::io::{Read, Seek, SeekFrom};
    let mut f =
        std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let len = f.metadata()?.len();
    let mut h = crate::util::FNV_OFFSET;
    let mut buf = vec![0u8; 1 << 20];
    for start in [0, len.saturating_sub(1 << 20)] {
        f.seek(SeekFrom::Start(start))?;
        let n = f.read(&mut buf)?;
        h = crate::util::fnv1a(h, &buf[..n]);
    }
    Ok(format!("{len}:{h:016x}"))
}

fn read_config(dir: &Path) -> Result<serde_json::Value> {
    let p = dir.join("config.json");
    let text =
        std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?;
    serde_json::from_str(&text).map_err(|e| anyhow!("{}: invalid JSON: {e}", p.display()))
}

fn weights(dir: &Path, device: &Device) -> Result<(VarBuilder<'static>, PathBuf)> {
    let p = dir.join("model.safetensors");
    if !p.is_file() {
        bail!("{}: no model.safetensors", dir.display());
    }
    // Reading the file rather than mapping it keeps a truncated file a clean error.
    let tensors = candle_core::safetensors::load(&p, device)
        .map_err(|e| anyhow!("{}: not a readable safetensors file: {e}", p.display()))?;
    Ok((VarBuilder::from_tensors(tensors, DType::F32, device), p))
}

/// The `text_config` section of a CLIP config (or a text-only config), with HF field names.
#[derive(Deserialize)]
struct HfClipText {
    vocab_size: usize,
    hidden_size: usize,
    intermediate_size: usize,
    num_hidden_layers: usize,
    num_attention_heads: usize,
    max_position_embeddings: usize,
    #[serde(default)]
    projection_dim: Option<usize>,
    #[serde(default)]
    hidden_act: Option<String>,
}

/// CLIP's text tower with its tokenizer.
pub struct ClipText {
    model: ClipTextTransformer,
    tokenizer: tokenizers::Tokenizer,
    max_len: usize,
    pad_id: u32,
    dim: usize,
    device: Device,
}

impl ClipText {
    /// Loads from a directory or hub name; returns the encoder and its spec for a checkpoint.
    pub fn load(spec: &str, device: &Device) -> Result<(ClipText, TextSpec)> {
        let dir = resolve(spec)?;
        let what = format!("CLIP text model {}", dir.display());
        let cfg = read_config(&dir)?;
        let section = cfg.get("text_config").cloned().unwrap_or(cfg);
        let hc: HfClipText =
            serde_json::from_value(section).map_err(|e| anyhow!("{what}: config.json: {e}"))?;
        if let Some(a) = &hc.hidden_act
            && a != "quick_gelu"
        {
            bail!("{what}: config.json: hidden_act '{a}' is not supported (CLIP uses quick_gelu)");
        }
        let c = ClipTextConfig {
            vocab_size: hc.vocab_size,
            embed_dim: hc.hidden_size,
            activation: Activation::QuickGelu,
            intermediate_size: hc.intermediate_size,
            max_position_embeddings: hc.max_position_embeddings,
            pad_with: None,
            num_hidden_layers: hc.num_hidden_layers,
            num_attention_heads: hc.num_attention_heads,
            projection_dim: hc.projection_dim.unwrap_or(hc.hidden_size),
        };
        let (vb, wpath) = weights(&dir, device)?;
        let model = ClipTextTransformer::new(vb.pp("text_model"), &c)
            .map_err(|e| anyhow!("{what}: weights do not match the config: {e}"))?;
        let tpath = dir.join("tokenizer.json");
        let tokenizer = tokenizers::Tokenizer::from_file(&tpath)
            .map_err(|e| anyhow!("{}: not a readable tokenizer: {e}", tpath.display()))?;
        let pad_id = tokenizer
            .token_to_id("<|endoftext|>")
            .ok_or_else(|| anyhow!("{}: no <|endoftext|> token", tpath.display()))?;
        let name = if Path::new(spec).is_dir() {
            CLIP_NAME.to_string()
        } else {
            spec.to_string()
        };
        let spec = TextSpec::Clip {
            name,
            dim: hc.hidden_size,
            fingerprint: fingerprint(&wpath)?,
        };
        Ok((
            ClipText {
                model,
                tokenizer,
                max_len: c.max_position_embeddings,
                pad_id,
                dim: hc.hidden_size,
                device: device.clone(),
            },
            spec,
        ))
    }
}

impl TextEncoder for ClipText {
    fn encode(&self, texts: &[&str]) -> candle_core::Result<TextFeatures> {
        let l = self.max_len;
        let mut ids = Vec::with_capacity(texts.len() * l);
        let mut mask = Vec::with_capacity(texts.len() * l);
        let mut last = 0;
        for t in texts {
            let enc = self
                .tokenizer
                .encode(*t, true)
                .map_err(|e| candle_core::Error::Msg(format!("tokenizer: {e}")))?;
            let mut toks: Vec<u32> = enc.get_ids().to_vec();
            toks.truncate(l);
            last = last.max(toks.len());
            mask.extend((0..l).map(|k| if k < toks.len() { 1f32 } else { 0.0 }));
            toks.resize(l, self.pad_id);
            ids.extend(toks);
        }
        let ids = Tensor::from_vec(ids, (texts.len(), l), &self.device)?;
        let tokens = self.model.forward_with_mask(&ids, last.saturating_sub(1))?;
        Ok(TextFeatures {
            tokens,
            mask: Tensor::from_vec(mask, (texts.len(), l), &self.device)?,
        })
    }
    fn dim(&self) -> usize {
        self.dim
    }
}

/// SigLIP's vision tower (with its attention-pooling head).
pub struct SiglipImage {
    model: siglip::VisionModel,
    size: u32,
    dim: usize,
}

impl SiglipImage {
    /// Loads from a directory or hub name; returns the encoder and its spec for a checkpoint.
    pub fn load(spec: &str, device: &Device) -> Result<(SiglipImage, ImageSpec)> {
        let dir = resolve(spec)?;
        let what = format!("SigLIP vision model {}", dir.display());
        let cfg = read_config(&dir)?;
        let section = cfg.get("vision_config").cloned().unwrap_or(cfg);
        let vc: siglip::VisionConfig =
            serde_json::from_value(section).map_err(|e| anyhow!("{what}: config.json: {e}"))?;
        let (vb, wpath) = weights(&dir, device)?;
        let model = siglip::VisionModel::new(&vc, true, vb.pp("vision_model"))
            .map_err(|e| anyhow!("{what}: weights do not match the config: {e}"))?;
        let name = if Path::new(spec).is_dir() {
            SIGLIP_NAME.to_string()
        } else {
            spec.to_string()
        };
        let size = vc.image_size as u32;
        let spec = ImageSpec::Siglip {
            name,
            dim: vc.hidden_size,
            size,
            fingerprint: fingerprint(&wpath)?,
        };
        Ok((
            SiglipImage {
                model,
                size,
                dim: vc.hidden_size,
            },
            spec,
        ))
    }
}

impl ImageEncoder for SiglipImage {
    fn encode(&self, crops: &Tensor) -> candle_core::Result<Tensor> {
        // SigLIP's processor maps [0, 1] to [-1, 1].
        self.model.forward(&((crops * 2.0)? - 1.0)?)
    }
    fn dim(&self) -> usize {
        self.dim
    }
    fn input_size(&self) -> u32 {
        self.size
    }
}
