//! Training (`sight train`): AdamW on L_rec + lambda_vel * L_vel with condition dropout, periodic
//! validation on the held-out split, atomic checkpoints every epoch, resume, and a CSV log.

pub mod adamw;
pub mod ckpt;
pub mod data;
pub mod refiner;
pub mod text2hoi;

use crate::data::format::{Dataset, Split};
use crate::denoiser::{Arch, Conditions, DenoiserConfig};
use crate::diffusion::{BetaSchedule, DiffusionConfig};
use crate::encode::builtin::vocabulary;
use crate::encode::cache::FeatureCache;
use crate::encode::{EncoderSpec, ImageSpec, TextSpec};
use crate::model::{
    DataFingerprint, MODEL_FORMAT, MODEL_VERSION, ModelConfig, PretrainedPaths, SightModel,
    TaskInfo, fnv_hex,
};
use crate::motion::normalize::{Axes, NormStats};
use crate::motion::pack::Layout;
use crate::vision::CropConfig;
use adamw::AdamW;
use anyhow::{Context, Result, anyhow, bail};
use candle_core::{DType, Tensor};
use data::{Example, batch};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// Training settings (`--config FILE` JSON; every field optional).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Network family: SIGHT-Fusion or one of the paper's baselines.
    pub arch: Arch,
    /// Condition a baseline on the crop image too (the paper's "-I" variants); SIGHT-Fusion always is.
    pub image_cond: bool,
    /// Which conditions the model is trained on (Table 3 trains one model per set).
    pub cond: CondSet,
    /// Training motions per task in ReMoDiffuse's retrieval bank.
    pub bank_per_task: usize,
    /// ReMoDiffuse's retrieval path (motion encoder, retrieval keys, own dropout, four-way mix;
    /// [`crate::denoiser::RetrievalConfig`]); false: retrieved motions as raw condition tokens.
    pub retrieval_encoder: bool,
    /// Size preset of the denoiser: "small" (CPU) or "paper" (per family, as FACTS.md lists).
    pub preset: String,
    /// Overrides of the preset's sizes.
    pub denoiser: Option<DenoiserConfig>,
    /// Epochs (the paper: 250).
    pub epochs: usize,
    /// Batch size (the paper: 128).
    pub batch: usize,
    /// Learning rate (the paper: 2e-4).
    pub lr: f64,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// Cosine decay of the learning rate to 0 over the run.
    pub cosine: bool,
    /// Linear learning-rate warm-up over this many steps (0: none).
    pub warmup: usize,
    /// Clip the global gradient norm to this value (None: no clipping).
    pub grad_clip: Option<f64>,
    /// Built-in text embedding width and tokens per task.
    pub text_dim: usize,
    /// Tokens per task text.
    pub text_tokens: usize,
    /// Built-in image feature width.
    pub image_dim: usize,
    /// The built-in image encoder keeps its last feature map's layout instead of averaging it
    /// ([`crate::encode::ImageSpec::Builtin`]).
    pub image_spatial: bool,
    /// Wrist crop.
    pub crop: CropConfig,
    /// Validate every N epochs (0: never).
    pub val_every: usize,
    /// Held-out sequences used for validation (at most).
    pub val_sequences: usize,
    /// Seed of batching, timesteps, noise and dropout.
    pub seed: u64,
    /// Stop after this many minutes (checkpointing first); None: run all epochs.
    pub max_minutes: Option<f64>,
    /// Default classifier-free guidance scale stored with the model.
    pub cfg_scale: f64,
    /// Diffusion settings (None: the defaults, with the preset's beta schedule).
    pub diffusion: Option<DiffusionConfig>,
    /// The paper's frozen CLIP text encoder: a directory or hub name (None: built-in).
    pub clip: Option<String>,
    /// The paper's frozen SigLIP image encoder: a directory or hub name (None: built-in).
    pub siglip: Option<String>,
    /// Text2HOI's second stage, trained after the first (other families ignore it).
    pub refiner: refiner::RefinerTrain,
    /// The present-state head and its auxiliary loss (`crate::model::present`; None: none).
    pub present: Option<crate::model::present::PresentConfig>,
    /// The axes motions are expressed in (object axes need the present-state head).
    pub axes: Axes,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            arch: Arch::Sight,
            image_cond: false,
            cond: CondSet::Both,
            bank_per_task: 8,
            retrieval_encoder: true,
            preset: "small".into(),
            denoiser: None,
            epochs: 250,
            batch: 128,
            lr: 2e-4,
            weight_decay: 0.0,
            cosine: false,
            warmup: 100,
            grad_clip: Some(1.0),
            text_dim: 64,
            text_tokens: 4,
            image_dim: 64,
            image_spatial: false,
            crop: CropConfig::default(),
            val_every: 1,
            val_sequences: 128,
            seed: 0,
            max_minutes: None,
            cfg_scale: 1.0,
            diffusion: None,
            clip: None,
            siglip: None,
            refiner: refiner::RefinerTrain::default(),
            present: None,
            axes: Axes::Camera,
        }
    }
}

