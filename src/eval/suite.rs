//! The evaluation suite behind `sight eval`: for every method (a model, the conditions it keeps
//! and the mesh that guides it) and every run (seed), one sample per chosen test sequence;
//! ACC, FID and DIV from the action classifier's features and ID / IV / CR against the
//! ground-truth mesh; a ground-truth row; and the mesh-retrieval Chamfer distances of the
//! Supp. table. Methods shared by several tables are sampled once.

use super::classifier::Classifier;
use super::geometry::{ObjectGeometry, SequenceGeometry, chamfer};
use super::guidance::{GuidanceBuilder, MeshSource, metrics_of};
use super::metrics::mean_ci;
use super::stats::{Intervals, Reference, RunData, bootstrap, halves, mean_scores, score_run};
use crate::data::format::{Dataset, ObjectMesh, SequenceInfo, Split};
use crate::diffusion::sampler::{Guidance, GuidanceTarget, SampleSettings};
use crate::model::SightModel;
use crate::motion::Motion;
use crate::retrieval::{Database, Hit};
use crate::train::data::crop_centre;
use anyhow::{Result, anyhow, bail};
use rand::{Rng, SeedableRng};
use serde::Serialize;
use std::collections::BTreeMap;

/// One row of a table: which model, which conditions, which guidance.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Method {
    /// Row label.
    pub label: String,
    /// Index into the models given to [`run`].
    pub model: usize,
    /// Sample without the text (image only).
    pub drop_text: bool,
    /// Sample without the image (text only).
    pub drop_image: bool,
    /// The mesh that guides sampling.
    #[serde(serialize_with = "ser_source")]
    pub guide: MeshSource,
    /// Where this row's guidance gradient applies; `None`: the suite's setting.
    pub target: Option<GuidanceTarget>,
    /// Standard deviation of the crop centre's offset from the ground-truth wrist pixel, as a
    /// fraction of the image's shorter side (0: the ground-truth pixel). See [`jittered_centre`].
    pub jitter: f64,
    /// Run Text2HOI's refiner when the model has one (false: its first stage alone).
    pub refine: bool,
}

fn ser_split<S: serde::Serializer>(m: &Split, s: S) -> std::result::Result<S::Ok, S::Error> {
    s.serialize_str(&format!("{m:?}").to_lowercase())
}

fn ser_source<S: serde::Serializer>(m: &MeshSource, s: S) -> std::result::Result<S::Ok, S::Error> {
    s.serialize_str(m.label())
}

impl Method {
    /// A method with every condition and the given guidance.
    pub fn new(label: impl Into<String>, model: usize, guide: MeshSource) -> Method {
        Method {
            label: label.into(),
            model,
            drop_text: false,
            drop_image: false,
            guide,
            target: None,
            jitter: 0.0,
            refine: true,
        }
    }

    /// The same row without Text2HOI's refiner (its first stage alone).
    pub fn first_stage(mut self) -> Method {
        self.refine = false;
        self
    }

    /// The same row with its crop centred where a hand detector would put it (see [`jittered_centre`]).
    pub fn with_jitter(mut self, fraction: f64) -> Method {
        self.jitter = fraction;
        self
    }

    /// The same row with its guidance gradient on `target` instead of the suite's setting.
    pub fn with_target(mut self, target: GuidanceTarget) -> Method {
        self.target = Some(target);
        self
    }

    fn key(
        &self,
    ) -> (
        usize,
        bool,
        bool,
        MeshSource,
        Option<GuidanceTarget>,
        u64,
        bool,
    ) {
        let j = self.jitter.to_bits();
        (
            self.model,
            self.drop_text,
            self.drop_image,
            self.guide,
            self.target,
            j,
            self.refine,
        )
    }
}

/// A table of the report.
#[derive(Clone, Debug, Serialize)]
pub struct Table {
    /// Title ("Table 1: ...").
    pub title: String,
    /// Rows after the ground truth.
    pub methods: Vec<Method>,
}

