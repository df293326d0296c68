//! Training Text2HOI's refiner (`train/train_refiner.py`): after the first stage, every batch
//! draws fresh first-stage samples from its training sequences' conditions, and the refiner learns
//! offsets to their hands against the truth, with Text2HOI's penetration and joint-contact losses
//! ([`crate::model::refine`]). Only the refiner's variables are optimised (AdamW), the first stage
//! stays frozen. The refined model is written into the checkpoint atomically at the end.

use super::adamw::AdamW;
use super::data::{Example, batch};
use super::{FrozenFeatures, TrainConfig};
use crate::denoiser::refiner::{Refiner, RefinerConfig};
use crate::diffusion::sampler::{GuidanceTarget, SampleSettings, SamplerKind};
use crate::model::SightModel;
use crate::model::refine::{LAMBDAS, input_width};
use crate::motion::pack::SLOT;
use crate::motion::{HAND_JOINTS, Side};
use anyhow::{Result, anyhow, bail};
use candle_core::{DType, Tensor, Var};
use candle_nn::VarBuilder;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The refiner's training settings (`"refiner"` in the training config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RefinerTrain {
    /// Optimiser steps (Text2HOI: 3000; 0 trains no refiner). Each step samples the first stage
    /// for its whole batch, which makes this stage's cost (about 2 s a step here).
    pub iterations: usize,
    /// AdamW learning rate (Text2HOI: 1e-4).
    pub lr: f64,
    /// Sequences per step (None: the first stage's batch).
    pub batch: Option<usize>,
    /// DDIM steps of the first-stage samples it learns to refine.
    pub sample_steps: usize,
    /// Dropout in the refiner's encoder (Text2HOI: 0.1).
    pub dropout: f32,
}

impl Default for RefinerTrain {
    fn default() -> Self {
        RefinerTrain {
            iterations: 200,
            lr: 1e-4,
            batch: Some(16),
            sample_steps: 10,
            dropout: 0.1,
        }
    }
}

/// One log row per step: iteration, total, simple, penetration and contact loss.
pub const LOG: &str = "refiner_log.csv";

/// Adds an untrained refiner of the first stage's sizes to `model` and returns its variables.
fn add_refiner(model: &mut SightModel, rt: &RefinerTrain) -> Result<Vec<(String, Var)>> {
    let d = &model.cfg.denoiser;
    let hand = HAND_JOINTS * SLOT;
    let cfg = RefinerConfig {
        latent: d.latent,
        heads: d.heads,
        ff: d.ff,
        layers: d.layers,
        dropout: rt.dropout,
        post_norm: d.post_norm,
        gelu: d.gelu,
        input: input_width(hand),
        hand,
        trained: 0,
    };
    let vb = VarBuilder::from_varmap(&model.varmap, DType::F32, &model.device);
    model.refiner = Some(Refiner::new(&cfg, vb.pp("refiner"))?);
    model.cfg.refiner = Some(cfg);
    Ok(model
        .varmap
        .data()
        .lock()
        .expect("no poisoned lock")
        .iter()
        .filter(|(k, _)| k.starts_with("refiner."))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect())
}

/// Per hand [left, right] and row (sample x frame): 1 where the truth has the hand and the
/// object, from the examples' masks.
fn validity(model: &SightModel, ex: &[&Example]) -> [Vec<f32>; 2] {
    let layout = &model.cfg.layout;
    let feats = layout.features();
    let obj = layout.part_slot(0).map(|s| s * SLOT);
    [Side::Left, Side::Right].map(|side| {
        let s = layout.hand_slot(side).map(|s| s * SLOT);
        ex.iter()
            .flat_map(|e| {
                e.mask.chunks(feats).map(move |row| match (s, obj) {
                    (Some(s), Some(o)) => (row[s] > 0.0 && row[o] > 0.0) as u8 as f32,
                    _ => 0.0,
                })
            })
            .collect()
    })
}

