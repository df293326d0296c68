//! `sight bench`: end-to-end latency figures of the pipeline on one machine, in one run: per
//! request p50/p95 for each sampler with and without guidance, the denoiser step against its
//! multiply-accumulate count and a plain matmul of the same size, retrieval, encoders, peak memory.

use super::node::ParamArgs;
use crate::diffusion::sampler::{GuidanceTarget, SampleSettings, SamplerKind};
use crate::guidance::penetration::PenetrationGuidance;
use crate::model::SightModel;
use crate::ros::pipeline::{Input, Pipeline};
use anyhow::{Result, anyhow, bail};
use candle_core::{DType, Device, Tensor};
use std::path::PathBuf;
use std::time::Instant;

/// Arguments of `sight bench`.
#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// Recording whose first image and task are the request.
    #[arg(long, default_value = "bags/demo")]
    pub bag: PathBuf,
    /// Requests per setting (p50 and p95 over them).
    #[arg(long, default_value_t = 5)]
    pub requests: usize,
    /// Leave out DDPM-1000 (the slowest setting).
    #[arg(long)]
    pub no_ddpm: bool,
    /// Sample this many frames instead of the model's own (speed only: a model trained on fewer
    /// frames has untrained positions beyond them; at most its position embedding's size).
    #[arg(long)]
    pub frames: Option<usize>,
    /// Also measure quality: FID and IV of every sampler setting on this dataset's test split,
    /// from the evaluation suite (at the model's own length).
    #[arg(long)]
    pub quality: Option<PathBuf>,
    /// Test sequences per task for --quality.
    #[arg(long, default_value_t = 4)]
    pub per_task: usize,
    /// Action classifier for --quality's FID.
    #[arg(long, default_value = "models/default/classifier")]
    pub classifier: PathBuf,
    /// Compare with a peer instead: `torch` times a PyTorch re-implementation of the step and the
    /// guidance (benches/torch/peer.py, its own venv) beside sight's, at F = 48 and 196.
    #[arg(long, value_parser = ["torch"])]
    pub peer: Option<String>,
    /// Time only the node's configured request (guided DDIM-10 by default) and where its time
    /// goes: each phase of the answer, the sampling loop and what lies outside it.
    #[arg(long)]
    pub request: bool,
    /// Interleaved rounds of the peer comparison.
    #[arg(long, default_value_t = 5)]
    pub peer_rounds: usize,
    /// The peer's script.
    #[arg(long, default_value = "benches/torch/peer.py")]
    pub peer_script: PathBuf,
    /// Parameters (checkpoint, database, ...).
    #[command(flatten)]
    pub params: ParamArgs,
}

fn percentile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn time_ms(n: usize, mut f: impl FnMut() -> Result<()>) -> Result<Vec<f64>> {
    (0..n)
        .map(|_| {
            let t = Instant::now();
            f()?;
            Ok(t.elapsed().as_secs_f64() * 1e3)
        })
        .collect()
}

/// Peak resident memory of this process, MB (Linux).
fn peak_mb() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace()
        .nth(1)?
        .parse::<f64>()
        .ok()
        .map(|kb| kb / 1024.0)
}

/// What `--quality` evaluates with, read once for every sampler setting.
struct QualityInputs {
    model: SightModel,
    ds: crate::data::format::Dataset,
    db: crate::retrieval::Database,
    classifier: crate::eval::classifier::Classifier,
    hands: crate::hand::pair::HandPair,
}

impl QualityInputs {
    fn load(
        a: &BenchArgs,
        p: &crate::ros::params::Params,
        data: &std::path::Path,
    ) -> Result<QualityInputs> {
        let ck = std::path::Path::new(&p.checkpoint);
        let model = SightModel::load(ck, &Default::default())?;
        let ds = crate::data::format::Dataset::open(data)?;
        let mano = (!p.mano.is_empty()).then(|| std::path::Path::new(&p.mano));
        let hands = crate::hand::pair::for_run(mano, Some((ck, &model)), Some(&ds))?;
        Ok(QualityInputs {
            model,
            ds,
            db: crate::retrieval::Database::open(std::path::Path::new(&p.database))?,
            classifier: crate::eval::classifier::Classifier::load(&a.classifier)?,
            hands,
        })
    }
}