/// Settings of a suite run.
#[derive(Clone, Debug, Serialize)]
pub struct SuiteConfig {
    /// The split evaluated.
    #[serde(serialize_with = "ser_split")]
    pub split: Split,
    /// Sequences per task (0: all).
    pub per_task: usize,
    /// Evaluations with different seeds.
    pub runs: usize,
    /// Sampler (its seed is the base seed).
    #[serde(skip)]
    pub settings: SampleSettings,
    /// Sampler, as text for the report.
    pub sampler: String,
    /// Penetration guidance scale and the fraction of steps before it starts.
    pub scale: f64,
    /// Fraction of steps before guidance starts.
    pub start: f64,
    /// IV voxel side, metres.
    pub voxel: f64,
    /// Test sequences sampled together in one batch (one seed per batch).
    pub batch: usize,
    /// Tasks whose first sequence goes into the trajectory figure (unknown ones are skipped; with
    /// none left, the first task's).
    pub example_tasks: Vec<String>,
    /// How samples are resampled to the ground truth's frames when the model's count differs.
    pub interp: crate::motion::resample::Interp,
    /// Bootstrap replicates of the confidence intervals ([`super::stats::bootstrap`]).
    pub bootstrap: usize,
    /// For a synthetic dataset, its settings and the number of other futures that make the
    /// accuracy table's floor row ([`super::accuracy`]); None: no floor row.
    pub floor: Option<(crate::data::synth::SynthConfig, usize)>,
}

/// The metrics of one run of one method.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Scores {
    /// Share of samples the classifier assigns to their task.
    pub acc: f64,
    /// FID of the samples' features to the ground truth's of the same sequences.
    pub fid: f64,
    /// DIV, the paper's wording: FID between two random halves of the samples.
    pub div_halves: f64,
    /// DIV, action2motion's definition: mean feature distance over 200 random pairs.
    pub div_pairs: f64,
    /// Largest penetration depth, cm.
    pub id_cm: f64,
    /// Mean hand volume inside the object at the frame of largest depth, cm^3.
    pub iv_cm3: f64,
    /// Contact ratio.
    pub cr: f64,
}

/// Everything measured for one method (or the ground truth).
#[derive(Clone, Debug, Default, Serialize)]
pub struct MethodResult {
    /// Row label.
    pub label: String,
    /// Per run.
    pub runs: Vec<Scores>,
    /// Per task, the accuracy of each run.
    pub per_action_acc: BTreeMap<String, Vec<f64>>,
    /// Bootstrap 95% intervals over sequences and runs.
    pub ci: Intervals,
    /// Per run, per sequence: features, predictions and geometry (what the scores come from).
    #[serde(skip)]
    pub data: Vec<RunData>,
    /// First-run samples of the example sequences (see [`Report::examples`]).
    #[serde(skip)]
    pub examples: Vec<Motion>,
    /// Accuracy against the recorded future, each run's sample counted as one of K = runs
    /// samples per sequence (None for the ground-truth row).
    pub accuracy: Option<super::accuracy::Row>,
}

impl MethodResult {
    /// The mean of a metric over the runs and its bootstrap 95% interval (low, high).
    pub fn stat(
        &self,
        f: impl Fn(&Scores) -> f64,
        g: impl Fn(&Intervals) -> (f64, f64),
    ) -> (f64, f64, f64) {
        let v: Vec<f64> = self.runs.iter().map(f).collect();
        let (lo, hi) = g(&self.ci);
        (v.iter().sum::<f64>() / v.len().max(1) as f64, lo, hi)
    }
}

/// One Chamfer row: query type, mean and 95% half-width over runs, cm.
#[derive(Clone, Debug, Serialize)]
pub struct ChamferRow {
    /// Query type.
    pub query: String,
    /// Mean over runs of the mean Chamfer distance, cm.
    pub mean_cm: f64,
    /// 95% half-width, cm.
    pub ci_cm: f64,
}

/// The suite's results.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    /// Settings.
    pub config: SuiteConfig,
    /// Sequences evaluated per run.
    pub sequences: usize,
    /// Ground-truth row, scored as a method whose samples are the ground-truth motions (FID:
    /// held-out halves, see [`super::stats`]).
    pub truth: MethodResult,
    /// The tables with their results, rows in table order.
    pub tables: Vec<(Table, Vec<MethodResult>)>,
    /// Mesh-retrieval Chamfer distances (random / whole image / object crop).
    pub chamfer: Vec<ChamferRow>,
    /// The accuracy table's rows that no method gives: the task's mean path, the nearest training
    /// crop and, for a synthetic dataset, the floor ([`super::accuracy::baselines`]).
    pub accuracy_baselines: Vec<super::accuracy::Row>,
    /// Sequence ids whose first-run samples are kept for the trajectory figure.
    pub examples: Vec<String>,
    /// Seconds the suite took.
    pub seconds: f64,
}

