//! Inference: image + wrist pixel + task -> K motions, with classifier-free guidance and an
//! optional guidance hook, in the normalised wrist frame (see the module doc of [`crate::model`]).

use super::SightModel;
use crate::denoiser::Conditions;
use crate::diffusion::sampler::{Guidance, GuidanceTarget, SampleSettings, SamplerKind, sample};
use crate::motion::normalize::{Normalized, denormalize};
use crate::motion::pack::{SLOT, UnpackInfo, unpack};
use crate::motion::{Motion, Side};
use crate::vision::crop;
use anyhow::{Result, anyhow};
use candle_core::{DType, Tensor};
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};

/// One request.
#[derive(Clone, Debug)]
pub struct Request<'a> {
    /// The camera image.
    pub image: &'a image::RgbImage,
    /// The wrist pixel the crop is centred on (None: the image centre).
    pub wrist: Option<(f64, f64)>,
    /// The task text.
    pub task: &'a str,
    /// Number of samples K.
    pub samples: usize,
    /// Sampler settings.
    pub settings: SampleSettings,
    /// Classifier-free guidance scale (1 = conditional only); unused by a ReMoDiffuse model
    /// with a four-way mix ([`SightModel::condition_mix`]), whose coefficients stand for it.
    pub cfg_scale: f64,
    /// Generate both hands (else the right hand only).
    pub two_hands: bool,
    /// Whether the object has a moving part (None: as the training data had it for this task).
    pub articulated: Option<bool>,
    /// Condition on the image only (the text is dropped, as condition dropout trained for).
    pub drop_text: bool,
    /// Condition on the text only (the image is dropped).
    pub drop_image: bool,
    /// The object's canonical point cloud (Text2HOI's input; see
    /// [`crate::train::text2hoi::canonical_points`]).
    pub object: Option<&'a [f32]>,
    /// Run Text2HOI's refiner on the samples when the model has one (false: its first stage
    /// alone).
    pub refine: bool,
    /// Start the samples at the first frame the present-state head reads off the image, when the
    /// model has one that inpaints ([`crate::model::present`]); false: the denoiser alone.
    pub present: bool,
}

impl<'a> Request<'a> {
    /// A request with DDIM-50, one sample, seed 0 and the model's guidance scale.
    pub fn new(
        model: &SightModel,
        image: &'a image::RgbImage,
        wrist: Option<(f64, f64)>,
        task: &'a str,
    ) -> Request<'a> {
        Request {
            image,
            wrist,
            task,
            samples: 1,
            settings: SampleSettings {
                kind: SamplerKind::Ddim {
                    steps: 50,
                    eta: 0.0,
                },
                seed: 0,
                target: GuidanceTarget::PosteriorMean,
            },
            cfg_scale: model.cfg.cfg_scale,
            two_hands: false,
            articulated: None,
            drop_text: false,
            drop_image: false,
            object: None,
            refine: true,
            present: true,
        }
    }
}

impl SightModel {
    /// Whether the object of `task` is articulated, as recorded from the training data (a task
    /// never seen is taken as rigid, with a warning).
    pub fn task_articulated(&self, task: &str) -> bool {
        match self.cfg.tasks.get(task) {
            Some(t) => t.articulated,
            None => {
                tracing::warn!(
                    "task '{}' was not in the training data; assuming a rigid object",
                    crate::ros::printable(task, 80)
                );
                false
            }
        }
    }

    /// Samples K motions for a request; `on_step(i, total)` reports progress. Returns motions in
    /// the normalised wrist frame (origin at the right wrist's first-frame position).
    pub fn generate(
        &self,
        req: &Request,
        guidance: Option<&dyn Guidance>,
        on_step: &mut dyn FnMut(usize, usize),
    ) -> Result<Vec<Motion>> {
        Ok(self
            .generate_batch(std::slice::from_ref(req), &[guidance], on_step)?
            .remove(0))
    }