/// FID and IV of one sampler setting, unguided and guided, on the test split: the evaluation
/// suite with the pipeline's guidance settings, all sequences in one batch.
fn quality(
    q: &QualityInputs,
    per_task: usize,
    p: &crate::ros::params::Params,
    sampler: &str,
    steps: u32,
) -> Result<[(f64, f64); 2]> {
    use crate::eval::guidance::MeshSource;
    use crate::eval::suite::{Method, SuiteConfig, Table};
    let mut settings = super::sample::settings(sampler, steps as usize, 0.0, 0)?;
    settings.target = if p.guidance_target == "mean" {
        GuidanceTarget::PosteriorMean
    } else {
        GuidanceTarget::PredictedX0
    };
    let methods = vec![
        Method::new("unguided", 0, MeshSource::None),
        Method::new("guided", 0, MeshSource::Retrieved),
    ];
    let tables = [Table {
        title: "quality".into(),
        methods,
    }];
    let cfg = SuiteConfig {
        split: crate::data::format::Split::Test,
        per_task,
        runs: 1,
        settings,
        sampler: sampler.into(),
        scale: p.guidance_scale,
        start: p.guidance_start,
        voxel: 0.005,
        batch: usize::MAX,
        example_tasks: Vec::new(),
        interp: Default::default(),
        bootstrap: 1,
        floor: None,
    };
    let rep = crate::eval::suite::run(
        &[&q.model],
        &q.ds,
        Some(&q.db),
        &q.classifier,
        &tables,
        &q.hands,
        &cfg,
    )?;
    let rows = &rep.tables[0].1;
    Ok([
        (rows[0].runs[0].fid, rows[0].runs[0].iv_cm3),
        (rows[1].runs[0].fid, rows[1].runs[0].iv_cm3),
    ])
}

/// One denoiser step's inputs as a request runs it (at t = 500 for `task`, blank crop; the
/// conditional and unconditional pair when the CFG scale is not 1, else the conditional row
/// alone) and a plain matmul with the step's multiply-accumulates, the matmul-bound
/// reference: what `sight bench` and `cargo bench` time.
pub struct StepCase {
    x: Tensor,
    t: Tensor,
    enc: crate::denoiser::Encoded,
    frame_mask: Tensor,
    /// Multiply-accumulates of the step (all its rows).
    pub macs: u64,
    /// Rows per step: 2 for a classifier-free-guidance pair, else 1.
    pub rows: usize,
    /// The matmul's shape `(rows, C)`: a `(rows, C)` by `(C, C)` product.
    pub matmul_shape: (usize, usize),
    matmul_a: Vec<f32>,
    matmul_b: Vec<f32>,
}

