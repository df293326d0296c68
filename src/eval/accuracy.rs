//! Accuracy against the recorded future: how far a forecast's wrists and object parts are from
//! where they went, beside forecasts that ignore the image.
//!
//! Every position is in the answer's frame: the camera's axes, origin at the right wrist's
//! first-frame position. The truth is moved there by its own first frame, and a sample by its
//! own, as the node publishes it: the object's first-frame error is then where the sample puts
//! the object relative to the observed wrist.
//! Per tracked body (each wrist, the object's base, its moving part), as HumanMAC and BeLFusion
//! report human motion: the error of the first frame (the present, which the image shows); ADE,
//! the mean distance over frames `0..=h`, and FDE, the distance at frame `h`, at horizons of
//! 0.5, 1, 2 and 4 s and over the whole answer (means over the K samples: what one sample is
//! worth); minADE_K and minFDE_K over the whole answer; and ADE / FDE of the samples' mean taken
//! as one point forecast. Intervals are bootstrap 95% percentile intervals over test sequences.

use crate::data::format::{Dataset, SequenceInfo, Split};
use crate::diffusion::sampler::{Guidance, SampleSettings};
use crate::eval::guidance::{GuidanceBuilder, MeshSource};
use crate::hand::pair::HandPair;
use crate::model::SightModel;
use crate::motion::resample::{Interp, resample};
use crate::motion::{Motion, Side};
use crate::retrieval::Database;
use crate::train::data::crop_centre;
use anyhow::{Result, anyhow, bail};
use candle_core::{DType, Device, Tensor};
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use serde::Serialize;
use std::collections::BTreeMap;

/// The horizons ADE and FDE are reported at, seconds (then the whole answer).
pub const HORIZONS_S: [f64; 4] = [0.5, 1.0, 2.0, 4.0];

/// A tracked body of a forecast.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
pub enum Body {
    /// The right wrist (MANO joint 0).
    RightWrist,
    /// The left wrist.
    LeftWrist,
    /// The object's base part (its origin).
    Object,
    /// The articulated object's moving part (its origin).
    MovingPart,
}

impl Body {
    /// Every body, in report order.
    pub const ALL: [Body; 4] = [
        Body::RightWrist,
        Body::LeftWrist,
        Body::Object,
        Body::MovingPart,
    ];

    /// The label in tables.
    pub fn label(self) -> &'static str {
        match self {
            Body::RightWrist => "right wrist",
            Body::LeftWrist => "left wrist",
            Body::Object => "object",
            Body::MovingPart => "moving part",
        }
    }
}

/// One path per frame, metres, in the answer's frame.
pub type Path = Vec<Vector3<f64>>;

/// The path of `body` in motion `m`'s own frame (None when the motion lacks it).
pub fn path(m: &Motion, body: Body) -> Option<Path> {
    match body {
        Body::RightWrist => m.hand(Side::Right).map(|h| h.wrist.clone()),
        Body::LeftWrist => m.hand(Side::Left).map(|h| h.wrist.clone()),
        Body::Object | Body::MovingPart => {
            let p = usize::from(body == Body::MovingPart);
            m.object
                .as_ref()
                .and_then(|o| o.parts.get(p))
                .map(|part| part.iter().map(|q| q.translation.vector).collect())
        }
    }
}

/// Every body's path of `m`.
pub fn paths(m: &Motion) -> BTreeMap<Body, Path> {
    Body::ALL
        .iter()
        .filter_map(|&b| path(m, b).map(|p| (b, p)))
        .collect()
}

pub use crate::motion::normalize::answer_frame;

/// A forecast of one sequence: per body, K paths (one per sample).
pub type Forecast = BTreeMap<Body, Vec<Path>>;

/// The forecast made of samples (motions in the answer's frame, resampled to the truth's frames).
pub fn forecast_of(samples: &[Motion]) -> Forecast {
    let mut f = Forecast::new();
    for s in samples {
        for (b, p) in paths(s) {
            f.entry(b).or_default().push(p);
        }
    }
    f
}

