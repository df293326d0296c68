//! `sight eval`: evaluate a checkpoint on a dataset.

use crate::data::format::{Dataset, Split};
use crate::diffusion::sampler::GuidanceTarget;
use crate::model::{PretrainedPaths, SightModel};
use anyhow::{Result, bail};
use std::path::PathBuf;

/// `sight eval`: the full suite (ACC / DIV / FID / ID / IV / CR tables and the report), or one of
/// the subcommands.
#[derive(clap::Args, Debug)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct EvalArgs {
    /// A single evaluation instead of the suite.
    #[command(subcommand)]
    pub command: Option<EvalCommand>,
    /// The suite's arguments.
    #[command(flatten)]
    pub suite: SuiteArgs,
}

/// Arguments of the suite (`sight eval` without a subcommand).
#[derive(clap::Args, Debug)]
pub struct SuiteArgs {
    /// SIGHT-Fusion checkpoint (the retrieval database must have been built for it).
    #[arg(long, required = true)]
    pub checkpoint: Option<PathBuf>,
    /// Dataset directory.
    #[arg(long, required = true)]
    pub data: Option<PathBuf>,
    /// Split to evaluate (train or test).
    #[arg(long, default_value = "test")]
    pub split: String,
    /// Retrieval database (guided rows and the Chamfer table need it).
    #[arg(long)]
    pub db: Option<PathBuf>,
    /// Action classifier directory (`sight eval classifier`).
    #[arg(long, default_value = "models/default/classifier")]
    pub classifier: PathBuf,
    /// Baseline checkpoints for Table 1 (any `sight train --arch` output), in row order.
    #[arg(long = "baseline")]
    pub baselines: Vec<PathBuf>,
    /// A model trained on scene crops (`models/train_scene.json`) for Table 3's scene-image rows.
    #[arg(long)]
    pub scene_checkpoint: Option<PathBuf>,
    /// Table 3 the paper's way: three checkpoints trained on the text alone, the image alone and
    /// both with the same recipe (`sight train --cond text|image|both`), in that order,
    /// comma-separated. Without it, Table 3 drops conditions at sampling from --checkpoint.
    #[arg(long, value_delimiter = ',')]
    pub cond_checkpoints: Vec<PathBuf>,
    /// With --cond-checkpoints, Table 3's scene rows the paper's way: two checkpoints trained on
    /// scene crops with the same recipe (`models/train_small_scene.json`, `--cond image` and
    /// `--cond both`), in that order, comma-separated.
    #[arg(long, value_delimiter = ',')]
    pub scene_cond_checkpoints: Vec<PathBuf>,
    /// Bootstrap replicates of the confidence intervals (over sequences and seeds).
    #[arg(long, default_value_t = 200)]
    pub bootstrap: usize,
    /// Evaluations with different seeds (the paper: 20 for HOI4D, 5 for H2O).
    #[arg(long, default_value_t = 5)]
    pub runs: usize,
    /// Test sequences per task (0: all).
    #[arg(long, default_value_t = 8)]
    pub per_task: usize,
    /// Sampler (ddpm or ddim).
    #[arg(long, default_value = "ddim")]
    pub sampler: String,
    /// DDIM steps.
    #[arg(long, default_value_t = 20)]
    pub steps: usize,
    /// Penetration guidance scale.
    #[arg(long, default_value_t = 7.0)]
    pub scale: f64,
    /// Base seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Where the guidance gradient applies in the guided rows: x0 (the predicted clean sample,
    /// the node's default) or mean (the posterior mean, the paper's classifier-guidance form).
    /// Table 4 also shows the retrieved-mesh row with the other target.
    #[arg(long, default_value = "x0")]
    pub target: String,
    /// Test sequences sampled together in one batched forward pass per step.
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// Tasks shown in the trajectory figure, comma-separated.
    #[arg(long, default_value = "pour kettle,open laptop")]
    pub examples: String,
    /// Report directory (report.md, report.json, per_action.png, trajectories.png).
    #[arg(long, default_value = "report")]
    pub out: PathBuf,
    /// MANO directory (MANO_RIGHT.pkl, MANO_LEFT.pkl) or one model file for guidance, ID / IV / CR
    /// and the figures; must be the hand model of the dataset and checkpoint (default: built-in).
    #[arg(long)]
    pub mano: Option<PathBuf>,
    /// How samples are resampled to the data's frames when the model has fewer (rotations are
    /// slerped; this picks the translations' interpolation).
    #[arg(long, value_enum, default_value_t = crate::motion::resample::Interp::default())]
    pub interp: crate::motion::resample::Interp,
    /// For a synthetic dataset (it records its settings): the accuracy table's floor row averages
    /// this many other futures of each test sequence's present (0: no floor row).
    #[arg(long, default_value_t = 16)]
    pub floor_futures: usize,
}