/// Features of frozen (pretrained) encoders, computed once per sequence and task and cached on
/// disk, so training does not re-encode every crop every epoch.
pub struct FrozenFeatures {
    image: Option<HashMap<String, Tensor>>,
    text: Option<HashMap<String, (Tensor, Tensor)>>,
    /// Text2HOI's object point clouds and ground-truth contact maps, by sequence id.
    objects: Option<HashMap<String, text2hoi::ObjectInputs>>,
}

impl FrozenFeatures {
    /// Encodes (or loads from `cache_dir`) the features of every example for the model's frozen
    /// encoders; the built-in ones are trained and left to the model.
    pub fn prepare(
        model: &SightModel,
        sets: &[&[Example]],
        cache_dir: &Path,
    ) -> Result<FrozenFeatures> {
        let frozen_image = matches!(model.cfg.encoders.image, ImageSpec::Siglip { .. });
        let frozen_text = matches!(model.cfg.encoders.text, TextSpec::Clip { .. });
        if !frozen_image && !frozen_text {
            return Ok(FrozenFeatures {
                image: None,
                text: None,
                objects: None,
            });
        }
        let key = serde_json::to_string(&(&model.cfg.encoders, &model.cfg.crop))?;
        let path = cache_dir.join(format!("features-{}.safetensors", fnv_hex(key.as_bytes())));
        let mut cache = FeatureCache::open(&path, &key);
        let s = model.cfg.crop.size as usize;
        let mut image = HashMap::new();
        let mut text = HashMap::new();
        let all: Vec<&Example> = sets.iter().flat_map(|x| x.iter()).collect();
        let pb = crate::util::progress(all.len() as u64, "features");
        for e in &all {
            if frozen_image {
                let k = format!("image:{}", e.info.id);
                if cache.get(&k).is_none() {
                    let c = Tensor::from_vec(e.crop.clone(), (1, 3, s, s), &model.device)?;
                    cache.insert(k.clone(), model.image.encode(&c)?.squeeze(0)?);
                }
                image.insert(e.info.id.clone(), cache.get(&k).expect("inserted").clone());
            }
            if frozen_text && !text.contains_key(&e.info.task) {
                let (kt, km) = (
                    format!("text:{}", e.info.task),
                    format!("mask:{}", e.info.task),
                );
                if cache.get(&kt).is_none() || cache.get(&km).is_none() {
                    let f = model.text.encode(&[e.info.task.as_str()])?;
                    cache.insert(kt.clone(), f.tokens.squeeze(0)?);
                    cache.insert(km.clone(), f.mask.squeeze(0)?);
                }
                text.insert(
                    e.info.task.clone(),
                    (
                        cache.get(&kt).expect("inserted").clone(),
                        cache.get(&km).expect("inserted").clone(),
                    ),
                );
            }
            pb.inc(1);
        }
        pb.finish_and_clear();
        std::fs::create_dir_all(cache_dir)?;
        cache.save()?;
        tracing::info!(
            "frozen encoder features: {} cached in {}",
            cache.len(),
            path.display()
        );
        Ok(FrozenFeatures {
            image: frozen_image.then_some(image),
            text: frozen_text.then_some(text),
            objects: None,
        })
    }