    /// Samples several requests in one batch: every denoising step is one forward pass over all
    /// their samples (and classifier-free-guidance pairs), which keeps both cores busy where one
    /// request alone would leave them waiting. The requests must share sampler, seed and guidance
    /// scale (the first request's are used; the noise of the batch is drawn from its seed, so a
    /// request's samples differ from those it gets alone). `guidance[i]` steers request i.
    pub fn generate_batch(
        &self,
        reqs: &[Request],
        guidance: &[Option<&dyn Guidance>],
        on_step: &mut dyn FnMut(usize, usize),
    ) -> Result<Vec<Vec<Motion>>> {
        self.generate_batch_with(reqs, guidance, on_step, &mut || {})
    }

    /// [`SightModel::generate_batch`], calling `on_loop` once the conditions are encoded, just
    /// before the first denoising step (so callers can time the sampling loop on its own).
    pub fn generate_batch_with(
        &self,
        reqs: &[Request],
        guidance: &[Option<&dyn Guidance>],
        on_step: &mut dyn FnMut(usize, usize),
        on_loop: &mut dyn FnMut(),
    ) -> Result<Vec<Vec<Motion>>> {
        let Some(first) = reqs.first() else {
            return Ok(Vec::new());
        };
        if guidance.len() != reqs.len() {
            return Err(anyhow!(
                "{} guidance hooks for {} requests",
                guidance.len(),
                reqs.len()
            ));
        }
        for r in reqs {
            if r.task.trim().is_empty() {
                return Err(anyhow!("the task text is empty"));
            }
            if r.settings.kind != first.settings.kind
                || r.settings.target != first.settings.target
                || (r.cfg_scale - first.cfg_scale).abs() > 1e-12
                || r.refine != first.refine
                || r.present != first.present
            {
                return Err(anyhow!(
                    "requests batched together must share sampler, guidance scale and refinement"
                ));
            }
        }
        let ks: Vec<usize> = reqs.iter().map(|r| r.samples.max(1)).collect();
        let k: usize = ks.iter().sum();
        let mut crops = Vec::with_capacity(reqs.len());
        let mut texts: Vec<&str> = Vec::with_capacity(k);
        let (mut keep_text, mut keep_image) = (Vec::with_capacity(k), Vec::with_capacity(k));
        for (r, &n) in reqs.iter().zip(&ks) {
            let (u, v) = r
                .wrist
                .unwrap_or_else(|| crate::vision::image_centre(r.image));
            let c = crop(r.image, u, v, &self.cfg.crop).map_err(|e| anyhow!("crop: {e}"))?;
            crops.push(
                crate::vision::to_tensor(&c, &self.device)?
                    .unsqueeze(0)?
                    .repeat((n, 1, 1, 1))?,
            );
            texts.extend(std::iter::repeat_n(r.task, n));
            keep_text.extend(std::iter::repeat_n(if r.drop_text { 0f32 } else { 1.0 }, n));
            keep_image.extend(std::iter::repeat_n(
                if r.drop_image { 0f32 } else { 1.0 },
                n,
            ));
        }
        let mut cond = self.conditions(&texts, &Tensor::cat(&crops, 0)?)?;
        if self.cfg.arch == crate::denoiser::Arch::Text2Hoi {
            let mut pts = Vec::new();
            for (r, &n) in reqs.iter().zip(&ks) {
                let p = r.object.ok_or_else(|| {
                    anyhow!("a Text2HOI model needs the object's point cloud (its mesh)")
                })?;
                let want = crate::denoiser::text2hoi::POINTS * crate::denoiser::text2hoi::POINT_DIM;
                if p.len() != want {
                    return Err(anyhow!(
                        "object point cloud has {} values; Text2HOI takes {want}",
                        p.len()
                    ));
                }
                for _ in 0..n {
                    pts.extend_from_slice(p);
                }
            }
            cond.object = Some(Tensor::from_vec(
                pts,
                (
                    k,
                    crate::denoiser::text2hoi::POINTS,
                    crate::denoiser::text2hoi::POINT_DIM,
                ),
                &self.device,
            )?);
        }
        let keep_text = Tensor::from_vec(keep_text, k, &self.device)?;
        cond.text_mask = cond.text_mask.broadcast_mul(&keep_text.unsqueeze(1)?)?;
        cond.image_mask = (cond.image_mask * Tensor::from_vec(keep_image, k, &self.device)?)?;
        if let Some(r) = cond.retrieved.as_mut() {
            // The retrieval is picked by the text: a request that drops the text drops it too
            // (the raw-token path drops it with the text anyway).
            r.mask = (&r.mask * &keep_text)?;
        }
        // The present-state head reads the conditions as the request leaves them, as in training;
        // it runs when its first frame is inpainted or its rotation turns the samples.
        let inpaint = first.present && self.cfg.present.as_ref().is_some_and(|p| p.inpaint);
        let head = self
            .present
            .as_ref()
            .filter(|h| inpaint || h.axes)
            .map(|h| h.forward(&cond))
            .transpose()?;
        let present = match (&self.present, &self.cfg.present, &head) {
            (Some(h), Some(pc), Some(pred)) if inpaint => {
                Some(h.anchoring(pred, self.cfg.frames, self.cfg.features(), pc.mode)?)
            }
            _ => None,
        };
        // An object-axes model's samples are turned into camera axes by the orientation its head
        // reads off the image.
        let to_camera = match (&self.present, &head) {
            (Some(h), Some(pred)) => h.to_camera(pred)?,
            _ => None,
        };
        let (f, feats) = (self.cfg.frames, self.cfg.features());
        let mut model: StepModel<'_> = match self.condition_mix() {
            Some(mix) => self.four_way_model(&cond, k, mix, first.settings.seed)?,
            None => self.pair_model(&cond, k, first.cfg_scale)?,
        };
        if let Some(anchor) = present {
            let mut inner = model;
            model = Box::new(move |x: &Tensor, t: usize| anchor.apply(&inner(x, t)?));
        }
        let rows_of = RowGuidance::new(&ks, guidance);
        let hook: Option<&dyn Guidance> = match guidance {
            [single] => *single,
            _ if guidance.iter().all(Option::is_none) => None,
            _ => Some(&rows_of),
        };
        on_loop();
        let x = sample(
            &self.schedule,
            &[k, f, feats],
            &self.device,
            &first.settings,
            &mut *model,
            hook,
            on_step,
        )?;
        let x = match (&self.refiner, &cond.object, first.refine) {
            (Some(_), Some(points), true) => {
                let contact = self
                    .denoiser
                    .contact_map(&cond)?
                    .ok_or_else(|| anyhow!("the refiner needs Text2HOI's contact estimate"))?;
                let left: Vec<bool> = reqs
                    .iter()
                    .zip(&ks)
                    .flat_map(|(r, &n)| std::iter::repeat_n(r.two_hands, n))
                    .collect();
                self.refine(&x, points, &contact, &left)?
            }
            _ => x,
        };
        let mut out = Vec::with_capacity(reqs.len());
        let mut at = 0;
        for (r, &n) in reqs.iter().zip(&ks) {
            let mut motions = self.decode(
                &x.narrow(0, at, n)?,
                r.two_hands,
                r.articulated
                    .unwrap_or_else(|| self.task_articulated(r.task)),
            )?;
            if let Some(rs) = &to_camera {
                for (m, rot) in motions.iter_mut().zip(&rs[at..at + n]) {
                    m.rotate(rot);
                }
            }
            out.push(motions);
            at += n;
        }
        Ok(out)
    }

    /// Standardised samples `(K, F, feats)` for encoded-ready conditions of K rows, unguided, at
    /// classifier-free guidance `scale` (the first stage of Text2HOI's refiner training).
    pub fn sample_conditions(
        &self,
        cond: &Conditions,
        settings: &SampleSettings,
        scale: f64,
    ) -> Result<Tensor> {
        let k = cond.text.dim(0)?;
        let mut model = match self.condition_mix() {
            Some(mix) => self.four_way_model(cond, k, mix, settings.seed)?,
            None => self.pair_model(cond, k, scale)?,
        };
        let shape = [k, self.cfg.frames, self.cfg.features()];
        let x = sample(
            &self.schedule,
            &shape,
            &self.device,
            settings,
            &mut *model,
            None,
            &mut |_, _| {},
        )?;
        Ok(x.detach())
    }

    /// ReMoDiffuse's four-way condition mix, if the model samples with it (the retrieval path
    /// with a [`crate::denoiser::Mix`]); else classifier-free guidance at the request's scale.
    pub fn condition_mix(&self) -> Option<crate::denoiser::Mix> {
        match self.cfg.arch {
            crate::denoiser::Arch::ReMoDiffuse => self.cfg.denoiser.retrieval.as_ref()?.mix,
            _ => None,
        }
    }

    /// The sampler's model for classifier-free guidance at `scale` over `cond` (k rows): one
    /// conditional pass, or conditional and unconditional halves in one batched pass per step.
    fn pair_model<'s>(&'s self, cond: &Conditions, k: usize, scale: f64) -> Result<StepModel<'s>> {
        let guided = uses_cfg_pair(scale);
        let enc = if guided {
            // The unconditional half drops text, image and retrieval.
            let zero = [1f32, 0.0];
            self.denoiser.encode_conditions(&Conditions {
                text: cat2(&cond.text)?,
                text_mask: Tensor::cat(&[&cond.text_mask, &cond.text_mask.zeros_like()?], 0)?,
                image: cat2(&cond.image)?,
                image_mask: Tensor::cat(&[&cond.image_mask, &cond.image_mask.zeros_like()?], 0)?,
                retrieved: cond
                    .retrieved
                    .as_ref()
                    .map(|r| r.repeat_masked(&zero))
                    .transpose()?,
                object: cond.object.as_ref().map(cat2).transpose()?,
                contact: None,
            })?
        } else {
            self.denoiser.encode_conditions(cond)?
        };
        let rows = if guided { 2 * k } else { k };
        let frame_mask = Tensor::ones((rows, self.cfg.frames), DType::F32, &self.device)?;
        Ok(Box::new(move |x: &Tensor, t: usize| {
            let tt = Tensor::full(t as f32, rows, x.device())?;
            let xin = if guided {
                Tensor::cat(&[x, x], 0)?
            } else {
                x.clone()
            };
            let out = self.predict_x0(&xin, t, &tt, &enc, &frame_mask)?;
            if guided {
                let (c, u) = (out.narrow(0, 0, k)?, out.narrow(0, k, k)?);
                &u + ((c - &u)? * scale)?
            } else {
                Ok(out)
            }
        }))
    }

    /// The sampler's model for ReMoDiffuse's four-way mix over `cond` (k rows): the condition
    /// sets [both, retrieval only, text only, none] in one encoding; a coarse step (t > T / 10)
    /// runs only the pair a coin (seeded by `seed`) picks, as the official code uses only that
    /// pair's outputs, and a fine step all four.
    fn four_way_model<'s>(
        &'s self,
        cond: &Conditions,
        k: usize,
        mix: crate::denoiser::Mix,
        seed: u64,
    ) -> Result<StepModel<'s>> {
        let enc4 = self.denoiser.encode_conditions(&four_way(cond)?)?;
        let narrow = |start: usize| -> candle_core::Result<crate::denoiser::Encoded> {
            let n = |t: &Tensor| t.narrow(0, start, 2 * k);
            Ok((
                n(&enc4.0)?,
                n(&enc4.1)?,
                n(&enc4.2)?,
                enc4.3
                    .as_ref()
                    .map(|r| Ok::<_, candle_core::Error>((n(&r.0)?, n(&r.1)?, n(&r.2)?)))
                    .transpose()?,
            ))
        };
        let (both_retr, text_none) = (narrow(0)?, narrow(2 * k)?);
        let f = self.cfg.frames;
        let (fm2, fm4) = (
            Tensor::ones((2 * k, f), DType::F32, &self.device)?,
            Tensor::ones((4 * k, f), DType::F32, &self.device)?,
        );
        let steps = self.schedule.steps();
        // The official coin is Python's `random`, unseeded; ours follows the request's seed so
        // that a seed reproduces its samples.
        let mut coin_rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x9E37_79B9_7F4A_7C15);
        Ok(Box::new(move |x: &Tensor, t: usize| {
            let u = t as f64 / steps as f64;
            let rows = |n: usize| Tensor::full(t as f32, n * k, x.device());
            if u > 0.1 {
                let coin = coin_rng.random_bool(0.5);
                let w = mix.weights(u, coin); // [both, text, retr, none]
                let (enc, (wa, wb)) = if coin {
                    (&both_retr, (w[0], w[2]))
                } else {
                    (&text_none, (w[1], w[3]))
                };
                let o = self.predict_x0(&Tensor::cat(&[x, x], 0)?, t, &rows(2)?, enc, &fm2)?;
                (o.narrow(0, 0, k)? * wa)? + (o.narrow(0, k, k)? * wb)?
            } else {
                let o =
                    self.predict_x0(&Tensor::cat(&[x, x, x, x], 0)?, t, &rows(4)?, &enc4, &fm4)?;
                let g = |i: usize| o.narrow(0, i * k, k);
                let w = mix.weights(u, false);
                (((g(0)? * w[0])? + (g(2)? * w[1])?)? + (g(1)? * w[2])?)? + (g(3)? * w[3])?
            }
        }))
    }

    /// The denoiser's x0 prediction for `x` at step `t` (`tt` the `(B,)` tensor of it); a
    /// noise-predicting network's output is turned into x0 with the schedule.
    pub fn predict_x0(
        &self,
        x: &Tensor,
        t: usize,
        tt: &Tensor,
        enc: &crate::denoiser::Encoded,
        frame_mask: &Tensor,
    ) -> candle_core::Result<Tensor> {
        let out = self.denoiser.forward_inference(x, tt, enc, frame_mask)?;
        if self.cfg.arch.predicts_noise() {
            return self.schedule.x0_from_eps(x, t, &out);
        }
        self.x0_from_output(x, &vec![t; x.dim(0)?], out)
    }

    /// x0 from an x0-predicting network's raw output at per-row steps `ts`: the output itself, or
    /// with the skip connection of [`crate::denoiser::DenoiserConfig::skip`].
    pub fn x0_from_output(
        &self,
        x: &Tensor,
        ts: &[usize],
        out: Tensor,
    ) -> candle_core::Result<Tensor> {
        if !self.cfg.denoiser.skip {
            return Ok(out);
        }
        let only = match self.cfg.denoiser.skip_values {
            crate::denoiser::SkipValues::All => Vec::new(),
            crate::denoiser::SkipValues::Trajectory => self.cfg.layout.trajectory_values(),
        };
        self.schedule
            .x0_from_skip(x, ts, &self.stats.spread, &only, &out)
    }

    /// Standardised model output `(K, F, feats)` -> motions (normalised wrist frame).
    pub fn decode(&self, x: &Tensor, two_hands: bool, articulated: bool) -> Result<Vec<Motion>> {
        let (k, f, _) = x.dims3()?;
        let x = self.stats.invert_tensor(x)?;
        let data: Vec<f32> = x.flatten_all()?.to_vec1()?;
        let layout = &self.cfg.layout;
        let j = layout.joints();
        let mut present = vec![false; j];
        for (hi, side) in layout.hands.iter().enumerate() {
            if *side == Side::Right || two_hands {
                present[hi * 16..(hi + 1) * 16]
                    .iter_mut()
                    .for_each(|p| *p = true);
            }
        }
        for p in 0..layout.object_parts.min(if articulated { 2 } else { 1 }) {
            present[layout.part_slot(p).expect("p < parts")] = true;
        }
        let betas = vec![self.cfg.betas; layout.hands.len()];
        let info = UnpackInfo {
            present: &present,
            betas: &betas,
            fps: self.cfg.fps,
        };
        let n = f * j * SLOT;
        (0..k)
            .map(|i| {
                let m =
                    unpack(&data[i * n..(i + 1) * n], f, layout, &info).map_err(|e| anyhow!(e))?;
                // Decode object poses from wrist-relative back to the wrist frame.
                Ok(denormalize(&Normalized {
                    motion: m,
                    origin: Vector3::zeros(),
                    reference: Some(Side::Right),
                }))
            })
            .collect()
    }
}