/// One sequence's errors for one body, metres.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct BodyErrors {
    /// First-frame distance, mean over samples.
    pub first: f64,
    /// ADE at each of [`HORIZONS_S`] and over the whole answer, mean over samples.
    pub ade: Vec<f64>,
    /// FDE at each of [`HORIZONS_S`] and at the answer's last frame, mean over samples.
    pub fde: Vec<f64>,
    /// The best sample's ADE over the whole answer.
    pub min_ade: f64,
    /// The best sample's FDE at the last frame.
    pub min_fde: f64,
    /// The samples' mean as one forecast: its first-frame distance.
    pub mean_first: f64,
    /// The samples' mean as one forecast: ADE over the whole answer.
    pub mean_ade: f64,
    /// The samples' mean as one forecast: FDE at the last frame.
    pub mean_fde: f64,
}

/// The frame index of each horizon (then the last frame) for `frames` frames at `fps`.
pub fn horizon_frames(frames: usize, fps: f64) -> Vec<usize> {
    let last = frames.saturating_sub(1);
    HORIZONS_S
        .iter()
        .map(|h| ((h * fps).round() as usize).min(last))
        .chain(std::iter::once(last))
        .collect()
}

/// The frame-by-frame mean of `paths` over the frames every one of them has (empty without paths).
pub fn mean_path(paths: &[Path]) -> Path {
    let n = paths.iter().map(Vec::len).min().unwrap_or(0);
    let k = paths.len().max(1) as f64;
    (0..n)
        .map(|i| paths.iter().map(|p| p[i]).sum::<Vector3<f64>>() / k)
        .collect()
}

/// A forecast of one path per body: `means` turned by `r` about the answer's origin.
fn turned(means: &BTreeMap<Body, Path>, r: &nalgebra::Rotation3<f64>) -> Forecast {
    means
        .iter()
        .map(|(b, p)| (*b, vec![p.iter().map(|v| r * v).collect()]))
        .collect()
}

fn dist(a: &[Vector3<f64>], b: &[Vector3<f64>]) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| (x - y).norm()).collect()
}

fn ade_at(d: &[f64], h: usize) -> f64 {
    d[..=h].iter().sum::<f64>() / (h + 1) as f64
}

/// The errors of K sample paths against the recorded path (both in the answer's frame; the
/// samples are compared over the frames both have). None without samples or frames.
pub fn body_errors(samples: &[Path], truth: &[Vector3<f64>], fps: f64) -> Option<BodyErrors> {
    let n = samples.iter().map(Vec::len).min()?.min(truth.len());
    if n == 0 {
        return None;
    }
    let hs = horizon_frames(n, fps);
    let last = n - 1;
    let k = samples.len() as f64;
    let d: Vec<Vec<f64>> = samples.iter().map(|s| dist(&s[..n], &truth[..n])).collect();
    let mean_over = |f: &dyn Fn(&[f64]) -> f64| d.iter().map(|x| f(x)).sum::<f64>() / k;
    let min_over = |f: &dyn Fn(&[f64]) -> f64| d.iter().map(|x| f(x)).fold(f64::INFINITY, f64::min);
    let dm = dist(&mean_path(samples), &truth[..n]);
    Some(BodyErrors {
        first: mean_over(&|x| x[0]),
        ade: hs.iter().map(|&h| mean_over(&|x| ade_at(x, h))).collect(),
        fde: hs.iter().map(|&h| mean_over(&|x| x[h])).collect(),
        min_ade: min_over(&|x| ade_at(x, last)),
        min_fde: min_over(&|x| x[last]),
        mean_first: dm[0],
        mean_ade: ade_at(&dm, last),
        mean_fde: dm[last],
    })
}

/// Every body's errors of `forecast` against `truth` (a motion in the answer's frame): the bodies
/// the truth has and the forecast predicts.
pub fn errors(forecast: &Forecast, truth: &Motion) -> BTreeMap<Body, BodyErrors> {
    paths(truth)
        .into_iter()
        .filter_map(|(b, t)| {
            let e = body_errors(forecast.get(&b)?, &t, truth.fps)?;
            Some((b, e))
        })
        .collect()
}