/// Trains the refiner of a trained Text2HOI `model` on `train_ex` and saves the model into `out`.
/// Does nothing when `rt.iterations` is 0 or the checkpoint's refiner is already trained.
pub fn train_refiner(
    model: &mut SightModel,
    frozen: &FrozenFeatures,
    train_ex: &[Example],
    tc: &TrainConfig,
    out: &Path,
) -> Result<()> {
    let rt = &tc.refiner;
    if rt.iterations == 0
        || model
            .cfg
            .refiner
            .as_ref()
            .is_some_and(|r| r.trained >= rt.iterations)
    {
        return Ok(());
    }
    if model.cfg.arch != crate::denoiser::Arch::Text2Hoi {
        bail!("only a Text2HOI model has a refiner");
    }
    let vars = add_refiner(model, rt)?;
    let mut opt = AdamW::new(vars, rt.lr, 0.01)?;
    let bs = rt.batch.unwrap_or(tc.batch).max(1);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(tc.seed ^ 0x05EF_17E5);
    let settings = |seed: u64| SampleSettings {
        kind: SamplerKind::Ddim {
            steps: rt.sample_steps.max(1),
            eta: 0.0,
        },
        seed,
        target: GuidanceTarget::PredictedX0,
    };
    let mut log = String::from("iteration,loss,simple,penetration,contact\n");
    let pb = crate::util::progress(rt.iterations as u64, "refiner");
    for it in 0..rt.iterations {
        let ex: Vec<&Example> = (0..bs.min(train_ex.len()))
            .map(|_| &train_ex[rng.random_range(0..train_ex.len())])
            .collect();
        let (x0, mask, crops, texts) = batch(
            &ex,
            &model.stats,
            model.cfg.encoders.crop_size(),
            &model.device,
        )?;
        let refs: Vec<&str> = texts.iter().map(String::as_str).collect();
        let cond = frozen.conditions(model, &ex, &crops, &refs, None)?;
        let (Some(points), Some(contact)) = (cond.object.clone(), cond.contact.clone()) else {
            bail!("the refiner's batches need object points and contact maps");
        };
        // The first stage samples from the ground-truth contact map, as `train_refiner.py`
        // feeds `cov_map`; the refiner sees that map too.
        let t0 = std::time::Instant::now();
        let coarse =
            model.sample_conditions(&cond, &settings(rng.random()), model.cfg.cfg_scale)?;
        let t1 = t0.elapsed().as_secs_f64();
        let geo = model.refiner_geometry(&coarse, &points, &contact)?;
        let t2 = t0.elapsed().as_secs_f64();
        let valid = validity(model, &ex);
        let (b, f) = (ex.len(), model.cfg.frames);
        let masks = [
            Tensor::from_vec(valid[0].clone(), (b, f), &model.device)?,
            Tensor::from_vec(valid[1].clone(), (b, f), &model.device)?,
        ];
        let refined = model.refined(&coarse, &geo, &masks, true)?;
        let [simple, pen, cont] = model.refiner_losses(&refined, &x0, &mask, &geo, &valid)?;
        let loss = (((&simple * LAMBDAS[0])? + (&pen * LAMBDAS[1])?)? + (&cont * LAMBDAS[2])?)?;
        let t3 = t0.elapsed().as_secs_f64();
        let l = loss.to_scalar::<f32>()? as f64;
        if !l.is_finite() {
            bail!("refiner training diverged at step {} (loss {l})", it + 1);
        }
        let grads = loss.backward()?;
        opt.step_clipped(&grads, tc.grad_clip)?;
        // Where a step's time goes (the first-stage sampling dominates).
        tracing::debug!(
            sample = t1,
            geometry = t2 - t1,
            losses = t3 - t2,
            backward = t0.elapsed().as_secs_f64() - t3,
            "refiner step"
        );
        let v = |t: &Tensor| -> Result<f32> { Ok(t.to_scalar::<f32>()?) };
        log.push_str(&format!(
            "{},{l:.6},{:.6},{:.6},{:.6}\n",
            it + 1,
            v(&simple)?,
            v(&pen)?,
            v(&cont)?
        ));
        pb.set_message(format!("loss {l:.4}"));
        pb.inc(1);
        if (it + 1) % 50 == 0 {
            crate::util::say(
                &pb,
                &format!("refiner step {:>5}/{}: loss {l:.4}", it + 1, rt.iterations),
            );
        }
    }
    pb.finish_and_clear();
    model
        .cfg
        .refiner
        .as_mut()
        .ok_or_else(|| anyhow!("refiner vanished"))?
        .trained = rt.iterations;
    crate::util::write_atomic(&out.join(LOG), log.as_bytes())?;
    model.save(out)?;
    crate::util::say(
        &pb,
        &format!(
            "refiner: {} steps; last loss {}",
            rt.iterations,
            log.lines().last().unwrap_or_default()
        ),
    );
    Ok(())
}