/// Subcommands of `sight eval`.
#[derive(clap::Subcommand, Debug)]
pub enum EvalCommand {
    /// Held-out validation loss and per-task statistics (tilt, hinge sweep, travel) of generated
    /// motions against ground truth.
    Tasks {
        /// Checkpoint directory.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Dataset directory.
        #[arg(long)]
        data: PathBuf,
        /// Split to evaluate.
        #[arg(long, default_value = "test")]
        split: String,
        /// Sequences per task.
        #[arg(long, default_value_t = 8)]
        per_task: usize,
        /// Sampler (ddpm or ddim).
        #[arg(long, default_value = "ddim")]
        sampler: String,
        /// DDIM steps.
        #[arg(long, default_value_t = 50)]
        steps: usize,
        /// Seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Classifier-free guidance scale (default: the model's).
        #[arg(long)]
        cfg_scale: Option<f64>,
        /// How samples are resampled to the data's frames when the model has fewer (as the
        /// suite's `--interp`).
        #[arg(long, value_enum, default_value_t = crate::motion::resample::Interp::default())]
        interp: crate::motion::resample::Interp,
        /// Also write the table to this Markdown file.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// ID / IV / CR with no guidance and with guidance on the retrieved, a random and the true mesh.
    Guidance(GuidanceArgs),
    /// Accuracy against the recorded future (first-frame error, ADE / FDE per horizon, minADE_K,
    /// the samples' mean) per model, beside the task's mean path and the nearest training crop.
    Accuracy(AccuracyArgs),
    /// Linear probes of a model's crop features for the first frame (the object's offset from
    /// the wrist, the wrist's orientation, the table's up direction) and the object's share in
    /// the crop.
    Probe {
        /// Checkpoint directory.
        #[arg(long, default_value = "models/default")]
        checkpoint: PathBuf,
        /// Dataset directory.
        #[arg(long)]
        data: PathBuf,
        /// Sequences per split at most.
        #[arg(long, default_value_t = 4000)]
        max: usize,
        /// Also write the table to this Markdown file.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Trains the action classifier (GRU) on the ground-truth train motions and saves it; prints
    /// its accuracy on the ground-truth train and test motions.
    Classifier {
        /// Dataset directory.
        #[arg(long)]
        data: PathBuf,
        /// Output directory (classifier.json, classifier.safetensors).
        #[arg(long)]
        out: PathBuf,
        /// Epochs.
        #[arg(long, default_value_t = 30)]
        epochs: usize,
        /// Seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

/// Arguments of `sight eval accuracy`.
#[derive(clap::Args, Debug)]
pub struct AccuracyArgs {
    /// Checkpoint directory: the first row.
    #[arg(long, default_value = "models/default")]
    pub checkpoint: PathBuf,
    /// Dataset directory (its training split gives the baselines).
    #[arg(long)]
    pub data: PathBuf,
    /// Retrieval database: samples are guided with the retrieved mesh, as the node publishes them.
    #[arg(long)]
    pub db: Option<PathBuf>,
    /// Sample without penetration guidance even when --db is given.
    #[arg(long)]
    pub no_guidance: bool,
    /// Do not start samples at the first frame a present-state head reads off the image.
    #[arg(long)]
    pub no_inpaint: bool,
    /// More checkpoints, one row each, in order.
    #[arg(long = "baseline")]
    pub baselines: Vec<PathBuf>,
    /// Split to evaluate (train or test).
    #[arg(long, default_value = "test")]
    pub split: String,
    /// Sequences per task (0: every sequence of the split).
    #[arg(long, default_value_t = 0)]
    pub per_task: usize,
    /// Samples per sequence (K of minADE_K).
    #[arg(long, default_value_t = 8)]
    pub samples: usize,
    /// DDIM steps (0: DDPM over all steps); the node's default is 10.
    #[arg(long, default_value_t = 10)]
    pub steps: usize,
    /// Base seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Test sequences per batch.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Bootstrap replicates of the intervals.
    #[arg(long, default_value_t = 200)]
    pub bootstrap: usize,
    /// How samples are resampled to the recorded frames when the model has fewer.
    #[arg(long, value_enum, default_value_t = crate::motion::resample::Interp::default())]
    pub interp: crate::motion::resample::Interp,
    /// Output directory: accuracy.md, accuracy.json and accuracy.png (ADE over the horizon).
    #[arg(long, default_value = "report")]
    pub out: PathBuf,
    /// MANO directory or model file for guidance (default: built-in).
    #[arg(long)]
    pub mano: Option<PathBuf>,
    /// For a synthetic dataset (it records its settings): add the floor row, the mean of this
    /// many other futures of each test sequence's present (0: no floor row).
    #[arg(long, default_value_t = 16)]
    pub floor_futures: usize,
}

/// Arguments of `sight eval guidance`.
#[derive(clap::Args, Debug)]
pub struct GuidanceArgs {
    /// Checkpoint directory.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Dataset directory (its test split is evaluated).
    #[arg(long)]
    pub data: PathBuf,
    /// Retrieval database.
    #[arg(long)]
    pub db: PathBuf,
    /// Sequences per task.
    #[arg(long, default_value_t = 4)]
    pub per_task: usize,
    /// DDIM steps (0: DDPM over all steps).
    #[arg(long, default_value_t = 50)]
    pub steps: usize,
    /// Guidance scale.
    #[arg(long, default_value_t = 7.0)]
    pub scale: f64,
    /// Fraction of the denoising steps before guidance starts.
    #[arg(long, default_value_t = 0.1)]
    pub start: f64,
    /// Where the guidance gradient applies: x0 (the predicted clean sample) or mean (the posterior mean).
    #[arg(long, default_value = "x0")]
    pub target: String,
    /// Guide with exact inside tests and nearest vertices instead of the signed-distance grids.
    #[arg(long)]
    pub exact: bool,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also write the table to this Markdown file.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// MANO directory (MANO_RIGHT.pkl, MANO_LEFT.pkl) or one model file for guidance, ID / IV / CR
    /// and the figures; must be the hand model of the dataset and checkpoint (default: built-in).
    #[arg(long)]
    pub mano: Option<PathBuf>,
}

fn run_guidance(a: &GuidanceArgs) -> Result<()> {
    let model = SightModel::load(&a.checkpoint, &PretrainedPaths::default())?;
    let ds = Dataset::open(&a.data)?;
    let hands =
        crate::hand::pair::for_run(a.mano.as_deref(), Some((&a.checkpoint, &model)), Some(&ds))?;
    let db = crate::retrieval::Database::open(&a.db)?;
    db.require_model(&model)?;
    let mut settings = if a.steps == 0 {
        super::sample::settings("ddpm", 0, 0.0, a.seed)?
    } else {
        super::sample::settings("ddim", a.steps, 0.0, a.seed)?
    };
    settings.target = parse_target(&a.target)?;
    let cfg = crate::eval::guidance::AblationConfig {
        per_task: a.per_task,
        settings,
        scale: a.scale,
        start: a.start,
        voxel: 0.005,
        exact: a.exact,
    };
    let res = crate::eval::guidance::run(&model, &ds, &db, &hands, &cfg)?;
    let text = crate::eval::guidance::markdown(&res);
    print!("{text}");
    if let Some(p) = &a.out {
        crate::util::write_atomic(p, text.as_bytes())?;
    }
    Ok(())
}

/// The accuracy table's floor settings for dataset `data`: its recorded synthetic settings and
/// `futures` (None for 0 futures, or a dataset that records no settings, which is said).
fn floor_of(
    data: &std::path::Path,
    futures: usize,
) -> Result<Option<(crate::data::synth::SynthConfig, usize)>> {
    if futures == 0 {
        return Ok(None);
    }
    if !data.join(crate::data::synth::SYNTH_RECORD).exists() {
        eprintln!(
            "{} records no synthetic settings: the accuracy table has no floor row",
            data.display()
        );
        return Ok(None);
    }
    Ok(Some((
        crate::data::synth::SynthConfig::recorded(data)?,
        futures,
    )))
}

fn run_accuracy(a: &AccuracyArgs) -> Result<()> {
    let main = SightModel::load(&a.checkpoint, &PretrainedPaths::default())?;
    let ds = Dataset::open(&a.data)?;
    let hands =
        crate::hand::pair::for_run(a.mano.as_deref(), Some((&a.checkpoint, &main)), Some(&ds))?;
    let db =
        a.db.as_deref()
            .map(crate::retrieval::Database::open)
            .transpose()?;
    let others: Vec<SightModel> = a
        .baselines
        .iter()
        .map(|p| SightModel::load(p, &PretrainedPaths::default()))
        .collect::<Result<_>>()?;
    // Rows name their checkpoint: two models of one family and budget are otherwise alike.
    let named = |p: &std::path::Path, m: &SightModel| match p.file_name() {
        Some(n) => format!("{} {}", label_of(m), n.to_string_lossy()),
        None => label_of(m),
    };
    let mut models: Vec<(String, &SightModel)> = vec![(named(&a.checkpoint, &main), &main)];
    for (p, m) in a.baselines.iter().zip(&others) {
        crate::hand::pair::for_run(a.mano.as_deref(), Some((p, m)), Some(&ds))?;
        models.push((named(p, m), m));
    }
    if let Some(d) = &db {
        for (_, m) in &models {
            d.require_model(m)?;
        }
    }
    let guided = db.is_some() && !a.no_guidance;
    let settings = if a.steps == 0 {
        super::sample::settings("ddpm", 0, 0.0, a.seed)?
    } else {
        super::sample::settings("ddim", a.steps, 0.0, a.seed)?
    };
    let cfg = crate::eval::accuracy::AccuracyConfig {
        split: parse_split(&a.split)?,
        per_task: a.per_task,
        samples: a.samples,
        settings,
        guided,
        scale: 7.0,
        start: 0.1,
        batch: a.batch,
        interp: a.interp,
        bootstrap: a.bootstrap,
        floor: floor_of(&a.data, a.floor_futures)?,
        inpaint: !a.no_inpaint,
    };
    let start = std::time::Instant::now();
    let rows = crate::eval::accuracy::run(&models, &ds, db.as_ref(), &hands, &cfg)?;
    let text = format!(
        "# Accuracy against the recorded future\n\nCommand: `sight {}`\n\nEvery position in the answer's frame (camera axes, origin at the right wrist's first-frame \
         position); samples {} ({}, {} steps); {:.0} s.\n{}",
        std::env::args().skip(1).collect::<Vec<_>>().join(" "),
        if guided {
            "guided by the retrieved mesh"
        } else {
            "unguided"
        },
        if a.steps == 0 { "DDPM" } else { "DDIM" },
        a.steps,
        start.elapsed().as_secs_f64(),
        crate::eval::accuracy::markdown(&rows)
    );
    print!("{text}");
    std::fs::create_dir_all(&a.out)?;
    crate::util::write_atomic(&a.out.join("accuracy.md"), text.as_bytes())?;
    crate::util::write_atomic(
        &a.out.join("accuracy.json"),
        serde_json::to_string_pretty(&rows)?.as_bytes(),
    )?;
    crate::util::write_png(
        &a.out.join("accuracy.png"),
        &crate::eval::report::accuracy_chart(&rows),
    )?;
    eprintln!("accuracy written to {}", a.out.display());
    Ok(())
}

const T3: &str = "Table 3: conditioning (wrist-crop rows: one model, conditions dropped at sampling; scene rows: a model trained on scene crops)";
const T3_PER_MODEL: &str = "Table 3: conditioning (one model per condition set, same recipe)";

fn label_of(m: &SightModel) -> String {
    format!("{} ({} ep)", m.cfg.label(), m.cfg.epoch)
}

fn run_suite(a: &SuiteArgs) -> Result<()> {
    use crate::eval::guidance::MeshSource;
    use crate::eval::suite::{Method, SuiteConfig, Table};
    let (Some(checkpoint), Some(data)) = (&a.checkpoint, &a.data) else {
        bail!("sight eval needs --checkpoint and --data (or a subcommand)")
    };
    let split = parse_split(&a.split)?;
    let target = parse_target(&a.target)?;
    let main = SightModel::load(checkpoint, &PretrainedPaths::default())?;
    let ds = Dataset::open(data)?;
    let hands =
        crate::hand::pair::for_run(a.mano.as_deref(), Some((checkpoint, &main)), Some(&ds))?;
    let db =
        a.db.as_deref()
            .map(crate::retrieval::Database::open)
            .transpose()?;
    if let Some(d) = &db {
        d.require_model(&main)?;
    }
    let classifier = crate::eval::classifier::Classifier::load(&a.classifier)?;
    let baselines: Vec<SightModel> = a
        .baselines
        .iter()
        .map(|p| SightModel::load(p, &PretrainedPaths::default()))
        .collect::<Result<_>>()?;
    let scene = a
        .scene_checkpoint
        .as_deref()
        .map(|p| SightModel::load(p, &PretrainedPaths::default()))
        .transpose()?;
    if let Some(s) = &scene
        && !s.cfg.crop.scene
    {
        bail!(
            "--scene-checkpoint {}: that model was trained on wrist crops, not scene crops",
            a.scene_checkpoint.as_ref().expect("given").display()
        );
    }
    // Every compared model must be of the dataset's hand model, as the main one is.
    for (p, m) in a
        .baselines
        .iter()
        .zip(&baselines)
        .chain(a.scene_checkpoint.as_ref().zip(scene.as_ref()))
    {
        crate::hand::pair::for_run(a.mano.as_deref(), Some((p, m)), Some(&ds))?;
    }
    if !a.cond_checkpoints.is_empty() && a.cond_checkpoints.len() != 3 {
        bail!(
            "--cond-checkpoints takes three checkpoints (text, image, both), got {}",
            a.cond_checkpoints.len()
        );
    }
    let per_cond: Vec<SightModel> = a
        .cond_checkpoints
        .iter()
        .map(|p| SightModel::load(p, &PretrainedPaths::default()))
        .collect::<Result<_>>()?;
    for ((p, m), (text, image)) in
        a.cond_checkpoints
            .iter()
            .zip(&per_cond)
            .zip([(true, false), (false, true), (true, true)])
    {
        crate::hand::pair::for_run(a.mano.as_deref(), Some((p, m)), Some(&ds))?;
        if (m.cfg.text_cond, m.cfg.image_cond) != (text, image) {
            bail!(
                "--cond-checkpoints {}: trained on text {} and image {}, expected text {text} and image {image} (order: text, image, both)",
                p.display(),
                m.cfg.text_cond,
                m.cfg.image_cond
            );
        }
    }
    let per_scene = scene_cond_models(a, &ds)?;
    let mut models: Vec<&SightModel> = vec![&main];
    models.extend(baselines.iter());
    models.extend(scene.iter());
    let scene_idx = per_scene.iter().map(|m| {
        models.push(m);
        models.len() - 1
    });
    let scene_idx: Vec<usize> = scene_idx.collect();
    // A condition checkpoint that is also a baseline is sampled once, under the baseline's index.
    let mut cond_idx = [0usize; 3];
    for (k, (p, m)) in a.cond_checkpoints.iter().zip(&per_cond).enumerate() {
        cond_idx[k] = match a.baselines.iter().position(|b| same_path(b, p)) {
            Some(i) => i + 1,
            None => {
                models.push(m);
                models.len() - 1
            }
        };
    }
    let ours = label_of(&main);
    let guided = if db.is_some() {
        MeshSource::Retrieved
    } else {
        MeshSource::None
    };
    // Rows of one family and budget (ablations of one recipe) are told apart by their directory.
    let labels: Vec<String> = baselines.iter().map(label_of).collect();
    let mut t1: Vec<Method> = labels
        .iter()
        .zip(&a.baselines)
        .enumerate()
        .map(|(i, (l, p))| {
            let label = if labels.iter().filter(|o| *o == l).count() > 1 {
                let name = p.file_name().unwrap_or(p.as_os_str()).to_string_lossy();
                format!("{l} [{name}]")
            } else {
                l.clone()
            };
            Method::new(label, i + 1, MeshSource::None)
        })
        .collect();
    // A Text2HOI model with its refiner also gets the first stage's row, to show what refining
    // changes.
    for (i, b) in baselines.iter().enumerate().rev() {
        if b.refiner.is_some() {
            let row = t1[i].clone();
            let first = Method {
                label: format!("{}, first stage", row.label),
                ..row.first_stage()
            };
            t1.insert(i, first);
        }
    }

    t1.push(Method::new(
        if db.is_some() {
            format!("{ours} + guidance")
        } else {
            ours.clone()
        },
        0,
        guided,
    ));
    // The paper's baseline table is Table 1 on HOI4D and Table 2 on H2O.
    let title = match ds.sequences(None).next().map(|s| s.source.as_str()) {
        Some("h2o") => "Table 2: baselines (H2O)",
        Some("hoi4d") => "Table 1: baselines (HOI4D)",
        _ => "Table 1: baselines (synthetic benchmark)",
    };
    let mut tables = vec![Table {
        title: title.into(),
        methods: t1,
    }];
    let mut t3 = table3(&models, cond_idx, &scene_idx, db.is_some());
    if per_cond.is_empty() {
        t3 = table3_dropped(&models, scene.as_ref(), db.is_some());
    }
    tables.push(Table {
        title: if per_cond.is_empty() {
            T3
        } else {
            T3_PER_MODEL
        }
        .into(),
        methods: t3,
    });
    if db.is_some() {
        tables.push(table4(target));
    }
    let mut settings = super::sample::settings(&a.sampler, a.steps, 0.0, a.seed)?;
    settings.target = target;
    let sampler = if a.sampler == "ddpm" {
        "DDPM-1000".to_string()
    } else {
        format!("DDIM-{}", a.steps)
    };
    let cfg = SuiteConfig {
        split,
        per_task: a.per_task,
        runs: a.runs.max(1),
        settings,
        sampler,
        scale: a.scale,
        start: 0.1,
        voxel: 0.005,
        batch: a.batch,
        example_tasks: a
            .examples
            .split(',')
            .map(|t| t.trim().to_string())
            .filter(|t| !t.is_empty())
            .collect(),
        interp: a.interp,
        bootstrap: a.bootstrap.max(1),
        floor: floor_of(data, a.floor_futures)?,
    };
    finish_suite(
        a,
        &models,
        &ds,
        db.as_ref(),
        &classifier,
        &tables,
        &hands,
        &cfg,
    )
}

/// The models of --scene-cond-checkpoints (none, or scene-image then text + scene), each
/// checked to be trained on scene crops with the conditions its place says.
fn scene_cond_models(a: &SuiteArgs, ds: &Dataset) -> Result<Vec<SightModel>> {
    let paths = &a.scene_cond_checkpoints;
    if paths.is_empty() {
        return Ok(Vec::new());
    }
    if paths.len() != 2 || a.cond_checkpoints.is_empty() {
        bail!(
            "--scene-cond-checkpoints takes two checkpoints (scene image, text + scene image) beside --cond-checkpoints, got {}{}",
            paths.len(),
            if a.cond_checkpoints.is_empty() {
                " without --cond-checkpoints"
            } else {
                ""
            }
        );
    }
    let mut out = Vec::new();
    for (p, (text, image)) in paths.iter().zip([(false, true), (true, true)]) {
        let m = SightModel::load(p, &PretrainedPaths::default())?;
        crate::hand::pair::for_run(a.mano.as_deref(), Some((p, &m)), Some(ds))?;
        if !m.cfg.crop.scene || (m.cfg.text_cond, m.cfg.image_cond) != (text, image) {
            bail!(
                "--scene-cond-checkpoints {}: trained on {} crops with text {} and image {}, expected scene crops with text {text} and image {image} (order: scene image, text + scene image)",
                p.display(),
                if m.cfg.crop.scene { "scene" } else { "wrist" },
                m.cfg.text_cond,
                m.cfg.image_cond
            );
        }
        out.push(m);
    }
    Ok(out)
}

/// Whether two paths name the same file or directory.
fn same_path(a: &std::path::Path, b: &std::path::Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => a == b,
    }
}

/// Table 3 from one model per condition set (`models[idx[k]]`: text, image, both; with
/// `scene`, the scene-crop image and text + scene models), in the paper's row order, then the
/// shipped model's guided rows for reference.
fn table3(
    models: &[&SightModel],
    idx: [usize; 3],
    scene: &[usize],
    guided: bool,
) -> Vec<crate::eval::suite::Method> {
    use crate::eval::guidance::MeshSource;
    use crate::eval::suite::Method;
    let row = |name: &str, i: usize| {
        Method::new(
            format!("{name} ({} ep)", models[i].cfg.epoch),
            i,
            MeshSource::None,
        )
    };
    let [t, i, b] = idx;
    let mut t3 = vec![row("Text", t)];
    if let [si, sb] = *scene {
        t3.extend([
            row("Scene Img.", si),
            row("Object Img.", i),
            row("Text + Scene Img.", sb),
        ]);
    } else {
        t3.push(row("Object Img.", i));
    }
    t3.push(row("Text + Object Img.", b));
    let ep = |i: usize| models[i].cfg.epoch;
    if guided {
        t3.push(Method::new(
            format!("Text + Object Img. ({} ep) + Guidance", ep(b)),
            b,
            MeshSource::Retrieved,
        ));
        t3.extend(guided_rows(models));
    }
    t3
}

/// The shipped model's guided row and its detector-jittered variant.
fn guided_rows(models: &[&SightModel]) -> Vec<crate::eval::suite::Method> {
    use crate::eval::guidance::MeshSource;
    use crate::eval::suite::Method;
    vec![
        Method::new(
            format!(
                "Text + Object Img. + Guidance (ours, {} ep)",
                models[0].cfg.epoch
            ),
            0,
            MeshSource::Retrieved,
        ),
        // The node crops at a detection box centre, not at the true wrist pixel.
        Method::new(
            "Text + Object Img. + Guidance, detector-jittered wrist (sigma 5% of the image side)",
            0,
            MeshSource::Retrieved,
        )
        .with_jitter(0.05),
    ]
}

/// Table 3 by dropping conditions at sampling from the shipped model (and the scene model).
fn table3_dropped(
    models: &[&SightModel],
    scene: Option<&SightModel>,
    guided: bool,
) -> Vec<crate::eval::suite::Method> {
    use crate::eval::guidance::MeshSource;
    use crate::eval::suite::Method;
    let text_only = Method {
        drop_image: true,
        ..Method::new("Text", 0, MeshSource::None)
    };
    let image_only = Method {
        drop_text: true,
        ..Method::new("Object Img.", 0, MeshSource::None)
    };
    let mut t3 = vec![text_only];
    if let Some(s) = scene {
        let i = models.iter().position(|m| std::ptr::eq(*m, s)).unwrap_or(0);
        let ep = s.cfg.epoch;
        t3.push(Method {
            drop_text: true,
            ..Method::new(format!("Scene Img. ({ep} ep)"), i, MeshSource::None)
        });
        t3.push(image_only);
        t3.push(Method::new(
            format!("Text + Scene Img. ({ep} ep)"),
            i,
            MeshSource::None,
        ));
    } else {
        t3.push(image_only);
    }
    t3.push(Method::new("Text + Object Img.", 0, MeshSource::None));
    if guided {
        t3.extend(guided_rows(models));
    }
    t3
}

/// Table 4: guidance with each mesh source, plus the retrieved mesh with the other target.
fn table4(target: GuidanceTarget) -> crate::eval::suite::Table {
    use crate::eval::guidance::MeshSource;
    use crate::eval::suite::{Method, Table};
    Table {
        title: "Table 4: guidance mesh".into(),
        methods: vec![
            Method::new("True mesh", 0, MeshSource::Truth),
            Method::new("No guidance", 0, MeshSource::None),
            Method::new("Rand. mesh in category", 0, MeshSource::Random),
            Method::new("Retrieved mesh (ours)", 0, MeshSource::Retrieved),
            Method::new(
                match target {
                    GuidanceTarget::PredictedX0 => "Retrieved mesh, gradient on the posterior mean",
                    GuidanceTarget::PosteriorMean => "Retrieved mesh, gradient on the predicted x0",
                },
                0,
                MeshSource::Retrieved,
            )
            .with_target(match target {
                GuidanceTarget::PredictedX0 => GuidanceTarget::PosteriorMean,
                GuidanceTarget::PosteriorMean => GuidanceTarget::PredictedX0,
            }),
        ],
    }
}

/// Runs the suite and writes the report.
#[allow(clippy::too_many_arguments)]
fn finish_suite(
    a: &SuiteArgs,
    models: &[&SightModel],
    ds: &Dataset,
    db: Option<&crate::retrieval::Database>,
    classifier: &crate::eval::classifier::Classifier,
    tables: &[crate::eval::suite::Table],
    hands: &crate::hand::pair::HandPair,
    cfg: &crate::eval::suite::SuiteConfig,
) -> Result<()> {
    let rep = crate::eval::suite::run(models, ds, db, classifier, tables, hands, cfg)?;
    let machine = format!(
        "{} CPU threads, {}",
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        std::env::consts::ARCH
    );
    let header = format!(
        "# sight evaluation report

Command: `sight {}`
Machine: {machine}. Classifier: `{}` ({} classes; ground-truth accuracy train {:.3}, test {:.3}).
",
        std::env::args().skip(1).collect::<Vec<_>>().join(" "),
        a.classifier.display(),
        classifier.cfg.classes.len(),
        classifier.cfg.accuracy.0,
        classifier.cfg.accuracy.1
    );
    crate::eval::report::write(&rep, ds, hands, &a.out, &header)?;
    print!("{}", crate::eval::report::markdown(&rep, &header));
    eprintln!("report written to {}", a.out.display());
    Ok(())
}

fn parse_target(s: &str) -> Result<GuidanceTarget> {
    match s {
        "x0" => Ok(GuidanceTarget::PredictedX0),
        "mean" => Ok(GuidanceTarget::PosteriorMean),
        other => bail!("unknown guidance target '{other}' (x0 or mean)"),
    }
}

fn parse_split(s: &str) -> Result<Split> {
    match s {
        "test" => Ok(Split::Test),
        "train" => Ok(Split::Train),
        other => bail!("unknown split '{other}' (train or test)"),
    }
}

/// Runs `sight eval`.
pub fn run(a: &EvalArgs) -> Result<()> {
    let Some(c) = &a.command else {
        return run_suite(&a.suite);
    };
    match c {
        EvalCommand::Guidance(a) => run_guidance(a),
        EvalCommand::Accuracy(a) => run_accuracy(a),
        EvalCommand::Probe {
            checkpoint,
            data,
            max,
            out,
        } => {
            let model = SightModel::load(checkpoint, &PretrainedPaths::default())?;
            let ds = Dataset::open(data)?;
            let r = crate::eval::probe::run(&model, &ds, *max)?;
            let text = crate::eval::probe::markdown(&r);
            print!("{text}");
            if let Some(p) = out {
                crate::util::write_atomic(p, text.as_bytes())?;
            }
            Ok(())
        }
        EvalCommand::Classifier {
            data,
            out,
            epochs,
            seed,
        } => {
            let ds = Dataset::open(data)?;
            let ts = crate::eval::classifier::TrainSettings {
                epochs: *epochs,
                seed: *seed,
                ..Default::default()
            };
            let start = std::time::Instant::now();
            let c = crate::eval::classifier::train_on(&ds, &ts)?;
            c.save(out)?;
            println!(
                "classifier: {} classes, accuracy train {:.3}, test {:.3} ({:.0} s); saved to {}",
                c.cfg.classes.len(),
                c.cfg.accuracy.0,
                c.cfg.accuracy.1,
                start.elapsed().as_secs_f64(),
                out.display()
            );
            Ok(())
        }
        EvalCommand::Tasks {
            checkpoint,
            data,
            split,
            per_task,
            sampler,
            steps,
            seed,
            cfg_scale,
            interp,
            out,
        } => {
            let split = parse_split(split)?;
            let model = SightModel::load(checkpoint, &PretrainedPaths::default())?;
            let ds = Dataset::open(data)?;
            let settings = super::sample::settings(sampler, *steps, 0.0, *seed)?;
            let data_frames = ds.sequences(Some(split)).next().map(|s| s.frames);
            // The held-out loss needs the model's own length; data at another length (the paper's
            // 196 frames for a 48-frame model) gets only the statistics, on resampled samples.
            let mut text = match data_frames {
                Some(f) if f != model.cfg.frames => format!(
                    "held-out loss: not computed ({f}-frame data, {}-frame model; samples resampled to {f} frames)\n\n",
                    model.cfg.frames
                ),
                _ => {
                    let ex = crate::train::data::prepare_in(
                        &ds,
                        Some(split),
                        &model.cfg.layout,
                        &model.cfg.crop,
                        model.cfg.frames,
                        Some(256),
                        model.cfg.axes,
                    )?;
                    let (val, rec, vel) = crate::train::validation_loss(&model, &ex, 64)?;
                    format!(
                        "held-out loss on {} {split:?} sequences: {val:.4} (rec {rec:.4}, vel {vel:.4})\n\n",
                        ex.len()
                    )
                }
            };
            let rows = crate::eval::tasks::evaluate(
                &model, &ds, split, *per_task, &settings, *cfg_scale, *interp,
            )?;
            text += &crate::eval::tasks::markdown(&rows);
            print!("{text}");
            if let Some(p) = out {
                crate::util::write_atomic(p, text.as_bytes())?;
            }
            Ok(())
        }
    }
}