/// A mean and its bootstrap 95% interval, millimetres.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Stat {
    /// Mean over sequences.
    pub mean: f64,
    /// 2.5th percentile of the bootstrap means.
    pub lo: f64,
    /// 97.5th percentile of the bootstrap means.
    pub hi: f64,
}

/// One body's errors over the test sequences, millimetres.
#[derive(Clone, Debug, Default, Serialize)]
pub struct BodySummary {
    /// Sequences that have the body.
    pub sequences: usize,
    /// First-frame error.
    pub first: Stat,
    /// ADE per horizon, then the whole answer.
    pub ade: Vec<Stat>,
    /// FDE per horizon, then the last frame.
    pub fde: Vec<Stat>,
    /// minADE_K, whole answer.
    pub min_ade: Stat,
    /// minFDE_K, last frame.
    pub min_fde: Stat,
    /// First-frame error of the samples' mean.
    pub mean_first: Stat,
    /// ADE of the samples' mean, whole answer.
    pub mean_ade: Stat,
    /// FDE of the samples' mean, last frame.
    pub mean_fde: Stat,
}

/// One forecaster's row: its label, the samples it drew per sequence and each body's summary.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Row {
    /// Row label.
    pub label: String,
    /// Samples per sequence (K).
    pub samples: usize,
    /// Per body.
    pub bodies: BTreeMap<Body, BodySummary>,
}

/// Summarises per-sequence errors into a row, with `reps` bootstrap replicates drawn from `seed`
/// (the same sequence draws for every figure of a body).
pub fn summarise(
    label: &str,
    samples: usize,
    per_seq: &[BTreeMap<Body, BodyErrors>],
    reps: usize,
    seed: u64,
) -> Row {
    let mut bodies = BTreeMap::new();
    for b in Body::ALL {
        let es: Vec<&BodyErrors> = per_seq.iter().filter_map(|m| m.get(&b)).collect();
        if es.is_empty() {
            continue;
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ b as u64);
        let draws: Vec<Vec<usize>> = (0..reps)
            .map(|_| {
                (0..es.len())
                    .map(|_| rng.random_range(0..es.len()))
                    .collect()
            })
            .collect();
        let stat = |f: &dyn Fn(&BodyErrors) -> f64| -> Stat {
            let v: Vec<f64> = es.iter().map(|e| f(e) * 1000.0).collect();
            let mean = v.iter().sum::<f64>() / v.len() as f64;
            let mut boot: Vec<f64> = draws
                .iter()
                .map(|d| d.iter().map(|&i| v[i]).sum::<f64>() / d.len() as f64)
                .collect();
            boot.sort_by(f64::total_cmp);
            let at = |q: f64| {
                boot.get(((q * boot.len().saturating_sub(1) as f64).round()) as usize)
                    .copied()
                    .unwrap_or(mean)
            };
            Stat {
                mean,
                lo: at(0.025),
                hi: at(0.975),
            }
        };
        let horizons = es[0].ade.len();
        bodies.insert(
            b,
            BodySummary {
                sequences: es.len(),
                first: stat(&|e| e.first),
                ade: (0..horizons).map(|h| stat(&|e| e.ade[h])).collect(),
                fde: (0..horizons).map(|h| stat(&|e| e.fde[h])).collect(),
                min_ade: stat(&|e| e.min_ade),
                min_fde: stat(&|e| e.min_fde),
                mean_first: stat(&|e| e.mean_first),
                mean_ade: stat(&|e| e.mean_ade),
                mean_fde: stat(&|e| e.mean_fde),
            },
        );
    }
    Row {
        label: label.to_string(),
        samples,
        bodies,
    }
}

/// Per task of `train`, the mean path of each body over the task's recorded motions (in the
/// answer's frame, frame by frame over the frames every motion has): the forecast that knows the
/// task and nothing of the image.
pub fn task_means<'a>(
    train: impl IntoIterator<Item = (&'a str, &'a Motion)>,
) -> BTreeMap<String, BTreeMap<Body, Path>> {
    let mut acc: BTreeMap<String, BTreeMap<Body, Vec<Path>>> = BTreeMap::new();
    for (task, m) in train {
        for (b, p) in paths(&answer_frame(m)) {
            acc.entry(task.to_string())
                .or_default()
                .entry(b)
                .or_default()
                .push(p);
        }
    }
    acc.into_iter()
        .map(|(task, bodies)| {
            let means = bodies
                .into_iter()
                .map(|(b, ps)| (b, mean_path(&ps)))
                .collect();
            (task, means)
        })
        .collect()
}

