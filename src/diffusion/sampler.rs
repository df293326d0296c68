//! Samplers: DDPM ancestral sampling over all T steps (the paper's) and DDIM (Song et al. 2021)
//! over a respaced subset, with classifier-free guidance done by the caller's model closure and a
//! guidance hook for differentiable losses such as the penetration loss.

use super::{Schedule, Variance};
use candle_core::{Device, Result, Tensor};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// Which sampler.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum SamplerKind {
    /// Ancestral DDPM over every step.
    Ddpm,
    /// DDIM over `steps` evenly spaced steps with stochasticity `eta` (0 = deterministic).
    Ddim {
        /// Number of denoising steps.
        steps: usize,
        /// 0 = deterministic, 1 = DDPM-like noise.
        eta: f64,
    },
}

/// Where a guidance gradient is applied.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum GuidanceTarget {
    /// `mean -= variance * grad` on the posterior mean (Dhariwal & Nichol's classifier guidance).
    #[default]
    PosteriorMean,
    /// `x0_hat -= grad` on the model's prediction before the step.
    PredictedX0,
}

/// A differentiable objective steering the sampler (e.g. hand-object penetration).
pub trait Guidance {
    /// The gradient (already scaled) of the loss to lower with respect to the current prediction
    /// `x0_hat` `(B, F, feats)`, at denoising step `step` of `total` (0 = first, noisiest), diffusion
    /// timestep `t`; None to skip this step.
    fn gradient(
        &self,
        x0_hat: &Tensor,
        step: usize,
        total: usize,
        t: usize,
    ) -> Result<Option<Tensor>>;
}

/// Settings of one sampling run.
#[derive(Clone, Debug)]
pub struct SampleSettings {
    /// Sampler.
    pub kind: SamplerKind,
    /// Seed of the initial noise and the per-step noise.
    pub seed: u64,
    /// Where guidance applies.
    pub target: GuidanceTarget,
}

fn randn(rng: &mut rand_chacha::ChaCha8Rng, shape: &[usize], device: &Device) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| StandardNormal.sample(rng)).collect();
    Tensor::from_vec(v, shape, device)
}

/// The timesteps a sampler visits, from noisiest to cleanest.
pub fn timesteps(schedule: &Schedule, kind: SamplerKind) -> Vec<usize> {
    let t = schedule.steps();
    match kind {
        SamplerKind::Ddpm => (0..t).rev().collect(),
        SamplerKind::Ddim { steps, .. } => {
            let s = steps.clamp(1, t);
            let mut v: Vec<usize> = (0..s).map(|i| (i * t) / s).collect();
            v.dedup();
            v.reverse();
            v
        }
    }
}