    /// Conditions of a batch: cached features for frozen encoders, the model's own otherwise;
    /// ReMoDiffuse's retrieved motions drawn with `rng` (None: the first two).
    fn conditions(
        &self,
        model: &SightModel,
        ex: &[&Example],
        crops: &Tensor,
        texts: &[&str],
        rng: Option<&mut dyn rand::RngCore>,
    ) -> Result<Conditions> {
        let b = ex.len();
        let (tokens, mask) = match &self.text {
            Some(t) => {
                let rows: Vec<&(Tensor, Tensor)> = texts.iter().map(|x| &t[*x]).collect();
                (
                    Tensor::stack(&rows.iter().map(|r| &r.0).collect::<Vec<_>>(), 0)?,
                    Tensor::stack(&rows.iter().map(|r| &r.1).collect::<Vec<_>>(), 0)?,
                )
            }
            None => {
                let f = model.text.encode(texts)?;
                (f.tokens, f.mask)
            }
        };
        let image = match &self.image {
            Some(i) => Tensor::stack(&ex.iter().map(|e| &i[&e.info.id]).collect::<Vec<_>>(), 0)?,
            None => model.image.encode(crops)?,
        };
        let ids: Vec<&str> = ex.iter().map(|e| e.info.id.as_str()).collect();
        let retrieved = model.retrieve(texts, &tokens, &mask, &ids, rng)?;
        let (object, contact) = match &self.objects {
            Some(o) => {
                let (p, c) = text2hoi::batch(o, &ids, &model.device)?;
                (Some(p), Some(c))
            }
            None => (None, None),
        };
        Ok(Conditions {
            text: tokens,
            text_mask: model.text_mask(mask)?,
            image,
            image_mask: model.image_mask(b)?,
            retrieved,
            object,
            contact,
        })
    }
}

impl TrainConfig {
    /// The denoiser sizes: overrides, else the preset. The paper preset follows each family's
    /// public config (`DenoiserConfig::paper` is ReMoDiffuse's; MDM: 8 layers, 4 heads, pooled
    /// text with no text encoder on top, sinusoidal positions, dropout 0.1; MotionDiffuse: 8
    /// layers, pooled text in the timestep embedding; Text2HOI, MDM-based: dropout 0.1); the
    /// small preset is the same for all, so CPU comparisons cost the same. MotionDiffuse has no
    /// condition dropout (it samples without classifier-free guidance).
    pub fn denoiser_config(&self, frames: usize) -> Result<DenoiserConfig> {
        let mut d = match (&self.denoiser, self.preset.as_str()) {
            (Some(d), _) => d.clone(),
            (None, "small") => DenoiserConfig::small(),
            (None, "paper") => match self.arch {
                Arch::Mdm => DenoiserConfig {
                    layers: 8,
                    heads: 4,
                    text_layers: 0,
                    text_time: true,
                    positions: crate::denoiser::Positions::Sinusoidal,
                    dropout: 0.1,
                    ..DenoiserConfig::paper()
                },
                Arch::MotionDiffuse => DenoiserConfig {
                    layers: 8,
                    text_time: true,
                    ..DenoiserConfig::paper()
                },
                Arch::Text2Hoi => DenoiserConfig {
                    text_time: true,
                    dropout: 0.1,
                    ..DenoiserConfig::paper()
                },
                Arch::Sight | Arch::ReMoDiffuse => DenoiserConfig::paper(),
            },
            (None, p) => bail!("unknown preset '{p}' (small or paper)"),
        };
        d.max_frames = d.max_frames.max(frames);
        d.retrieval = match (self.arch, self.retrieval_encoder) {
            (Arch::ReMoDiffuse, true) => Some(d.retrieval.take().unwrap_or_default()),
            _ => None,
        };
        if self.arch == Arch::MotionDiffuse {
            d.cond_drop = 0.0;
        }
        Ok(d)
    }
}

