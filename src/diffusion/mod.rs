//! Gaussian diffusion as the paper uses it: DDPM (Ho et al. 2020) with T = 1000 linear betas, the
//! model predicting x0, the loss L_rec + lambda_vel * L_vel, and the samplers ([`sampler`]).

pub mod sampler;

use candle_core::{Result, Tensor};
use serde::{Deserialize, Serialize};

/// Posterior variance choice of the reverse process.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Variance {
    /// beta_tilde (MDM's "fixed small").
    Small,
    /// beta (ReMoDiffuse's "fixed large").
    Large,
}

/// How the betas run over the T steps.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BetaSchedule {
    /// `beta_start .. beta_end` linearly (DDPM; ReMoDiffuse, MotionDiffuse, the paper).
    #[default]
    Linear,
    /// Nichol & Dhariwal's cosine alpha_bar (MDM's `get_named_beta_schedule("cosine")`);
    /// `beta_start` and `beta_end` are not used.
    Cosine,
}

/// Diffusion settings stored with a model (missing fields take the defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DiffusionConfig {
    /// Number of diffusion steps T.
    pub steps: usize,
    /// First beta at T = 1000 (scaled by 1000 / T).
    pub beta_start: f64,
    /// Last beta at T = 1000 (scaled by 1000 / T).
    pub beta_end: f64,
    /// Reverse-process variance.
    pub variance: Variance,
    /// Weight of the velocity loss.
    pub lambda_vel: f64,
    /// Weight of the trajectory values (each hand's wrist slot and the object parts' slots) in
    /// both loss terms, relative to the finger joints' 1 (1 = the paper's unweighted mean).
    pub trajectory_weight: f64,
    /// Shape of the beta schedule.
    pub schedule: BetaSchedule,
}

impl Default for DiffusionConfig {
    fn default() -> Self {
        DiffusionConfig {
            steps: 1000,
            beta_start: 1e-4,
            beta_end: 0.02,
            variance: Variance::Small,
            lambda_vel: 1.0,
            trajectory_weight: 1.0,
            schedule: BetaSchedule::Linear,
        }
    }
}

/// The precomputed schedule (f64, indexed by timestep 0..T).
#[derive(Clone, Debug)]
pub struct Schedule {
    /// Betas.
    pub betas: Vec<f64>,
    /// Cumulative products of (1 - beta).
    pub alphas_cumprod: Vec<f64>,
    /// Settings it was made from.
    pub cfg: DiffusionConfig,
}