/// Draws samples of `shape` `(B, F, feats)`. `model(x_t, t)` returns the x0 prediction (with any
/// classifier-free guidance already applied); `on_step` is called after every step.
pub fn sample(
    schedule: &Schedule,
    shape: &[usize],
    device: &Device,
    settings: &SampleSettings,
    model: &mut dyn FnMut(&Tensor, usize) -> Result<Tensor>,
    guidance: Option<&dyn Guidance>,
    on_step: &mut dyn FnMut(usize, usize),
) -> Result<Tensor> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(settings.seed);
    let mut x = randn(&mut rng, shape, device)?;
    let ts = timesteps(schedule, settings.kind);
    let total = ts.len();
    let eta = match settings.kind {
        SamplerKind::Ddpm => 1.0,
        SamplerKind::Ddim { eta, .. } => eta,
    };
    for (i, &t) in ts.iter().enumerate() {
        let prev: isize = ts.get(i + 1).map_or(-1, |&p| p as isize);
        let (ab, ab_prev) = (schedule.ab(t as isize), schedule.ab(prev));
        // Detached: the weights are trainable variables, so every output would otherwise carry its
        // autograd graph, and the chain through all steps kept every intermediate alive (3.9 GB
        // after DDPM's 1000 steps).
        let mut x0 = model(&x, t)?.detach();
        let grad = match guidance {
            Some(g) => g.gradient(&x0, i, total, t)?,
            None => None,
        };
        if let (Some(g), GuidanceTarget::PredictedX0) = (&grad, settings.target) {
            x0 = (x0 - g)?;
        }
        // The DDPM posterior over this (possibly respaced) jump.
        let alpha = ab / ab_prev;
        let beta = 1.0 - alpha;
        let post_var = beta * (1.0 - ab_prev) / (1.0 - ab);
        let next = match settings.kind {
            SamplerKind::Ddpm => {
                let c1 = beta * ab_prev.sqrt() / (1.0 - ab);
                let c2 = (1.0 - ab_prev) * alpha.sqrt() / (1.0 - ab);
                let var = match schedule.cfg.variance {
                    Variance::Small => post_var,
                    Variance::Large => {
                        if prev < 0 {
                            schedule.betas[1.min(schedule.steps() - 1)]
                        } else {
                            beta
                        }
                    }
                };
                let mut mean = ((&x0 * c1)? + (&x * c2)?)?;
                if let (Some(g), GuidanceTarget::PosteriorMean) = (&grad, settings.target) {
                    mean = (mean - (g * var)?)?;
                }
                if prev >= 0 {
                    (mean + (randn(&mut rng, shape, device)? * var.sqrt())?)?
                } else {
                    mean
                }
            }
            SamplerKind::Ddim { .. } => {
                let eps = ((&x - (&x0 * ab.sqrt())?)? / (1.0 - ab).sqrt())?;
                let sigma = eta
                    * ((1.0 - ab_prev) / (1.0 - ab) * (1.0 - ab / ab_prev))
                        .max(0.0)
                        .sqrt();
                let dir = (1.0 - ab_prev - sigma * sigma).max(0.0).sqrt();
                let mut mean = ((&x0 * ab_prev.sqrt())? + (eps * dir)?)?;
                if let (Some(g), GuidanceTarget::PosteriorMean) = (&grad, settings.target) {
                    mean = (mean - (g * post_var)?)?;
                }
                if prev >= 0 && sigma > 0.0 {
                    (mean + (randn(&mut rng, shape, device)? * sigma)?)?
                } else {
                    mean
                }
            }
        };
        x = next.detach();
        on_step(i, total);
    }
    Ok(x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::diffusion::{DiffusionConfig, Schedule};

    fn toy() -> Schedule {
        Schedule::new(&DiffusionConfig {
            steps: 100,
            ..Default::default()
        })
    }

    #[test]
    fn an_exact_x0_model_recovers_its_target_and_runs_are_seeded() {
        let s = toy();
        let target = Tensor::new(&[[[0.5f32, -1.0], [2.0, 0.0]]], &Device::Cpu).unwrap();
        for kind in [
            SamplerKind::Ddpm,
            SamplerKind::Ddim {
                steps: 10,
                eta: 0.0,
            },
            SamplerKind::Ddim {
                steps: 20,
                eta: 1.0,
            },
        ] {
            let settings = SampleSettings {
                kind,
                seed: 3,
                target: GuidanceTarget::PosteriorMean,
            };
            let mut calls = 0;
            let mut model = |_x: &Tensor, _t: usize| -> Result<Tensor> {
                calls += 1;
                Ok(target.clone())
            };
            let out = sample(
                &s,
                &[1, 2, 2],
                &Device::Cpu,
                &settings,
                &mut model,
                None,
                &mut |_, _| {},
            )
            .unwrap();
            let err = (out - &target)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(err < 1e-3, "{kind:?}: {err}");
            let expected = match kind {
                SamplerKind::Ddpm => 100,
                SamplerKind::Ddim { steps, .. } => steps,
            };
            assert_eq!(calls, expected);
        }
    }

    #[test]
    fn same_seed_same_sample_other_seed_other_sample() {
        let s = toy();
        let run = |seed: u64| {
            let settings = SampleSettings {
                kind: SamplerKind::Ddim {
                    steps: 10,
                    eta: 1.0,
                },
                seed,
                target: GuidanceTarget::PosteriorMean,
            };
            // A model that shrinks its input: output depends on the noise.
            let mut model = |x: &Tensor, _t: usize| -> Result<Tensor> { x * 0.5 };
            sample(
                &s,
                &[2, 3, 4],
                &Device::Cpu,
                &settings,
                &mut model,
                None,
                &mut |_, _| {},
            )
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
        };
        assert_eq!(run(1), run(1));
        assert_ne!(run(1), run(2));
    }

    /// Pulls every value toward 1 with a quadratic loss.
    struct TowardOne(f64);
    impl Guidance for TowardOne {
        fn gradient(&self, x0: &Tensor, _: usize, _: usize, _: usize) -> Result<Option<Tensor>> {
            Ok(Some(((x0 - 1.0)? * self.0)?))
        }
    }

    #[test]
    fn guidance_moves_samples_toward_lower_loss() {
        let s = toy();
        for target in [GuidanceTarget::PosteriorMean, GuidanceTarget::PredictedX0] {
            let settings = SampleSettings {
                kind: SamplerKind::Ddim {
                    steps: 20,
                    eta: 0.0,
                },
                seed: 0,
                target,
            };
            // The prediction depends on x_t, as a trained model's does, so a nudge to the posterior
            // mean carries into later predictions.
            let mut model = |x: &Tensor, _t: usize| -> Result<Tensor> { x * 0.5 };
            let plain = sample(
                &s,
                &[1, 4, 2],
                &Device::Cpu,
                &settings,
                &mut model,
                None,
                &mut |_, _| {},
            )
            .unwrap();
            let g = TowardOne(0.5);
            let guided = sample(
                &s,
                &[1, 4, 2],
                &Device::Cpu,
                &settings,
                &mut model,
                Some(&g),
                &mut |_, _| {},
            )
            .unwrap();
            let mean = |t: &Tensor| t.mean_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(
                mean(&guided) > mean(&plain) + 0.05,
                "{target:?}: {} vs {}",
                mean(&guided),
                mean(&plain)
            );
        }
    }
}