impl TrainConfig {
    /// The diffusion settings: as given, else the defaults with MDM's cosine schedule under the
    /// paper preset (its public code) and linear betas otherwise.
    pub fn diffusion_config(&self) -> DiffusionConfig {
        match &self.diffusion {
            Some(d) => d.clone(),
            None => DiffusionConfig {
                schedule: if self.preset == "paper" && self.arch == Arch::Mdm {
                    BetaSchedule::Cosine
                } else {
                    BetaSchedule::Linear
                },
                ..DiffusionConfig::default()
            },
        }
    }
}

/// The conditions a model is trained on.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum CondSet {
    /// Text and image (SIGHT-Fusion's; baselines add the image only with `image_cond`).
    #[default]
    Both,
    /// The task text alone.
    Text,
    /// The image alone (the text is never seen).
    Image,
}

/// Per-epoch figures, as logged.
#[derive(Clone, Debug, Default)]
pub struct EpochLog {
    /// Epoch (1-based).
    pub epoch: usize,
    /// Optimiser steps so far.
    pub step: usize,
    /// Mean training loss (total, rec, vel).
    pub train: (f64, f64, f64),
    /// Validation loss (total, rec, vel), if computed.
    pub val: Option<(f64, f64, f64)>,
    /// Seconds since the start of this run.
    pub seconds: f64,
}

fn randn(rng: &mut impl Rng, shape: (usize, usize, usize)) -> Result<Tensor> {
    let n = shape.0 * shape.1 * shape.2;
    let v: Vec<f32> = (0..n).map(|_| StandardNormal.sample(rng)).collect();
    Ok(Tensor::from_vec(v, shape, &candle_core::Device::Cpu)?)
}