/// What is computed once per test sequence.
struct SeqCtx<'a> {
    info: &'a SequenceInfo,
    truth: Motion,
    image: image::RgbImage,
    mesh: ObjectMesh,
    geom: ObjectGeometry,
    truth_geom: SequenceGeometry,
    hit: Option<Hit>,
    class: usize,
    /// The object's canonical point cloud (Text2HOI's input).
    points: Vec<f32>,
}

fn per_action(acc: &mut BTreeMap<String, Vec<f64>>, ctx: &[SeqCtx], preds: &[usize]) {
    let mut hits: BTreeMap<&str, (usize, usize)> = BTreeMap::new();
    for (c, p) in ctx.iter().zip(preds) {
        let e = hits.entry(c.info.task.as_str()).or_default();
        e.0 += (c.class == *p) as usize;
        e.1 += 1;
    }
    for (t, (ok, n)) in hits {
        acc.entry(t.to_string())
            .or_default()
            .push(ok as f64 / n as f64);
    }
}

/// Runs the suite over `tables` with `models`, on the test split of `ds`. `db` is needed for
/// guided methods and the Chamfer table. Shows one progress bar over all samples.
pub fn run(
    models: &[&SightModel],
    ds: &Dataset,
    db: Option<&Database>,
    classifier: &Classifier,
    tables: &[Table],
    hands: &crate::hand::pair::HandPair,
    cfg: &SuiteConfig,
) -> Result<Report> {
    let start = std::time::Instant::now();
    let (right, left) = (&hands.right, &hands.left);
    let mut unique: Vec<Method> = Vec::new();
    for m in tables.iter().flat_map(|t| &t.methods) {
        if m.model >= models.len() {
            bail!(
                "method '{}' refers to model {} of {}",
                m.label,
                m.model,
                models.len()
            );
        }
        if m.guide != MeshSource::None && db.is_none() {
            bail!(
                "method '{}' is guided: give a retrieval database (--db)",
                m.label
            );
        }
        if !unique.iter().any(|u| u.key() == m.key()) {
            unique.push(m.clone());
        }
    }
    let chosen = super::pick_per_task(ds, cfg.split, cfg.per_task);
    let seqs: Vec<&SequenceInfo> = chosen.values().flatten().copied().collect();
    if seqs.len() < 4 {
        bail!(
            "{}: only {} sequences in the split; FID and DIV need at least 4",
            ds.root.display(),
            seqs.len()
        );
    }
    let pb = crate::util::progress(seqs.len() as u64, "prepare");
    let mut ctx = Vec::with_capacity(seqs.len());
    for s in &seqs {
        let mesh = ds.load_mesh(&s.mesh)?;
        let geom = ObjectGeometry::new(&mesh.parts, cfg.voxel)?;
        let truth = ds.load_motion(s)?;
        let truth_geom = metrics_of(&truth, &geom, right, left, cfg.voxel)?;
        let image = ds.load_image(s)?;
        let hit = match db {
            Some(d) => Some(d.query_image(models[0], &image, crop_centre(s), &s.task)?),
            None => None,
        };
        let class = classifier
            .class_of(&s.task)
            .ok_or_else(|| anyhow!("the classifier does not know task '{}'", s.task))?;
        let points = crate::train::text2hoi::canonical_points(&mesh)?;
        ctx.push(SeqCtx {
            points,
            info: s,
            truth,
            image,
            mesh,
            geom,
            truth_geom,
            hit,
            class,
        });
        pb.inc(1);
    }
    pb.finish_and_clear();
    // Example sequences for the figure: the first of each example task.
    let mut examples: Vec<usize> = cfg
        .example_tasks
        .iter()
        .filter_map(|t| chosen.get(t))
        .map(|v| seqs.iter().position(|s| s.id == v[0].id).expect("chosen"))
        .collect();
    if examples.is_empty() {
        examples.push(0);
    }
    let labels: Vec<usize> = ctx.iter().map(|c| c.class).collect();
    let half = halves(&labels);
    let truth_motions: Vec<Motion> = ctx.iter().map(|c| c.truth.clone()).collect();
    let (truth_feats, truth_preds) = classifier.features(&truth_motions)?;
    let reference = Reference {
        labels: &labels,
        truth: &truth_feats,
        half: &half,
    };
    // Ground-truth row: the ground-truth motions scored as a method's samples are.
    let truth_data = vec![RunData {
        feats: truth_feats.clone(),
        preds: truth_preds.clone(),
        geos: ctx.iter().map(|c| c.truth_geom).collect(),
    }];
    let mut truth = MethodResult {
        label: "Ground truth".into(),
        ..Default::default()
    };
    for r in 0..cfg.runs {
        truth
            .runs
            .push(score_run(&truth_data, 0, &reference, 1000 + r as u64));
        per_action(&mut truth.per_action_acc, &ctx, &truth_preds);
    }
    truth.ci = bootstrap(
        &truth_data,
        &reference,
        &mean_scores(&truth.runs),
        cfg.bootstrap,
        77,
    );
    truth.data = truth_data;
    truth.examples = examples.iter().map(|&i| ctx[i].truth.clone()).collect();

    // The recorded futures in the answer's frame, for the accuracy table.
    let answers: Vec<Motion> = ctx
        .iter()
        .map(|c| super::accuracy::answer_frame(&c.truth))
        .collect();
    let pb = crate::util::progress((unique.len() * cfg.runs * ctx.len()) as u64, "eval");
    let mut results: Vec<MethodResult> = Vec::new();
    for m in &unique {
        let model = models[m.model];
        let mut res = MethodResult {
            label: m.label.clone(),
            ..Default::default()
        };
        let mut builder = db
            .map(|d| GuidanceBuilder::new(model, d, hands, cfg.scale, cfg.start, false))
            .transpose()?;
        let mut per_seq_samples: Vec<Vec<Motion>> = vec![Vec::new(); ctx.len()];
        for r in 0..cfg.runs {
            let (mut motions, mut geos) =
                (Vec::with_capacity(ctx.len()), Vec::with_capacity(ctx.len()));
            for (ci, chunk) in ctx.chunks(cfg.batch.max(1)).enumerate() {
                let mut hooks = Vec::with_capacity(chunk.len());
                let mut reqs = Vec::with_capacity(chunk.len());
                for (k, c) in chunk.iter().enumerate() {
                    let mut centre = crop_centre(c.info);
                    let mut hit = c.hit.clone();
                    if m.jitter > 0.0 {
                        // A detector's crop moves retrieval too, so the hit is queried again.
                        let seed = (r * 1_000_003 + ci * 1009 + k) as u64;
                        centre = jittered_centre(&c.image, centre, m.jitter, seed);
                        if let Some(d) = db {
                            hit = Some(d.query_image(model, &c.image, centre, &c.info.task)?);
                        }
                    }
                    hooks.push(match (&mut builder, &hit) {
                        (Some(b), Some(h)) => {
                            b.build(m.guide, c.info, &c.mesh, &h.entry.instance)?
                        }
                        _ => None,
                    });
                    let mut req = super::sequence_request(model, c.info, &c.image);
                    req.wrist = Some(centre);
                    req.settings = SampleSettings {
                        seed: cfg.settings.seed + (r * 100_003 + ci) as u64,
                        target: m.target.unwrap_or(cfg.settings.target),
                        ..cfg.settings.clone()
                    };
                    req.drop_text = m.drop_text;
                    req.drop_image = m.drop_image;
                    req.object = Some(&c.points);
                    req.refine = m.refine;
                    reqs.push(req);
                }
                let hook_refs: Vec<Option<&dyn Guidance>> = hooks
                    .iter()
                    .map(|g| g.as_ref().map(|g| g as &dyn Guidance))
                    .collect();
                let samples = model.generate_batch(&reqs, &hook_refs, &mut |i, n| {
                    pb.set_message(format!("{} run {}: step {}/{n}", m.label, r + 1, i + 1))
                })?;
                for (c, mut sample) in chunk.iter().zip(samples) {
                    let motion = crate::motion::resample::resample(
                        &sample.remove(0),
                        c.truth.frames(),
                        c.truth.fps,
                        cfg.interp,
                    );
                    geos.push(metrics_of(&motion, &c.geom, right, left, cfg.voxel)?);
                    motions.push(motion);
                    pb.inc(1);
                }
            }
            for (all, m) in per_seq_samples.iter_mut().zip(&motions) {
                all.push(super::accuracy::answer_frame(m));
            }
            let (feats, preds) = classifier.features(&motions)?;
            per_action(&mut res.per_action_acc, &ctx, &preds);
            res.data.push(RunData { feats, preds, geos });
            res.runs
                .push(score_run(&res.data, r, &reference, 1000 + r as u64));
            if r == 0 {
                res.examples = examples.iter().map(|&i| motions[i].clone()).collect();
            }
        }
        res.ci = bootstrap(
            &res.data,
            &reference,
            &mean_scores(&res.runs),
            cfg.bootstrap,
            77,
        );
        let errs: Vec<_> = per_seq_samples
            .iter()
            .zip(&answers)
            .map(|(s, t)| super::accuracy::errors(&super::accuracy::forecast_of(s), t))
            .collect();
        res.accuracy = Some(super::accuracy::summarise(
            &m.label,
            cfg.runs,
            &errs,
            cfg.bootstrap,
            11,
        ));
        results.push(res);
    }
    pb.finish_and_clear();
    let chamfer = match db {
        Some(d) => chamfer_rows(models[0], ds, d, &ctx, cfg.runs)?,
        None => Vec::new(),
    };
    let train: Vec<&SequenceInfo> = ds
        .sequences(Some(crate::data::format::Split::Train))
        .collect();
    let train_motions = train
        .iter()
        .map(|s| ds.load_motion(s))
        .collect::<Result<Vec<_>>>()?;
    let accuracy_baselines = super::accuracy::baselines(
        models[0],
        ds,
        &seqs,
        &answers,
        &super::accuracy::Baselines {
            train: &train,
            train_motions: &train_motions,
            interp: cfg.interp,
            bootstrap: cfg.bootstrap,
            floor: cfg.floor.as_ref(),
        },
    )?;
    let tables = tables
        .iter()
        .map(|t| {
            let rows = t
                .methods
                .iter()
                .map(|m| MethodResult {
                    label: m.label.clone(),
                    ..results[unique
                        .iter()
                        .position(|u| u.key() == m.key())
                        .expect("unique")]
                    .clone()
                })
                .collect();
            (t.clone(), rows)
        })
        .collect();
    Ok(Report {
        config: cfg.clone(),
        sequences: ctx.len(),
        truth,
        tables,
        chamfer,
        accuracy_baselines,
        examples: examples.iter().map(|&i| ctx[i].info.id.clone()).collect(),
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// Chamfer distance (cm) between the ground-truth mesh and the mesh retrieved by a random pick
/// of the same category (a new one per run, as the paper's Random), a whole-image query against
/// whole-image keys of the same database entries (image centre, crop side = the shorter image
/// side) and the object crop at the wrist against wrist-crop keys (what the pipeline uses).
/// Vertices of all parts, part frames.
fn chamfer_rows(
    model: &SightModel,
    ds: &Dataset,
    db: &Database,
    ctx: &[SeqCtx],
    runs: usize,
) -> Result<Vec<ChamferRow>> {
    let verts = |parts: &[crate::geometry::mesh::Mesh]| -> Vec<nalgebra::Vector3<f64>> {
        parts
            .iter()
            .flat_map(|p| p.vertices.iter().copied())
            .collect()
    };
    let whole = crate::vision::CropConfig {
        scale: 1.0,
        scene: true,
        ..model.cfg.crop
    };
    let whole_db = db.with_image_keys(&whole_image_keys(model, ds, db, &whole)?)?;
    let (mut image_cd, mut crop_cd) = (0.0, 0.0);
    let mut random_cd = vec![0.0; runs.max(1)];
    let db_verts = |k: &str| -> Result<Vec<nalgebra::Vector3<f64>>> { Ok(verts(&db.meshes(k)?)) };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(99);
    for c in ctx {
        let gt = verts(&c.mesh.parts);
        let centre = crate::vision::image_centre(&c.image);
        let hit = whole_db.query_crop(model, &c.image, centre, &whole, &c.info.task)?;
        image_cd += chamfer(&gt, &db_verts(&hit.entry.instance)?);
        let own = c
            .hit
            .as_ref()
            .map(|h| h.entry.instance.clone())
            .ok_or_else(|| anyhow!("no retrieval hit"))?;
        crop_cd += chamfer(&gt, &db_verts(&own)?);
        let same: Vec<&String> = db
            .index
            .meshes
            .iter()
            .filter(|(_, m)| m.category == c.info.category)
            .map(|(k, _)| k)
            .collect();
        if same.is_empty() {
            bail!(
                "retrieval database {}: no mesh of category '{}' for the Random row",
                db.root.display(),
                c.info.category
            );
        }
        for r in random_cd.iter_mut() {
            *r += chamfer(&gt, &db_verts(same[rng.random_range(0..same.len())])?);
        }
    }
    let n = ctx.len() as f64 * 0.01; // mean, in cm
    let (rm, rc) = mean_ci(&random_cd.iter().map(|x| x / n).collect::<Vec<_>>());
    Ok(vec![
        ChamferRow {
            query: "Random (same category)".into(),
            mean_cm: rm,
            ci_cm: rc,
        },
        ChamferRow {
            query: "Whole image".into(),
            mean_cm: image_cd / n,
            ci_cm: 0.0,
        },
        ChamferRow {
            query: "Object crop (ours)".into(),
            mean_cm: crop_cd / n,
            ci_cm: 0.0,
        },
    ])
}

/// Whole-image features `(N, Di)` of the training sequences behind `db`'s entries, in entry order.
fn whole_image_keys(
    model: &SightModel,
    ds: &Dataset,
    db: &Database,
    whole: &crate::vision::CropConfig,
) -> Result<candle_core::Tensor> {
    let by_id: std::collections::HashMap<&str, &SequenceInfo> =
        ds.sequences(None).map(|s| (s.id.as_str(), s)).collect();
    let s = whole.size as usize;
    let mut rows = Vec::new();
    for chunk in db.index.entries.chunks(64) {
        let mut crops = Vec::with_capacity(chunk.len() * 3 * s * s);
        for e in chunk {
            let info = by_id.get(e.sequence.as_str()).ok_or_else(|| {
                anyhow!(
                    "retrieval database {}: entry '{}' is not a sequence of {}",
                    db.root.display(),
                    e.sequence,
                    ds.root.display()
                )
            })?;
            let img = ds.load_image(info)?;
            let centre = crate::vision::image_centre(&img);
            crops.extend(crate::train::data::crop_values(&img, centre, whole)?);
        }
        let t = candle_core::Tensor::from_vec(
            crops,
            (chunk.len(), 3, s, s),
            &candle_core::Device::Cpu,
        )?;
        rows.push(crate::retrieval::image_features(model, &t)?);
    }
    Ok(candle_core::Tensor::cat(&rows, 0)?)
}

/// The crop centre a hand detector would report: the ground-truth wrist pixel plus an isotropic
/// Gaussian offset of standard deviation `fraction` x the image's shorter side (a box centre lies
/// on the hand, not on the wrist joint, and moves from frame to frame), clamped into the image.
/// Deterministic in `seed`.
pub fn jittered_centre(
    img: &image::RgbImage,
    centre: (f64, f64),
    fraction: f64,
    seed: u64,
) -> (f64, f64) {
    use rand_distr::{Distribution, Normal};
    let side = img.width().min(img.height()) as f64;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x5eed_0000 ^ seed);
    let n = Normal::new(0.0, fraction * side).expect("finite sigma");
    let (du, dv) = (n.sample(&mut rng), n.sample(&mut rng));
    (
        (centre.0 + du).clamp(0.0, img.width() as f64 - 1.0),
        (centre.1 + dv).clamp(0.0, img.height() as f64 - 1.0),
    )
}