/// The sampler's model: x_t and the step t to the (guided) x0 prediction.
type StepModel<'a> = Box<dyn FnMut(&Tensor, usize) -> candle_core::Result<Tensor> + 'a>;

/// `t` twice along the batch.
fn cat2(t: &Tensor) -> candle_core::Result<Tensor> {
    Tensor::cat(&[t, t], 0)
}

/// ReMoDiffuse's four condition sets of `cond` (k rows) as 4k rows, in the order [both,
/// retrieval only, text only, none]: the text (and the image, which "-I" counts with the text)
/// kept in the first and third, the retrieval in the first two.
pub fn four_way(cond: &Conditions) -> candle_core::Result<Conditions> {
    let r = cond.retrieved.as_ref().ok_or_else(|| {
        candle_core::Error::Msg("the four-way mix needs retrieved motions".into())
    })?;
    let keep = |m: &Tensor| -> candle_core::Result<Tensor> {
        let z = m.zeros_like()?;
        Tensor::cat(&[m, &z, m, &z], 0)
    };
    let cat4 = |t: &Tensor| Tensor::cat(&[t, t, t, t], 0);
    Ok(Conditions {
        text: cat4(&cond.text)?,
        text_mask: keep(&cond.text_mask)?,
        image: cat4(&cond.image)?,
        image_mask: keep(&cond.image_mask)?,
        retrieved: Some(r.repeat_masked(&[1.0, 1.0, 0.0, 0.0])?),
        object: cond.object.as_ref().map(cat4).transpose()?,
        contact: None,
    })
}