fn cell(s: &Stat) -> String {
    format!("{:.0} [{:.0}, {:.0}]", s.mean, s.lo, s.hi)
}

/// The accuracy tables in Markdown: one per body, rows in `rows` order, millimetres.
pub fn markdown(rows: &[Row]) -> String {
    let mut out = String::new();
    for b in Body::ALL {
        if !rows.iter().any(|r| r.bodies.contains_key(&b)) {
            continue;
        }
        let n = rows
            .iter()
            .find_map(|r| r.bodies.get(&b))
            .map_or(0, |s| s.sequences);
        out.push_str(&format!(
            "\n**{}** ({n} sequences; mm, mean [95% bootstrap interval over sequences])\n\n",
            b.label()
        ));
        let hs: Vec<String> = HORIZONS_S.iter().map(|h| format!("{h} s")).collect();
        out.push_str(&format!(
            "| forecast | K | frame 0 | ADE {} | ADE all | FDE all | minADE_K | minFDE_K | mean of K: frame 0 | ADE | FDE |\n",
            hs.join(" | ADE ")
        ));
        out.push_str(&format!(
            "|---|---|---|{}---|---|---|---|---|---|---|\n",
            "---|".repeat(hs.len())
        ));
        for r in rows {
            let Some(s) = r.bodies.get(&b) else { continue };
            let ade: Vec<String> = s.ade.iter().map(cell).collect();
            out.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                r.label,
                r.samples,
                cell(&s.first),
                ade.join(" | "),
                cell(s.fde.last().unwrap_or(&Stat::default())),
                cell(&s.min_ade),
                cell(&s.min_fde),
                cell(&s.mean_first),
                cell(&s.mean_ade),
                cell(&s.mean_fde),
            ));
        }
    }
    out
}

/// Settings of an accuracy run.
#[derive(Clone, Debug)]
pub struct AccuracyConfig {
    /// The split evaluated.
    pub split: Split,
    /// Sequences per task (0: all).
    pub per_task: usize,
    /// Samples per sequence (K).
    pub samples: usize,
    /// Sampler and base seed.
    pub settings: SampleSettings,
    /// Penetration guidance with the retrieved mesh (as the node publishes), when a database is given.
    pub guided: bool,
    /// Guidance scale.
    pub scale: f64,
    /// Fraction of steps before guidance starts.
    pub start: f64,
    /// Test sequences sampled together in one batch.
    pub batch: usize,
    /// How samples are resampled to the recorded frames.
    pub interp: Interp,
    /// Bootstrap replicates.
    pub bootstrap: usize,
    /// For a synthetic dataset: its settings and how many other futures of each test sequence's
    /// present to average into the floor row (None: no floor row).
    pub floor: Option<(crate::data::synth::SynthConfig, usize)>,
    /// Start samples at the first frame a present-state head reads off the image (when the
    /// model has one; [`crate::model::infer::Request::present`]).
    pub inpaint: bool,
}

/// The label of the floor row.
pub const FLOOR: &str = "floor: mean of other futures of the same present";

/// The mean path of each body over several motions (in the answer's frame), as one forecast.
fn mean_forecast(motions: &[Motion]) -> Forecast {
    forecast_of(motions)
        .into_iter()
        .map(|(b, ps)| (b, vec![mean_path(&ps)]))
        .collect()
}