impl Schedule {
    /// The betas of `cfg.schedule`: linear `beta_start .. beta_end` scaled by 1000 / T, or the
    /// cosine schedule (offset s = 0.008, betas clipped at 0.999 as in improved DDPM and MDM).
    pub fn new(cfg: &DiffusionConfig) -> Schedule {
        let t = cfg.steps.max(1);
        let betas: Vec<f64> = match cfg.schedule {
            BetaSchedule::Linear => {
                let s = 1000.0 / t as f64;
                let (b0, b1) = (cfg.beta_start * s, cfg.beta_end * s);
                (0..t)
                    .map(|i| {
                        if t == 1 {
                            b0
                        } else {
                            b0 + (b1 - b0) * i as f64 / (t - 1) as f64
                        }
                    })
                    .collect()
            }
            BetaSchedule::Cosine => {
                let ab = |i: usize| {
                    let x = (i as f64 / t as f64 + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2;
                    x.cos().powi(2)
                };
                (0..t)
                    .map(|i| (1.0 - ab(i + 1) / ab(i)).min(0.999))
                    .collect()
            }
        };
        let mut ac = Vec::with_capacity(t);
        let mut p = 1.0;
        for b in &betas {
            p *= 1.0 - b;
            ac.push(p);
        }
        Schedule {
            betas,
            alphas_cumprod: ac,
            cfg: cfg.clone(),
        }
    }

    /// T.
    pub fn steps(&self) -> usize {
        self.betas.len()
    }

    /// alpha_bar at step t, with alpha_bar(-1) = 1.
    pub fn ab(&self, t: isize) -> f64 {
        if t < 0 {
            1.0
        } else {
            self.alphas_cumprod[t as usize]
        }
    }

    /// `x_t = sqrt(ab_t) x0 + sqrt(1 - ab_t) noise`, per batch element timesteps `t`.
    pub fn q_sample(&self, x0: &Tensor, t: &[usize], noise: &Tensor) -> Result<Tensor> {
        let b = x0.dim(0)?;
        let a: Vec<f32> = t
            .iter()
            .map(|&i| self.alphas_cumprod[i].sqrt() as f32)
            .collect();
        let s: Vec<f32> = t
            .iter()
            .map(|&i| (1.0 - self.alphas_cumprod[i]).sqrt() as f32)
            .collect();
        let shape = [b, 1, 1];
        let a = Tensor::from_vec(a, &shape[..x0.rank()], x0.device())?;
        let s = Tensor::from_vec(s, &shape[..x0.rank()], x0.device())?;
        x0.broadcast_mul(&a)? + noise.broadcast_mul(&s)?
    }

    /// x0 from a network with a skip connection (`DenoiserConfig::skip`), per row of the batch and
    /// per feature with data spread `s` (EDM's preconditioning in VP form):
    /// `c_skip x_t + c_out out` with `c_skip = s^2 sqrt(ab) / (s^2 ab + 1 - ab)` and
    /// `c_out = s sqrt(1 - ab) / sqrt(s^2 ab + 1 - ab)`. `c_skip x_t` is the best linear guess of
    /// x0 from x_t for data of that spread, so near t = 0 the network need not copy its input
    /// through its latent, and values that barely vary get no noise leaked into them. With `s` = 1
    /// (or empty) this is the v-parameterisation of Salimans & Ho, 2022. Where `only` (if not
    /// empty) is false, x0 is the output alone.
    pub fn x0_from_skip(
        &self,
        x: &Tensor,
        t: &[usize],
        spread: &[f32],
        only: &[bool],
        out: &Tensor,
    ) -> Result<Tensor> {
        let (b, _, feats) = x.dims3()?;
        let (mut skip, mut scale) = (Vec::with_capacity(b * feats), Vec::with_capacity(b * feats));
        for &ti in t {
            let ab = self.alphas_cumprod[ti];
            for i in 0..feats {
                if !only.get(i).copied().unwrap_or(true) {
                    skip.push(0.0);
                    scale.push(1.0);
                    continue;
                }
                let s2 = spread.get(i).map_or(1.0, |&s| (s as f64) * (s as f64));
                let d = s2 * ab + 1.0 - ab;
                skip.push((s2 * ab.sqrt() / d) as f32);
                scale.push((s2.sqrt() * (1.0 - ab).sqrt() / d.sqrt()) as f32);
            }
        }
        let skip = Tensor::from_vec(skip, (b, 1, feats), x.device())?;
        let scale = Tensor::from_vec(scale, (b, 1, feats), x.device())?;
        x.broadcast_mul(&skip)? + out.broadcast_mul(&scale)?
    }

    /// The x0 that `x_t` and a noise prediction `eps` at step `t` imply (inverts [`Schedule::q_sample`]),
    /// for noise-predicting networks.
    pub fn x0_from_eps(&self, x: &Tensor, t: usize, eps: &Tensor) -> Result<Tensor> {
        let ab = self.ab(t as isize);
        (x - (eps * (1.0 - ab).sqrt())?)? / ab.sqrt()
    }
}

/// The paper's loss on predicted `x0_hat` vs `x0` `(B, F, feats)` with an element mask of the same
/// shape (1 = counted: a real frame and a feature of a present hand or part):
/// `L_rec` = masked mean of `(x0_hat - x0)^2`; `L_vel` = masked mean of the squared difference of
/// frame-to-frame changes, over pairs of frames both counted. Returns `(total, L_rec, L_vel)`.
pub fn loss(
    x0_hat: &Tensor,
    x0: &Tensor,
    mask: &Tensor,
    lambda_vel: f64,
) -> Result<(Tensor, Tensor, Tensor)> {
    let f = x0.dim(1)?;
    let masked_mean = |d: &Tensor, m: &Tensor| -> Result<Tensor> {
        let n = m.sum_all()?.clamp(1.0, f64::MAX)?;
        (d.sqr()? * m)?.sum_all()?.broadcast_div(&n)
    };
    let rec = masked_mean(&(x0_hat - x0)?, mask)?;
    let vel = if f > 1 {
        let dv = |x: &Tensor| -> Result<Tensor> { x.narrow(1, 1, f - 1)? - x.narrow(1, 0, f - 1)? };
        // The smaller weight of the two frames (for 0/1 masks: both counted).
        let m = mask
            .narrow(1, 1, f - 1)?
            .minimum(&mask.narrow(1, 0, f - 1)?)?;
        masked_mean(&(dv(x0_hat)? - dv(x0)?)?, &m)?
    } else {
        rec.zeros_like()?
    };
    let total = (&rec + (&vel * lambda_vel)?)?;
    Ok((total, rec, vel))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn the_noise_prediction_inverts_q_sample() {
        let s = Schedule::new(&DiffusionConfig::default());
        let x0 = Tensor::randn(0f32, 1.0, (1, 6, 9), &Device::Cpu).unwrap();
        let noise = Tensor::randn(0f32, 1.0, (1, 6, 9), &Device::Cpu).unwrap();
        for t in [0, 500, 999] {
            let xt = s.q_sample(&x0, &[t], &noise).unwrap();
            let back = s.x0_from_eps(&xt, t, &noise).unwrap();
            let err = (back - &x0)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(err < 1e-2, "t = {t}: {err}");
        }
    }

    #[test]
    fn the_cosine_schedule_follows_improved_ddpm() {
        let s = Schedule::new(&DiffusionConfig {
            schedule: BetaSchedule::Cosine,
            ..Default::default()
        });
        // Values of improved-diffusion's `betas_for_alpha_bar` at T = 1000 (python, float64).
        assert!((s.betas[0] - 4.128422e-5).abs() < 1e-10, "{}", s.betas[0]);
        assert!(
            (s.betas[500] - 3.155691e-3).abs() < 1e-8,
            "{}",
            s.betas[500]
        );
        assert_eq!(s.betas[999], 0.999, "the last beta is clipped");
        assert!((s.ab(499) - 0.493844).abs() < 1e-6, "{}", s.ab(499));
        assert!(s.betas.windows(2).all(|w| w[0] < w[1]));
    }

    #[test]
    fn schedule_matches_the_linear_definition() {
        let s = Schedule::new(&DiffusionConfig::default());
        assert_eq!(s.steps(), 1000);
        assert!((s.betas[0] - 1e-4).abs() < 1e-12 && (s.betas[999] - 0.02).abs() < 1e-12);
        assert!((s.ab(0) - (1.0 - 1e-4)).abs() < 1e-12);
        assert!(s.ab(999) < 1e-4, "nearly pure noise at T");
        let s100 = Schedule::new(&DiffusionConfig {
            steps: 100,
            ..Default::default()
        });
        assert!(
            (s100.betas[99] - 0.2).abs() < 1e-12,
            "betas scale with 1000 / T"
        );
    }

    #[test]
    fn loss_on_a_hand_computed_case() {
        let d = Device::Cpu;
        // One sequence, 3 frames, 2 features.
        let x0 = Tensor::new(&[[[0f32, 0.0], [1.0, 0.0], [2.0, 0.0]]], &d).unwrap();
        let xh = Tensor::new(&[[[1f32, 0.0], [1.0, 0.0], [1.0, 0.0]]], &d).unwrap();
        let ones = x0.ones_like().unwrap();
        let (total, rec, vel) = loss(&xh, &x0, &ones, 1.0).unwrap();
        // rec: errors (1, 0, -1, 0, 0, 0)^2 / 6 = 2/6. vel: dxh = (0, 0), dx0 = (1, 1) on feature 0
        // -> (1 + 1 + 0 + 0) / 4 = 0.5.
        assert!((rec.to_scalar::<f32>().unwrap() - 2.0 / 6.0).abs() < 1e-6);
        assert!((vel.to_scalar::<f32>().unwrap() - 0.5).abs() < 1e-6);
        assert!((total.to_scalar::<f32>().unwrap() - (2.0 / 6.0 + 0.5)).abs() < 1e-6);
        // Masking frame 2 out: rec over frames 0-1 = 1/4; vel over the pair (0, 1) only = 1/2.
        let m = Tensor::new(&[[[1f32, 1.0], [1.0, 1.0], [0.0, 0.0]]], &d).unwrap();
        let (_, rec, vel) = loss(&xh, &x0, &m, 1.0).unwrap();
        assert!((rec.to_scalar::<f32>().unwrap() - 0.25).abs() < 1e-6);
        assert!((vel.to_scalar::<f32>().unwrap() - 0.5).abs() < 1e-6);
    }

    #[test]
    fn weighted_loss_is_a_weighted_mean() {
        let d = Device::Cpu;
        let x0 = Tensor::new(&[[[0f32, 0.0], [1.0, 0.0], [2.0, 0.0]]], &d).unwrap();
        let xh = Tensor::new(&[[[1f32, 0.0], [1.0, 0.0], [1.0, 0.0]]], &d).unwrap();
        // Feature 0 weighs 3, feature 1 weighs 1: rec = 3 * (1 + 0 + 1) / (3 * 3 + 3) = 0.5;
        // vel: feature 0's two pairs, each error 1, weight 3: 6 / (3 * 2 + 2) = 0.75.
        let w = Tensor::new(&[[[3f32, 1.0], [3.0, 1.0], [3.0, 1.0]]], &d).unwrap();
        let (_, rec, vel) = loss(&xh, &x0, &w, 1.0).unwrap();
        assert!((rec.to_scalar::<f32>().unwrap() - 0.5).abs() < 1e-6);
        assert!((vel.to_scalar::<f32>().unwrap() - 0.75).abs() < 1e-6);
    }

    #[test]
    fn the_skip_connection_is_the_v_parameterisation() {
        let s = Schedule::new(&DiffusionConfig::default());
        let x0 = Tensor::randn(0f32, 1.0, (2, 6, 9), &Device::Cpu).unwrap();
        let noise = Tensor::randn(0f32, 1.0, (2, 6, 9), &Device::Cpu).unwrap();
        let ts = [3, 700];
        let xt = s.q_sample(&x0, &ts, &noise).unwrap();
        // The output that gives x0 back exactly is -v = sqrt(1 - ab) x0 - sqrt(ab) noise.
        let coef = |f: fn(f64) -> f64| {
            Tensor::from_vec(
                ts.iter()
                    .map(|&t| f(s.alphas_cumprod[t]) as f32)
                    .collect::<Vec<_>>(),
                (2, 1, 1),
                &Device::Cpu,
            )
            .unwrap()
        };
        let minus_v = (x0.broadcast_mul(&coef(|ab| (1.0 - ab).sqrt())).unwrap()
            - noise.broadcast_mul(&coef(f64::sqrt)).unwrap())
        .unwrap();
        let back = s.x0_from_skip(&xt, &ts, &[], &[], &minus_v).unwrap();
        let err = (back - &x0)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(err < 1e-4, "{err}");
        // Near t = 0 a zero output already returns x_t, which is almost x0.
        let near = s
            .x0_from_skip(&xt, &ts, &[], &[], &xt.zeros_like().unwrap())
            .unwrap()
            .narrow(0, 0, 1)
            .unwrap();
        let err = (near - x0.narrow(0, 0, 1).unwrap())
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(err < 0.1, "{err}");
    }

    #[test]
    fn a_feature_that_barely_varies_gets_no_noise_from_the_skip() {
        let s = Schedule::new(&DiffusionConfig::default());
        let xt = Tensor::ones((1, 2, 2), DType::F32, &Device::Cpu).unwrap();
        let zero = xt.zeros_like().unwrap();
        // Feature 0 spreads like unit-variance data (v-parameterisation), feature 1 hardly at all.
        let x0 = s
            .x0_from_skip(&xt, &[500], &[1.0, 1e-3], &[], &zero)
            .unwrap()
            .to_vec3::<f32>()
            .unwrap();
        let ab = s.alphas_cumprod[500];
        assert!((x0[0][0][0] as f64 - ab.sqrt()).abs() < 1e-5);
        assert!(x0[0][0][1].abs() < 1e-5, "{}", x0[0][0][1]);
    }

    #[test]
    fn values_outside_the_skip_are_the_output_alone() {
        let s = Schedule::new(&DiffusionConfig::default());
        let xt = Tensor::ones((1, 2, 2), DType::F32, &Device::Cpu).unwrap();
        let out = Tensor::new(&[[[0.5f32, 0.25], [0.5, 0.25]]], &Device::Cpu).unwrap();
        let x0 = s
            .x0_from_skip(&xt, &[500], &[1.0, 1.0], &[true, false], &out)
            .unwrap()
            .to_vec3::<f32>()
            .unwrap();
        let ab = s.alphas_cumprod[500];
        assert!((x0[0][0][0] as f64 - (ab.sqrt() + 0.5 * (1.0 - ab).sqrt())).abs() < 1e-5);
        assert_eq!(x0[0][1][1], 0.25);
    }
}