impl StepCase {
    /// The case for `m` at its configured number of frames and CFG scale `cfg_scale`.
    pub fn new(m: &SightModel, task: &str, cfg_scale: f64) -> Result<StepCase> {
        let (f, feats, s) = (m.cfg.frames, m.cfg.features(), m.cfg.crop.size as usize);
        let crop = Tensor::zeros((1, 3, s, s), DType::F32, &Device::Cpu)?;
        let enc = m
            .denoiser
            .encode_conditions(&m.conditions(&[task], &crop)?)?;
        // ReMoDiffuse's four-way mix runs two rows per sample at most steps (t > T / 10).
        let n = if crate::model::infer::uses_cfg_pair(cfg_scale) || m.condition_mix().is_some() {
            2
        } else {
            1
        };
        // The retrieved tokens count as condition tokens (approximate: their keys are 2C wide).
        let retrieved = enc.3.as_ref().map_or(Ok(0), |r| r.0.dim(1))?;
        let macs = n as u64 * m.denoiser.macs(feats, f, enc.0.dim(1)? + retrieved);
        let rep = |t: &Tensor| Tensor::cat(&vec![t; n], 0);
        let c = m.denoiser.config().latent;
        let rows = ((macs as f64 / (c * c) as f64).ceil() as usize).max(1);
        Ok(StepCase {
            x: Tensor::randn(0f32, 1.0, (n, f, feats), &Device::Cpu)?,
            t: Tensor::full(500f32, n, &Device::Cpu)?,
            enc: (
                rep(&enc.0)?,
                rep(&enc.1)?,
                rep(&enc.2)?,
                enc.3
                    .as_ref()
                    .map(|r| Ok::<_, candle_core::Error>((rep(&r.0)?, rep(&r.1)?, rep(&r.2)?)))
                    .transpose()?,
            ),
            frame_mask: Tensor::ones((n, f), DType::F32, &Device::Cpu)?,
            macs,
            rows: n,
            matmul_shape: (rows, c),
            matmul_a: Tensor::randn(0f32, 1.0, rows * c, &Device::Cpu)?.to_vec1()?,
            matmul_b: Tensor::randn(0f32, 1.0, c * c, &Device::Cpu)?.to_vec1()?,
        })
    }

    /// One denoiser step, as the sampler runs it.
    pub fn step(&self, m: &SightModel) -> Result<Tensor> {
        Ok(m.denoiser
            .forward_inference(&self.x, &self.t, &self.enc, &self.frame_mask)?)
    }

    /// The matmul of the same multiply-accumulates, with the gemm kernels candle multiplies
    /// with, on as many threads as the step has (candle's pool: `CANDLE_NUM_THREADS`). Why not
    /// `Tensor::matmul`: candle splits a matmul over rayon's pool (`RAYON_NUM_THREADS`, every
    /// core by default), so a one-thread step was held to a two-thread bound whenever the other
    /// core was free (one run: min 1.81, median 3.41 ms).
    pub fn matmul(&self) -> Result<Vec<f32>> {
        let (m, c) = self.matmul_shape;
        let threads = candle_core::utils::barrier_pool().n_workers() + 1;
        let par = if threads > 1 {
            gemm::Parallelism::Rayon(threads)
        } else {
            gemm::Parallelism::None
        };
        let mut out = vec![0f32; m * c];
        // SAFETY: row-major (m, c) x (c, c) -> (m, c), the strides of the vectors made in `new`.
        unsafe {
            gemm::gemm(
                m,
                c,
                c,
                out.as_mut_ptr(),
                1,
                c as isize,
                false,
                self.matmul_a.as_ptr(),
                1,
                c as isize,
                self.matmul_b.as_ptr(),
                1,
                c as isize,
                0.0,
                1.0,
                false,
                false,
                false,
                par,
            )
        };
        Ok(out)
    }
}

/// The guidance hook of a request, its calls (step, ms, returned a gradient) and the predictions
/// of the calls that returned one.
pub type GuidanceCase = (PenetrationGuidance, Vec<(usize, f64, bool)>, Vec<Tensor>);

/// Penetration guidance timed inside one guided DDIM-20 request for `task` on `image` (crop at
/// `centre`, mesh retrieved from `db`): the hook, each call's (step, ms, returned a gradient),
/// and the predictions of the calls that returned one.
pub fn timed_guidance(
    pipeline: &Pipeline,
    db: &crate::retrieval::Database,
    image: &image::RgbImage,
    centre: (f64, f64),
    task: &str,
) -> Result<GuidanceCase> {
    let m = &pipeline.model;
    let hit = db.query_image(m, image, centre, task)?;
    let hook = pipeline.guidance_for(&hit.entry.instance)?.ok_or_else(|| {
        anyhow!(
            "instance {} has no signed-distance grids",
            hit.entry.instance
        )
    })?;
    let timed = crate::guidance::Timed::new(&hook);
    let mut req = crate::model::infer::Request::new(m, image, Some(centre), task);
    req.settings = SampleSettings {
        kind: SamplerKind::Ddim {
            steps: 20,
            eta: 0.0,
        },
        seed: 0,
        target: GuidanceTarget::PredictedX0,
    };
    m.generate(&req, Some(&timed), &mut |_, _| {})?;
    let (calls, inputs) = (timed.calls.into_inner(), timed.inputs.into_inner());
    Ok((hook, calls, inputs))
}