/// The floor row's per-sequence errors: each test sequence of a synthetic dataset against the
/// mean of `n` other futures of its present ([`crate::data::synth::alternate_futures`]).
fn floor_errors(
    synth: &crate::data::synth::SynthConfig,
    n: usize,
    seqs: &[&SequenceInfo],
    truths: &[Motion],
) -> Result<Vec<BTreeMap<Body, BodyErrors>>> {
    use crate::data::synth::{
        Hands, alternate_futures, build_objects, instance_split, objects::CATEGORIES,
    };
    let hands = Hands::load(&synth.mano)?;
    let objects = build_objects(synth);
    let splits: Vec<Vec<Split>> = (0..CATEGORIES.len())
        .map(|ci| instance_split(synth.seed, ci, synth.instances))
        .collect();
    let pb = crate::util::progress(seqs.len() as u64, "floor");
    let mut out = Vec::with_capacity(seqs.len());
    for (s, truth) in seqs.iter().zip(truths) {
        let index: usize =
            s.id.strip_prefix("syn_")
                .and_then(|i| i.parse().ok())
                .ok_or_else(|| anyhow!("sequence {}: not a synthetic sequence id", s.id))?;
        let futures: Vec<Motion> = alternate_futures(synth, index, &objects, &splits, &hands, n)?
            .iter()
            .map(answer_frame)
            .collect();
        out.push(errors(&mean_forecast(&futures), truth));
        pb.inc(1);
    }
    pb.finish_and_clear();
    Ok(out)
}

/// The label of the per-task mean path baseline.
pub const TASK_MEAN: &str = "task's mean path (no image)";
/// The label of the nearest-neighbour baseline.
pub const NEAREST: &str = "nearest training crop, same task";

/// Training sequences' crop features `(N, D)` through `model`'s image encoder, mean-centred and
/// unit-normalised (as retrieval compares crops).
fn crop_keys(model: &SightModel, ds: &Dataset, seqs: &[&SequenceInfo]) -> Result<Tensor> {
    let mut rows = Vec::new();
    for chunk in seqs.chunks(64) {
        let mut crops = Vec::with_capacity(chunk.len());
        for s in chunk {
            let img = ds.load_image(s)?;
            let (u, v) = crop_centre(s);
            let c = crate::vision::crop(&img, u, v, &model.cfg.crop)
                .map_err(|e| anyhow!("sequence {}: crop: {e}", s.id))?;
            crops.push(crate::vision::to_tensor(&c, &Device::Cpu)?);
        }
        rows.push(crate::retrieval::image_features(
            model,
            &Tensor::stack(&crops, 0)?,
        )?);
    }
    Ok(Tensor::cat(&rows, 0)?.to_dtype(DType::F32)?)
}

/// Per task, the mean path of each body in the object base's first-frame axes (origin at the
/// reference wrist's first-frame position) over the training motions that have an object.
fn object_axes_means(
    train: &[&SequenceInfo],
    train_motions: &[Motion],
) -> BTreeMap<String, BTreeMap<Body, Path>> {
    let axes = crate::motion::normalize::Axes::Object;
    let canon: Vec<Motion> = train_motions
        .iter()
        .map(|m| {
            let mut a = answer_frame(m);
            a.rotate(&axes.to_camera(m).inverse());
            a
        })
        .collect();
    task_means(
        train
            .iter()
            .zip(&canon)
            .filter(|(_, m)| m.object.is_some())
            .map(|(s, m)| (s.task.as_str(), m)),
    )
}

/// What the baseline rows are computed from.
pub struct Baselines<'a> {
    /// The training split's sequences.
    pub train: &'a [&'a SequenceInfo],
    /// Their recorded motions (camera frame), in the same order.
    pub train_motions: &'a [Motion],
    /// How a neighbour's motion is resampled to the recorded frames.
    pub interp: Interp,
    /// Bootstrap replicates.
    pub bootstrap: usize,
    /// The floor row's synthetic settings and number of futures (None: no floor row).
    pub floor: Option<&'a (crate::data::synth::SynthConfig, usize)>,
}