/// Loss of one batch at timesteps `ts` with noise drawn from `rng`, with condition dropout `drop`.
/// Training weighs the trajectory values by the configured `trajectory_weight`; validation
/// (`weighted` false) reports the paper's unweighted loss, comparable across models.
fn batch_loss(
    model: &SightModel,
    feats_src: &FrozenFeatures,
    ex: &[&Example],
    ts: &[usize],
    rng: &mut impl Rng,
    drop: f64,
    weighted: bool,
) -> Result<(Tensor, Tensor, Tensor)> {
    let (x0, mask, crops, texts) = batch(
        ex,
        &model.stats,
        model.cfg.encoders.crop_size(),
        &model.device,
    )?;
    let w = model.cfg.diffusion.trajectory_weight as f32;
    let mask = if weighted && w != 1.0 {
        // The masked means divide by the summed weights: a weighted mean on the same scale.
        let weights = model.cfg.layout.trajectory_weights(w);
        mask.broadcast_mul(&Tensor::from_vec(
            weights,
            (1, 1, mask.dim(2)?),
            &model.device,
        )?)?
    } else {
        mask
    };
    let (b, f, feats) = x0.dims3()?;
    let noise = randn(rng, (b, f, feats))?;
    let xt = model.schedule.q_sample(&x0, ts, &noise)?;
    let refs: Vec<&str> = texts.iter().map(String::as_str).collect();
    let mut c: Conditions = feats_src.conditions(model, ex, &crops, &refs, Some(rng))?;
    if drop > 0.0 {
        let keep_t: Vec<f32> = (0..b)
            .map(|_| if rng.random_bool(drop) { 0.0 } else { 1.0 })
            .collect();
        let keep_i: Vec<f32> = (0..b)
            .map(|_| if rng.random_bool(drop) { 0.0 } else { 1.0 })
            .collect();
        c.text_mask =
            c.text_mask
                .broadcast_mul(&Tensor::from_vec(keep_t, (b, 1), &model.device)?)?;
        c.image_mask = (c.image_mask * Tensor::from_vec(keep_i, b, &model.device)?)?;
    }
    // The present-state head sees what the denoiser sees (after condition dropout), so that a
    // dropped image gives the task's mean present rather than features it never saw. Training
    // batches only, so validation keeps the paper's loss, comparable across models.
    let present_loss = match (&model.present, &model.cfg.present, weighted) {
        (Some(h), Some(pc), true) => {
            let axes: Vec<f32> = ex.iter().flat_map(|e| e.to_camera).collect();
            let axes = Tensor::from_vec(axes, (ex.len(), 6), &model.device)?;
            Some((h.loss(&h.forward(&c)?, &x0, &mask, &axes)? * pc.weight)?)
        }
        _ => None,
    };
    // The retrieval's own dropout, independent of the text's (remodiffuse.py L320-327), in
    // training batches only; other paths draw nothing, so their seeds' runs are unchanged.
    if let (true, Some(rc), Some(r)) = (weighted, &model.cfg.denoiser.retrieval, &mut c.retrieved) {
        r.drop_rows(rc.drop, rng)?;
    }
    let t = Tensor::from_vec(
        ts.iter().map(|&t| t as f32).collect::<Vec<_>>(),
        b,
        &model.device,
    )?;
    let frame_mask = Tensor::ones((b, f), DType::F32, &model.device)?;
    // Dropout acts in training batches only; validation scores the deterministic network.
    model.denoiser.set_training(weighted);
    let out = model.denoiser.forward(&xt, &t, &c, &frame_mask);
    model.denoiser.set_training(false);
    let out = out?;
    if model.cfg.arch.predicts_noise() {
        // MotionDiffuse's objective: the masked MSE of the predicted noise.
        return Ok(crate::diffusion::loss(&out, &noise, &mask, 0.0)?);
    }
    let x0_hat = model.x0_from_output(&xt, ts, out)?;
    let (total, rec, vel) =
        crate::diffusion::loss(&x0_hat, &x0, &mask, model.cfg.diffusion.lambda_vel)?;
    let total = match present_loss {
        Some(p) => (total + p)?,
        None => total,
    };
    // Text2HOI trains its contact estimator alongside (BCE + Dice against the true map).
    if let (Some(pred), Some(truth)) = (model.denoiser.contact_map(&c)?, &c.contact) {
        let contact = crate::denoiser::text2hoi::contact_loss(&pred, truth)?;
        return Ok(((total + contact)?, rec, vel));
    }
    Ok((total, rec, vel))
}

/// AdamW over every variable but Text2HOI's refiner's, which its own stage trains.
fn first_stage_optimizer(model: &SightModel, tc: &TrainConfig) -> Result<AdamW> {
    let vars = model
        .varmap
        .data()
        .lock()
        .expect("no poisoned lock")
        .iter()
        .filter(|(k, _)| !k.starts_with("refiner."))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    AdamW::new(vars, tc.lr, tc.weight_decay)
}

/// Validation loss over `val` at fixed timesteps and noise (no dropout), so epochs compare.
pub fn validation_loss(
    model: &SightModel,
    val: &[Example],
    batch_size: usize,
) -> Result<(f64, f64, f64)> {
    validation_loss_with(
        model,
        &FrozenFeatures {
            image: None,
            text: None,
            objects: None,
        },
        val,
        batch_size,
    )
}

/// [`validation_loss`] with precomputed frozen-encoder features.
pub fn validation_loss_with(
    model: &SightModel,
    frozen: &FrozenFeatures,
    val: &[Example],
    batch_size: usize,
) -> Result<(f64, f64, f64)> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12345);
    let steps = model.schedule.steps();
    let (mut tot, mut rec, mut vel, mut n) = (0.0, 0.0, 0.0, 0.0);
    for chunk in val.chunks(batch_size.max(1)) {
        let ex: Vec<&Example> = chunk.iter().collect();
        let ts: Vec<usize> = (0..ex.len()).map(|i| (i * 7919 + 17) % steps).collect();
        let (a, b, c) = batch_loss(model, frozen, &ex, &ts, &mut rng, 0.0, false)?;
        let w = ex.len() as f64;
        tot += a.to_scalar::<f32>()? as f64 * w;
        rec += b.to_scalar::<f32>()? as f64 * w;
        vel += c.to_scalar::<f32>()? as f64 * w;
        n += w;
    }
    Ok((tot / n, rec / n, vel / n))
}