/// Sets the pipeline's model to sample `frames` frames.
fn set_frames(p: &mut Pipeline, frames: Option<usize>) -> Result<()> {
    if let Some(f) = frames {
        let max = p.model.denoiser.config().max_frames;
        if f == 0 || f > max {
            bail!("--frames {f}: the model takes 1 to {max} frames");
        }
        p.model.cfg.frames = f;
    }
    Ok(())
}

/// `sight bench --request`: the configured request, one warm-up then `--requests` timed, with
/// the median of each phase of the answer ([`crate::ros::pipeline::Output::phases`]); the same
/// request without penetration guidance alternates with it, for the guided / unguided ratio of
/// the sampling loop.
fn request(a: &BenchArgs, params: &crate::ros::params::Params, input: &Input) -> Result<()> {
    use crate::ros::pipeline::SAMPLING_LOOP;
    let mut pipeline = Pipeline::load(params)?;
    set_frames(&mut pipeline, a.frames)?;
    let mut plain = Pipeline::load(&crate::ros::params::Params {
        guidance: false,
        ..params.clone()
    })?;
    set_frames(&mut plain, a.frames)?;
    let run = |p: &Pipeline| {
        p.answer(
            &Input {
                received: Instant::now(),
                ..input.clone()
            },
            0,
        )
    };
    let loop_ms = |o: &crate::ros::pipeline::Output| -> f64 {
        o.phases
            .iter()
            .filter(|p| p.0 == SAMPLING_LOOP)
            .map(|p| p.1)
            .sum()
    };
    let first = run(&pipeline)?;
    run(&plain)?;
    let pb = crate::util::progress(a.requests as u64, "requests");
    let mut totals = Vec::with_capacity(a.requests);
    let mut phases: Vec<(&'static str, Vec<f64>)> =
        first.phases.iter().map(|(n, _)| (*n, Vec::new())).collect();
    let (mut outside, mut ratio, mut plain_total) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..a.requests {
        let t = Instant::now();
        let out = run(&pipeline)?;
        let total = t.elapsed().as_secs_f64() * 1e3;
        totals.push(total);
        for ((_, v), (_, ms)) in phases.iter_mut().zip(&out.phases) {
            v.push(*ms);
        }
        let lp = loop_ms(&out);
        outside.push(total - lp);
        let t = Instant::now();
        let un = run(&plain)?;
        plain_total.push(t.elapsed().as_secs_f64() * 1e3);
        ratio.push(lp / loop_ms(&un));
        pb.inc(1);
    }
    pb.finish_and_clear();
    let p50 = percentile(&mut totals, 0.5);
    let info = &first.trajectories.info;
    println!(
        "Machine: {} cores, {} thread(s) in candle's pool (CANDLE_NUM_THREADS); {} requests after one warm-up; {} {} steps, guidance {}; sampled F = {}, answered {} frames at {:.1} fps; task '{}'\n",
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        candle_core::utils::barrier_pool().n_workers() + 1,
        a.requests,
        info.sampler,
        info.steps,
        info.guidance,
        pipeline.model.cfg.frames,
        first.trajectories.frames,
        1.0 / (first.trajectories.frame_period.sec as f64
            + first.trajectories.frame_period.nanosec as f64 * 1e-9),
        input.task
    );
    println!("| request | p50 (ms) | p95 (ms) | share of p50 |\n|---|---|---|---|");
    println!(
        "| total | {p50:.1} | {:.1} | 100% |",
        percentile(&mut totals, 0.95)
    );
    let o50 = percentile(&mut outside, 0.5);
    println!(
        "| outside the sampling loop | {o50:.1} | {:.1} | {:.1}% |",
        percentile(&mut outside, 0.95),
        100.0 * o50 / p50
    );
    for (name, v) in &mut phases {
        let m = percentile(v, 0.5);
        println!(
            "| {name} | {m:.2} | {:.2} | {:.1}% |",
            percentile(v, 0.95),
            100.0 * m / p50
        );
    }
    let guided = params.steps as f64 - (params.guidance_start * params.steps as f64).ceil();
    println!(
        "\nThe same request unguided, alternating with it: p50 {:.1} ms. Sampling loop guided / unguided (median of per-pair ratios; {guided} of {} steps guided): {:.2}x",
        percentile(&mut plain_total, 0.5),
        params.steps,
        percentile(&mut ratio, 0.5)
    );
    Ok(())
}

/// Runs `sight bench`.
pub fn run(a: &BenchArgs) -> Result<()> {
    if a.requests == 0 {
        bail!("--requests must be at least 1");
    }
    let r = a.params.resolve()?;
    if a.peer.is_some() {
        if a.peer_rounds == 0 {
            bail!("--peer-rounds must be at least 1");
        }
        return super::bench_peer::run(&r.params, a.peer_rounds, &a.peer_script);
    }
    let input = crate::bag::replay::first_request(&a.bag)?;
    if a.request {
        return request(a, &r.params, &input);
    }
    let (image, task) = (input.image.clone(), input.task.clone());
    let mut rows = Vec::new();
    let settings: Vec<(&str, &str, u32)> = [
        ("DDPM-1000", "ddpm", 1000),
        ("DDIM-50", "ddim", 50),
        ("DDIM-20", "ddim", 20),
        ("DDIM-10", "ddim", 10),
    ]
    .into_iter()
    .filter(|s| !(a.no_ddpm && s.1 == "ddpm"))
    .collect();
    let mut frames = 0;
    let pb = crate::util::progress((settings.len() * 2) as u64, "bench");
    for (label, sampler, steps) in &settings {
        for guidance in [false, true] {
            let mut p = r.params.clone();
            p.sampler = sampler.to_string();
            p.steps = *steps;
            p.guidance = guidance;
            let mut pipeline = Pipeline::load(&p)?;
            set_frames(&mut pipeline, a.frames)?;
            frames = pipeline.model.cfg.frames;
            crate::util::say(
                &pb,
                &format!(
                    "bench: {label}, guidance {}",
                    if guidance { "on" } else { "off" }
                ),
            );
            let mut t = time_ms(a.requests, || {
                pipeline
                    .answer(
                        &Input {
                            received: Instant::now(),
                            ..input.clone()
                        },
                        0,
                    )
                    .map(|_| ())
            })?;
            rows.push(format!(
                "| {label} | {} | {:.0} | {:.0} |",
                if guidance { "retrieved mesh" } else { "none" },
                percentile(&mut t, 0.5),
                percentile(&mut t, 0.95)
            ));
            pb.inc(1);
        }
    }
    pb.finish_and_clear();
    let mut pipeline = Pipeline::load(&r.params)?;
    set_frames(&mut pipeline, a.frames)?;
    let cfg = pipeline.cfg_scale(); // as the requests above ran
    let m = &pipeline.model;
    let crop = Tensor::zeros(
        (1, 3, m.cfg.crop.size as usize, m.cfg.crop.size as usize),
        DType::F32,
        &Device::Cpu,
    )?;
    let case = StepCase::new(m, &task, cfg)?;
    let mut step = time_ms(50, || case.step(m).map(|_| ()))?;
    let step_ms = percentile(&mut step, 0.5);
    let mut mm = time_ms(50, || case.matmul().map(|_| ()))?;
    let mm_ms = percentile(&mut mm, 0.5);
    let (macs, (rows_m, c)) = (case.macs, case.matmul_shape);
    let gflops = |ms: f64| 2.0 * macs as f64 / (ms * 1e-3) / 1e9;
    let mut text = time_ms(50, || Ok(m.text.encode(&[task.as_str()]).map(|_| ())?))?;
    let mut imgenc = time_ms(50, || Ok(m.image.encode(&crop).map(|_| ())?))?;
    let db = crate::retrieval::Database::open(std::path::Path::new(&r.params.database))?;
    let centre = crate::vision::image_centre(&image);
    let mut query = time_ms(50, || db.query_image(m, &image, centre, &task).map(|_| ()))?;
    let (hook, calls, _) = timed_guidance(&pipeline, &db, &image, centre, &task)?;
    // Steps before the guidance start return at once; the rest pose the hand and look for contact.
    let mut ran: Vec<f64> = calls
        .iter()
        .filter(|c| hook.active(c.0, calls.len()))
        .map(|c| c.1)
        .collect();
    let guided = calls.iter().filter(|c| c.2).count();
    // Read before --quality, whose batched evaluation would set the high-water mark instead.
    let peak = peak_mb();
    if let Some(data) = &a.quality {
        let q = QualityInputs::load(a, &r.params, data)?;
        let pb = crate::util::progress(settings.len() as u64, "quality");
        for (i, (label, sampler, steps)) in settings.iter().enumerate() {
            crate::util::say(
                &pb,
                &format!("bench: {label}, quality on {}", data.display()),
            );
            for (row, (fid, iv)) in rows[2 * i..2 * i + 2]
                .iter_mut()
                .zip(quality(&q, a.per_task, &r.params, sampler, *steps)?)
            {
                row.push_str(&format!(" {fid:.2} | {iv:.2} |"));
            }
            pb.inc(1);
        }
        pb.finish_and_clear();
    }
    let rows_per_step = if case.rows == 2 {
        format!("CFG {cfg}: the pair batched")
    } else {
        format!("CFG {cfg}: conditional row only")
    };
    println!(
        "Machine: {} cores; F = {frames} frames, K = 1 sample, {rows_per_step}; task '{}'\n",
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        task
    );
    if a.quality.is_some() {
        println!(
            "| sampler | guidance | p50 (ms) | p95 (ms) | FID | IV (cm^3) |\n|---|---|---|---|---|---|"
        );
    } else {
        println!("| sampler | guidance | p50 (ms) | p95 (ms) |\n|---|---|---|---|");
    }
    rows.iter().for_each(|r| println!("{r}"));
    println!("\n| part | median |\n|---|---|");
    println!(
        "| denoiser step ({} row{}) | {step_ms:.2} ms, {:.1} GFLOP/s for {:.1} MFLOP |",
        case.rows,
        if case.rows == 1 { "" } else { "s" },
        gflops(step_ms),
        2.0 * macs as f64 / 1e6
    );
    println!(
        "| plain matmul, same FLOPs ({rows_m}x{c} by {c}x{c}) | {mm_ms:.2} ms, {:.1} GFLOP/s (step / matmul = {:.1}x) |",
        gflops(mm_ms),
        step_ms / mm_ms
    );
    if !ran.is_empty() {
        println!(
            "| penetration guidance per step (DDIM-20, {} of {} steps ran, {guided} returned a gradient) | {:.2} ms |",
            ran.len(),
            calls.len(),
            percentile(&mut ran, 0.5)
        );
    }
    println!("| text encoder | {:.3} ms |", percentile(&mut text, 0.5));
    println!("| image encoder | {:.3} ms |", percentile(&mut imgenc, 0.5));
    println!(
        "| retrieval query incl. encoding ({} entries) | {:.2} ms |",
        db.index.entries.len(),
        percentile(&mut query, 0.5)
    );
    if let Some(mb) = peak {
        println!("| peak resident memory (pipeline only, before --quality) | {mb:.0} MB |");
    }
    Ok(())
}