/// The forecasts that ignore or merely look up the image, as rows over test sequences `seqs`
/// (recorded motions `truths` in the answer's frame): the task's mean path, the nearest training
/// crop of the same task by `model`'s crop features, and, for a synthetic dataset, the floor.
pub fn baselines(
    model: &SightModel,
    ds: &Dataset,
    seqs: &[&SequenceInfo],
    truths: &[Motion],
    b: &Baselines,
) -> Result<Vec<Row>> {
    let (train, train_motions) = (b.train, b.train_motions);
    let mut rows = Vec::new();
    // The task's mean path: one forecast per task, whatever the image.
    let means = task_means(
        train
            .iter()
            .zip(train_motions)
            .map(|(s, m)| (s.task.as_str(), m)),
    );
    let per_seq: Vec<_> = seqs
        .iter()
        .zip(truths)
        .map(|(s, t)| {
            let f = means
                .get(&s.task)
                .map(|b| turned(b, &nalgebra::Rotation3::identity()))
                .unwrap_or_default();
            errors(&f, t)
        })
        .collect();
    rows.push(summarise(TASK_MEAN, 1, &per_seq, b.bootstrap, 11));
    // Diagnostic: the task's mean path in the object's first-frame axes, turned into camera
    // axes by the recorded first frame (what a forecast that read the object's present pose
    // off the image exactly, and knew the task's average motion, would say).
    let means_obj = object_axes_means(train, train_motions);
    let per_seq: Vec<_> = seqs
        .iter()
        .zip(truths)
        .map(|(s, t)| {
            let r = t
                .object
                .is_some()
                .then(|| crate::motion::normalize::Axes::Object.to_camera(t));
            let f = match (means_obj.get(&s.task), r) {
                (Some(b), Some(r)) => turned(b, &r),
                _ => Forecast::new(),
            };
            errors(&f, t)
        })
        .collect();
    rows.push(summarise(
        "diagnostic: task's mean path in the object's axes, true first frame",
        1,
        &per_seq,
        b.bootstrap,
        11,
    ));
    // The nearest training crop of the same task, by the first model's crop features.
    let pb = crate::util::progress(2, "nearest-neighbour keys");
    let keys = crop_keys(model, ds, train)?;
    pb.inc(1);
    let queries = crop_keys(model, ds, seqs)?;
    pb.finish_and_clear();
    let mean = keys.mean_keepdim(0)?;
    let keys = crate::retrieval::unit_rows(&keys.broadcast_sub(&mean)?)?;
    let queries = crate::retrieval::unit_rows(&queries.broadcast_sub(&mean)?)?;
    let sim: Vec<Vec<f32>> = queries.matmul(&keys.t()?)?.to_vec2()?;
    let per_seq: Vec<_> = seqs
        .iter()
        .zip(truths)
        .zip(&sim)
        .map(|((s, t), row)| {
            let best = (0..train.len())
                .filter(|&i| train[i].task == s.task)
                .max_by(|&a, &b| row[a].total_cmp(&row[b]));
            let f = best
                .map(|i| {
                    let m = resample(
                        &answer_frame(&train_motions[i]),
                        t.frames(),
                        t.fps,
                        b.interp,
                    );
                    forecast_of(std::slice::from_ref(&m))
                })
                .unwrap_or_default();
            errors(&f, t)
        })
        .collect();
    rows.push(summarise(NEAREST, 1, &per_seq, b.bootstrap, 11));
    if let Some((synth, n)) = b.floor {
        let per_seq = floor_errors(synth, *n, seqs, truths)?;
        rows.push(summarise(FLOOR, 1, &per_seq, b.bootstrap, 11));
    }
    Ok(rows)
}