/// Trains on `data_dir` into `out`; resumes when `out` holds a checkpoint and `resume` is set.
pub fn train(
    data_dir: &Path,
    out: &Path,
    tc: &TrainConfig,
    resume: bool,
    pretrained: &PretrainedPaths,
) -> Result<Vec<EpochLog>> {
    let ds = Dataset::open(data_dir)?;
    let frames = ds
        .index
        .sequences
        .first()
        .map(|s| s.frames)
        .ok_or_else(|| anyhow!("{}: no sequences", data_dir.display()))?;
    let layout = Layout::full();
    if tc.axes == Axes::Object && tc.present.is_none() {
        bail!(
            "\"axes\": \"object\" needs a present-state head (\"present\": {{}}): it reads the object's orientation off the image"
        );
    }
    let train_ex = data::prepare_in(
        &ds,
        Some(Split::Train),
        &layout,
        &tc.crop,
        frames,
        None,
        tc.axes,
    )?;
    if train_ex.is_empty() {
        bail!("{}: no training sequences", data_dir.display());
    }
    let val_ex = data::prepare_in(
        &ds,
        Some(Split::Test),
        &layout,
        &tc.crop,
        frames,
        Some(tc.val_sequences),
        tc.axes,
    )?;
    let ckpt = out.join(crate::model::checkpoint::WEIGHTS);
    let resumed = resume && ckpt.is_file();
    ckpt::clean(out, resumed)?;
    let (model, mut opt) = if resumed {
        let paths = PretrainedPaths {
            clip: tc.clip.clone().or(pretrained.clip.clone()),
            siglip: tc.siglip.clone().or(pretrained.siglip.clone()),
        };
        let model = SightModel::load(out, &paths)?;
        crate::hand::model_id::require_same(
            (
                &format!("the checkpoint in {}", out.display()),
                &model.cfg.hand_model(),
            ),
            (
                &format!("the dataset {}", data_dir.display()),
                &ds.index.hand_model(),
            ),
        )?;
        let mut opt = first_stage_optimizer(&model, tc)?;
        ckpt::resume(out, &model, &mut opt)?;
        tracing::info!(
            "resuming from epoch {} (step {})",
            model.cfg.epoch,
            model.cfg.step
        );
        (model, opt)
    } else {
        let stats =
            NormStats::compute(train_ex.iter().map(|e| &e.packed)).map_err(|e| anyhow!(e))?;
        let mut tasks: BTreeMap<String, TaskInfo> = BTreeMap::new();
        for e in &train_ex {
            let t = tasks.entry(e.info.task.clone()).or_insert(TaskInfo {
                articulated: e.info.articulated,
                two_hands: 0.0,
                count: 0,
            });
            t.count += 1;
            t.two_hands += (e.info.hands.len() == 2) as usize as f64;
        }
        tasks
            .values_mut()
            .for_each(|t| t.two_hands /= t.count as f64);
        let mut betas = [0.0; crate::motion::BETAS];
        for e in &train_ex {
            let m = ds.load_motion(&e.info)?;
            for (b, x) in betas.iter_mut().zip(m.hands[0].betas) {
                *b += x / train_ex.len() as f64;
            }
        }
        let index_bytes = std::fs::read(data_dir.join("index.json"))?;
        let text_spec = match &tc.clip {
            Some(c) => crate::encode::pretrained::ClipText::load(c, &candle_core::Device::Cpu)?.1,
            None => TextSpec::Builtin {
                vocab: vocabulary(ds.index.sequences.iter().map(|s| s.task.as_str())),
                dim: tc.text_dim,
                max_tokens: tc.text_tokens,
            },
        };
        let image_spec = match &tc.siglip {
            Some(c) => {
                crate::encode::pretrained::SiglipImage::load(c, &candle_core::Device::Cpu)?.1
            }
            None => ImageSpec::Builtin {
                size: tc.crop.size,
                dim: tc.image_dim,
                spatial: tc.image_spatial,
            },
        };
        if let ImageSpec::Siglip { size, .. } = &image_spec
            && *size != tc.crop.size
        {
            bail!(
                "the SigLIP model takes {size} x {size} crops; set crop.size to {size} in the training config"
            );
        }
        let crop = tc.crop;
        let cfg = ModelConfig {
            format: MODEL_FORMAT.into(),
            version: MODEL_VERSION,
            arch: tc.arch,
            image_cond: match tc.arch {
                // Text2HOI's second condition is the object geometry, gated like the image.
                Arch::Text2Hoi => true,
                Arch::Sight => tc.cond != CondSet::Text,
                _ => (tc.image_cond || tc.cond == CondSet::Image) && tc.cond != CondSet::Text,
            },
            text_cond: tc.cond != CondSet::Image,
            bank: Vec::new(),
            denoiser: tc.denoiser_config(frames)?,
            diffusion: tc.diffusion_config(),
            layout: layout.clone(),
            frames,
            fps: ds.index.sequences[0].fps,
            encoders: EncoderSpec {
                text: text_spec,
                image: image_spec,
            },
            crop,
            cfg_scale: if tc.arch == Arch::MotionDiffuse {
                1.0
            } else {
                tc.cfg_scale
            },
            betas,
            tasks,
            data: DataFingerprint {
                dir: data_dir.display().to_string(),
                sequences: train_ex.len(),
                index_hash: fnv_hex(&index_bytes),
            },
            hand_model: Some(ds.index.hand_model()),
            epoch: 0,
            step: 0,
            refiner: None,
            present: tc.present.clone(),
            axes: tc.axes,
        };
        let paths = PretrainedPaths {
            clip: tc.clip.clone().or(pretrained.clip.clone()),
            siglip: tc.siglip.clone().or(pretrained.siglip.clone()),
        };
        let mut model = SightModel::new(cfg, stats, &paths)?;
        if model.cfg.arch == Arch::ReMoDiffuse {
            data::build_bank(&mut model, &train_ex, tc.bank_per_task)?;
        }
        let opt = first_stage_optimizer(&model, tc)?;
        (model, opt)
    };
    let mut model = model;
    let mut frozen =
        FrozenFeatures::prepare(&model, &[&train_ex, &val_ex], &data_dir.join("cache"))?;
    if model.cfg.arch == Arch::Text2Hoi {
        let hands = crate::hand::pair::for_run(None, None, Some(&ds))?;
        let seqs = train_ex.iter().chain(&val_ex).map(|e| &e.info);
        frozen.objects = Some(text2hoi::prepare(&ds, seqs, &hands)?);
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    crate::util::write_atomic(
        &out.join("train.json"),
        serde_json::to_string_pretty(tc)?.as_bytes(),
    )?;
    tracing::info!(
        "model: {} parameters; {} training and {} validation sequences",
        model.parameters(),
        train_ex.len(),
        val_ex.len()
    );
    if !resumed {
        ckpt::new_log(out)?;
    }
    let per_epoch = train_ex.len().div_ceil(tc.batch);
    let total_steps = per_epoch * tc.epochs;
    let start_epoch = model.cfg.epoch;
    let pb = crate::util::progress(
        ((tc.epochs.saturating_sub(start_epoch)) * per_epoch) as u64,
        "train",
    );
    let start = std::time::Instant::now();
    let mut logs = Vec::new();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
        tc.seed ^ (start_epoch as u64).wrapping_mul(0x9E37_79B9),
    );
    for epoch in start_epoch..tc.epochs {
        let mut order: Vec<usize> = (0..train_ex.len()).collect();
        for i in (1..order.len()).rev() {
            order.swap(i, rng.random_range(0..=i));
        }
        let (mut sum, mut n) = ((0.0, 0.0, 0.0), 0.0);
        for chunk in order.chunks(tc.batch) {
            let decay = if tc.cosine {
                0.5 * (1.0
                    + (std::f64::consts::PI * opt.step as f64 / total_steps.max(1) as f64).cos())
            } else {
                1.0
            };
            let warm = if tc.warmup > 0 {
                ((opt.step + 1) as f64 / tc.warmup as f64).min(1.0)
            } else {
                1.0
            };
            opt.lr = tc.lr * decay * warm;
            let ex: Vec<&Example> = chunk.iter().map(|&i| &train_ex[i]).collect();
            let ts: Vec<usize> = (0..ex.len())
                .map(|_| rng.random_range(0..model.schedule.steps()))
                .collect();
            let (loss, rec, vel) = batch_loss(
                &model,
                &frozen,
                &ex,
                &ts,
                &mut rng,
                model.cfg.denoiser.cond_drop,
                true,
            )?;
            let grads = loss.backward()?;
            let gnorm = opt.step_clipped(&grads, tc.grad_clip)?;
            model.denoiser.weights_changed();
            let l = loss.to_scalar::<f32>()? as f64;
            if !l.is_finite() {
                bail!(
                    "training diverged at epoch {} step {} (loss {l}); try a lower learning rate",
                    epoch + 1,
                    opt.step
                );
            }
            tracing::debug!(step = opt.step, loss = l, grad_norm = gnorm, "train step");
            sum = (
                sum.0 + l,
                sum.1 + rec.to_scalar::<f32>()? as f64,
                sum.2 + vel.to_scalar::<f32>()? as f64,
            );
            n += 1.0;
            pb.set_message(format!("loss {l:.4}"));
            pb.inc(1);
        }
        model.cfg.epoch = epoch + 1;
        model.cfg.step = opt.step;
        let val = if tc.val_every > 0
            && !val_ex.is_empty()
            && ((epoch + 1) % tc.val_every == 0 || epoch + 1 == tc.epochs)
        {
            Some(validation_loss_with(&model, &frozen, &val_ex, tc.batch)?)
        } else {
            None
        };
        let entry = EpochLog {
            epoch: epoch + 1,
            step: opt.step,
            train: (sum.0 / n, sum.1 / n, sum.2 / n),
            val,
            seconds: start.elapsed().as_secs_f64(),
        };
        let v = entry.val.map_or(",,".to_string(), |v| {
            format!("{:.6},{:.6},{:.6}", v.0, v.1, v.2)
        });
        let row = format!(
            "{},{},{:.3e},{:.6},{:.6},{:.6},{v},{:.1}",
            entry.epoch,
            entry.step,
            opt.lr,
            entry.train.0,
            entry.train.1,
            entry.train.2,
            entry.seconds
        );
        // The row goes in after the checkpoint (and inside it), so a kill never repeats it.
        ckpt::save(out, &model, &opt, entry.epoch, &row)?;
        crate::util::say(
            &pb,
            &format!(
                "epoch {:>4}: train {:.4} (rec {:.4}, vel {:.4}){}",
                entry.epoch,
                entry.train.0,
                entry.train.1,
                entry.train.2,
                entry
                    .val
                    .map_or(String::new(), |v| format!(", val {:.4}", v.0))
            ),
        );
        logs.push(entry);
        if tc
            .max_minutes
            .is_some_and(|m| start.elapsed().as_secs_f64() > m * 60.0)
        {
            crate::util::say(
                &pb,
                &format!(
                    "stopping after {:.1} minutes (max_minutes); resume with --resume",
                    start.elapsed().as_secs_f64() / 60.0
                ),
            );
            break;
        }
    }
    pb.finish_and_clear();
    if model.cfg.arch == Arch::Text2Hoi && model.cfg.epoch >= tc.epochs {
        refiner::train_refiner(&mut model, &frozen, &train_ex, tc, out)?;
    }
    Ok(logs)
}
