//! Checkpoints: `DIR/model.safetensors` holds the weights, the normalisation statistics and (in its
//! metadata) the model config; `DIR/config.json` is a readable copy. The weights file alone is
//! authoritative and is replaced atomically, so an interrupted save never leaves a mixed checkpoint.

use super::{MODEL_FORMAT, MODEL_VERSION, ModelConfig, PretrainedPaths, SightModel};
use crate::motion::normalize::NormStats;
use anyhow::{Context, Result, anyhow, bail};
use candle_core::Tensor;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// Largest magnitude a loaded weight may have (trained weights are below 10^2).
pub const MAX_WEIGHT: f32 = 1e6;

/// File name of the weights.
pub const WEIGHTS: &str = "model.safetensors";

impl SightModel {
    /// Writes the checkpoint into `dir` (created if needed).
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let mut tensors: HashMap<String, Tensor> = self
            .varmap
            .data()
            .lock()
            .expect("no poisoned lock")
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        tensors.extend(self.stats.to_named_tensors()?);
        tensors.extend(
            self.bank
                .iter()
                .enumerate()
                .map(|(i, t)| (format!("bank.{i}"), t.clone())),
        );
        let cfg = serde_json::to_string_pretty(&self.cfg)?;
        let meta = BTreeMap::from([
            ("format".to_string(), MODEL_FORMAT.to_string()),
            ("config".to_string(), cfg.clone()),
        ]);
        crate::util::save_tensors(&dir.join(WEIGHTS), &tensors, meta)?;
        crate::util::write_atomic(&dir.join("config.json"), cfg.as_bytes())
            .with_context(|| format!("cannot write {}", dir.join("config.json").display()))
    }

    /// Loads a checkpoint from `dir` (or a `model.safetensors` path). Pretrained encoders, when the
    /// model uses them, come from `pretrained` or the recorded hub names, and must be the ones it
    /// was trained with.
    pub fn load(path: &Path, pretrained: &PretrainedPaths) -> Result<SightModel> {
        let file = if path.is_dir() {
            path.join(WEIGHTS)
        } else {
            path.to_path_buf()
        };
        let what = format!("checkpoint {}", file.display());
        let (tensors, meta) =
            crate::util::load_tensors(&file, MODEL_FORMAT).map_err(|e| anyhow!("{e:#}"))?;
        let cfg_text = meta
            .get("config")
            .ok_or_else(|| anyhow!("{what}: no model config in the metadata"))?;
        let cfg: ModelConfig = serde_json::from_str(cfg_text)
            .map_err(|e| anyhow!("{what}: invalid model config: {e}"))?;
        if cfg.format != MODEL_FORMAT || cfg.version != MODEL_VERSION {
            bail!(
                "{what}: a '{}' version {} model, this build reads '{MODEL_FORMAT}' version {MODEL_VERSION}",
                cfg.format,
                cfg.version
            );
        }
        let stats = NormStats::from_named_tensors(&tensors).map_err(|e| anyhow!("{what}: {e}"))?;
        let mut model =
            SightModel::new(cfg, stats, pretrained).map_err(|e| anyhow!("{what}: {e:#}"))?;
        for (i, b) in model.cfg.bank.iter().enumerate() {
            let t = tensors
                .get(&format!("bank.{i}"))
                .ok_or_else(|| anyhow!("{what}: missing retrieval bank tensor 'bank.{i}'"))?;
            let want = [b.ids.len(), model.cfg.frames, model.cfg.features()];
            if t.dims() != want {
                bail!(
                    "{what}: retrieval bank tensor 'bank.{i}' has shape {:?}, expected {want:?}",
                    t.dims()
                );
            }
            model.bank.push(t.to_dtype(candle_core::DType::F32)?);
        }
        for (name, var) in model.varmap.data().lock().expect("no poisoned lock").iter() {
            let t = tensors
                .get(name)
                .ok_or_else(|| anyhow!("{what}: missing tensor '{name}'"))?;
            if t.dims() != var.dims() {
                bail!(
                    "{what}: tensor '{name}' has shape {:?}, the model expects {:?}",
                    t.dims(),
                    var.dims()
                );
            }
            let finite = t
                .to_dtype(candle_core::DType::F32)?
                .abs()?
                .sum_all()?
                .to_scalar::<f32>()?
                .is_finite();
            if !finite {
                bail!("{what}: tensor '{name}' holds NaN or infinite values");
            }
            // A trained weight is far below this; a flipped exponent bit (1e37) is far above.
            let largest = t
                .to_dtype(candle_core::DType::F32)?
                .abs()?
                .max_all()?
                .to_scalar::<f32>()?;
            if largest > MAX_WEIGHT {
                bail!(
                    "{what}: tensor '{name}' holds a value of magnitude {largest:.3e}, implausible for a trained weight (over {MAX_WEIGHT:e}): the file is damaged"
                );
            }
            var.set(&t.to_dtype(var.dtype())?)?;
        }
        model.denoiser.weights_changed();
        super::sanity::canary(&model).map_err(|e| anyhow!("{what}: {e:#}"))?;
        Ok(model)
    }
}