/// Accuracy rows for each model (`(label, model)`, K samples per sequence, guided with the
/// retrieved mesh when `db` is given and `cfg.guided`), then the task's mean path and the nearest
/// training crop of the same task (through the first model's image encoder), over `cfg.split`
/// of `ds`; the mean paths and neighbours come from the training split.
pub fn run(
    models: &[(String, &SightModel)],
    ds: &Dataset,
    db: Option<&Database>,
    hands: &HandPair,
    cfg: &AccuracyConfig,
) -> Result<Vec<Row>> {
    let Some((_, first)) = models.first() else {
        bail!("no model to evaluate");
    };
    let chosen = super::pick_per_task(ds, cfg.split, cfg.per_task);
    let seqs: Vec<&SequenceInfo> = chosen.values().flatten().copied().collect();
    if seqs.is_empty() {
        bail!("{}: no sequences in the split", ds.root.display());
    }
    let train: Vec<&SequenceInfo> = ds.sequences(Some(Split::Train)).collect();
    if train.is_empty() {
        bail!(
            "{}: no training sequences for the baselines",
            ds.root.display()
        );
    }
    let pb = crate::util::progress((seqs.len() + train.len()) as u64, "load");
    let mut truths = Vec::with_capacity(seqs.len());
    let mut images = Vec::with_capacity(seqs.len());
    for s in &seqs {
        truths.push(answer_frame(&ds.load_motion(s)?));
        images.push(ds.load_image(s)?);
        pb.inc(1);
    }
    let mut train_motions = Vec::with_capacity(train.len());
    for s in &train {
        train_motions.push(ds.load_motion(s)?);
        pb.inc(1);
    }
    pb.finish_and_clear();
    let mut rows = Vec::new();
    let means_obj = object_axes_means(&train, &train_motions);
    let samples = cfg.samples.max(1);
    let pb = crate::util::progress((models.len() * seqs.len() * samples) as u64, "accuracy");
    for (label, model) in models {
        let mut builder = match (db, cfg.guided) {
            (Some(d), true) => Some(GuidanceBuilder::new(
                model, d, hands, cfg.scale, cfg.start, false,
            )?),
            _ => None,
        };
        let mut per_seq = Vec::with_capacity(seqs.len());
        for (ci, chunk) in seqs.chunks(cfg.batch.max(1)).enumerate() {
            let at = ci * cfg.batch.max(1);
            let mut hooks = Vec::with_capacity(chunk.len());
            let mut reqs = Vec::with_capacity(chunk.len());
            for (k, s) in chunk.iter().enumerate() {
                let image = &images[at + k];
                hooks.push(match (&mut builder, db) {
                    (Some(b), Some(d)) => {
                        let hit = d.query_image(model, image, crop_centre(s), &s.task)?;
                        let mesh = ds.load_mesh(&s.mesh)?;
                        b.build(MeshSource::Retrieved, s, &mesh, &hit.entry.instance)?
                    }
                    _ => None,
                });
                let mut req = super::sequence_request(model, s, image);
                req.samples = samples;
                req.present = cfg.inpaint;
                req.settings = SampleSettings {
                    seed: cfg.settings.seed + ci as u64,
                    ..cfg.settings.clone()
                };
                reqs.push(req);
            }
            let hook_refs: Vec<Option<&dyn Guidance>> = hooks
                .iter()
                .map(|g| g.as_ref().map(|g| g as &dyn Guidance))
                .collect();
            let out = model.generate_batch(&reqs, &hook_refs, &mut |i, n| {
                pb.set_message(format!("{label}: step {}/{n}", i + 1))
            })?;
            for (k, motions) in out.into_iter().enumerate() {
                let truth = &truths[at + k];
                let resampled: Vec<Motion> = motions
                    .iter()
                    .map(|m| answer_frame(&resample(m, truth.frames(), truth.fps, cfg.interp)))
                    .collect();
                per_seq.push(errors(&forecast_of(&resampled), truth));
                pb.inc(samples as u64);
            }
        }
        rows.push(summarise(label, samples, &per_seq, cfg.bootstrap, 11));
        if let Some(h) = model
            .present
            .as_ref()
            .filter(|_| model.cfg.axes == crate::motion::normalize::Axes::Object)
        {
            // Diagnostic: the task's mean path in object axes turned by this head's rotation
            // (against the same turned by the recorded one, among the baselines) says how much
            // of the error is the head's reading of the view.
            let mut per = Vec::with_capacity(seqs.len());
            for ((s, image), t) in seqs.iter().zip(&images).zip(&truths) {
                let (u, v) = crop_centre(s);
                let c = crate::vision::crop(image, u, v, &model.cfg.crop)
                    .map_err(|e| anyhow!("sequence {}: crop: {e}", s.id))?;
                let crop = crate::vision::to_tensor(&c, &Device::Cpu)?.unsqueeze(0)?;
                let cond = model.conditions(&[s.task.as_str()], &crop)?;
                let r = h
                    .to_camera(&h.forward(&cond)?)?
                    .and_then(|r| r.into_iter().next());
                let f = match (means_obj.get(&s.task), r) {
                    (Some(b), Some(r)) => turned(b, &r),
                    _ => Forecast::new(),
                };
                per.push(errors(&f, t));
            }
            rows.push(summarise(
                &format!("diagnostic: task's mean path in the object's axes, {label}'s head"),
                1,
                &per,
                cfg.bootstrap,
                11,
            ));
        }
    }
    pb.finish_and_clear();
    rows.extend(baselines(
        first,
        ds,
        &seqs,
        &truths,
        &Baselines {
            train: &train,
            train_motions: &train_motions,
            interp: cfg.interp,
            bootstrap: cfg.bootstrap,
            floor: cfg.floor.as_ref(),
        },
    )?);
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(n: usize, v: Vector3<f64>, start: Vector3<f64>) -> Path {
        (0..n).map(|i| start + v * i as f64).collect()
    }

    #[test]
    fn errors_of_shifted_and_spread_samples() {
        let truth = line(31, Vector3::new(0.01, 0.0, 0.0), Vector3::zeros());
        // Two samples 3 cm and 5 cm off along y: the mean is 4 cm off, the best 3 cm.
        let a = line(
            31,
            Vector3::new(0.01, 0.0, 0.0),
            Vector3::new(0.0, 0.03, 0.0),
        );
        let b = line(
            31,
            Vector3::new(0.01, 0.0, 0.0),
            Vector3::new(0.0, 0.05, 0.0),
        );
        let e = body_errors(&[a.clone(), b], &truth, 30.0).unwrap();
        assert!((e.first - 0.04).abs() < 1e-12);
        assert!(e.ade.iter().all(|x| (x - 0.04).abs() < 1e-12));
        assert!((e.min_ade - 0.03).abs() < 1e-12);
        assert!((e.mean_ade - 0.04).abs() < 1e-12);
        // Samples on opposite sides: each 3 cm off, their mean exact.
        let c = line(
            31,
            Vector3::new(0.01, 0.0, 0.0),
            Vector3::new(0.0, -0.03, 0.0),
        );
        let e = body_errors(&[a, c], &truth, 30.0).unwrap();
        assert!((e.ade[4] - 0.03).abs() < 1e-12);
        assert!(e.mean_ade.abs() < 1e-12 && e.mean_first.abs() < 1e-12);
    }

    #[test]
    fn horizons_grow_with_a_drifting_sample() {
        let truth = line(196, Vector3::zeros(), Vector3::zeros());
        // A sample drifting 1 cm per frame: at 30 fps, 0.5 s is frame 15.
        let s = line(196, Vector3::new(0.0, 0.0, 0.01), Vector3::zeros());
        let e = body_errors(&[s], &truth, 30.0).unwrap();
        assert_eq!(horizon_frames(196, 30.0), vec![15, 30, 60, 120, 195]);
        assert!((e.fde[0] - 0.15).abs() < 1e-12);
        assert!((e.ade[0] - 0.075).abs() < 1e-12);
        assert!((e.fde[4] - 1.95).abs() < 1e-9);
        assert!(e.ade.windows(2).all(|w| w[0] < w[1]));
        // Horizons past a short answer fall on its last frame.
        assert_eq!(horizon_frames(10, 7.5), vec![4, 8, 9, 9, 9]);
    }

    #[test]
    fn summary_intervals_hold_the_mean() {
        let per: Vec<BTreeMap<Body, BodyErrors>> = (0..40)
            .map(|i| {
                let x = 0.01 + 0.001 * (i % 7) as f64;
                let e = BodyErrors {
                    first: x,
                    ade: vec![x; 5],
                    fde: vec![x; 5],
                    min_ade: x,
                    min_fde: x,
                    mean_first: x,
                    mean_ade: x,
                    mean_fde: x,
                };
                BTreeMap::from([(Body::Object, e)])
            })
            .collect();
        let r = summarise("t", 1, &per, 200, 1);
        let s = r.bodies[&Body::Object].first;
        assert!(s.lo < s.mean && s.mean < s.hi, "{s:?}");
        assert!(s.mean > 10.0 && s.mean < 16.0);
        assert!(!r.bodies.contains_key(&Body::RightWrist));
    }
}