/// Whether classifier-free guidance at `scale` needs the unconditional half (at 1 the
/// conditional prediction alone is the answer).
pub fn uses_cfg_pair(scale: f64) -> bool {
    (scale - 1.0).abs() > 1e-9
}

/// Guidance for a batch of requests: each hook sees only its own request's rows.
struct RowGuidance<'a> {
    parts: Vec<(usize, usize, Option<&'a dyn Guidance>)>,
}

impl<'a> RowGuidance<'a> {
    fn new(ks: &[usize], hooks: &[Option<&'a dyn Guidance>]) -> Self {
        let mut at = 0;
        let parts = ks
            .iter()
            .zip(hooks)
            .map(|(&n, h)| {
                at += n;
                (at - n, n, *h)
            })
            .collect();
        RowGuidance { parts }
    }
}

impl Guidance for RowGuidance<'_> {
    fn gradient(
        &self,
        x0_hat: &Tensor,
        step: usize,
        total: usize,
        t: usize,
    ) -> candle_core::Result<Option<Tensor>> {
        let mut grads = Vec::with_capacity(self.parts.len());
        let mut any = false;
        for &(at, n, hook) in &self.parts {
            let rows = x0_hat.narrow(0, at, n)?;
            let g = match hook {
                Some(h) => h.gradient(&rows, step, total, t)?,
                None => None,
            };
            any |= g.is_some();
            grads.push(match g {
                Some(g) => g,
                None => rows.zeros_like()?,
            });
        }
        if any {
            Ok(Some(Tensor::cat(&grads, 0)?))
        } else {
            Ok(None)
        }
    }
}
