//! `sight eval`: evaluate a checkpoint on a dataset.

use crate::data::format::{Dataset, Split};
use crate::model::{PretrainedPaths, SightModel};
use anyhow::{Result, bail};
use std::path::PathBuf;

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
        /// Also write the table to this Markdown file.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// ID / IV / CR with no guidance and with guidance on the retrieved, a random and the true mesh.
    Guidance(GuidanceArgs),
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
}

fn run_guidance(a: &GuidanceArgs) -> Result<()> {
    let model = SightModel::load(&a.checkpoint, &PretrainedPaths::default())?;
    let ds = Dataset::open(&a.data)?;
    let db = crate::retrieval::Database::open(&a.db)?;
    db.require_model(&model)?;
    let mut settings = if a.steps == 0 {
        super::sample::settings("ddpm", 0, 0.0, a.seed)?
    } else {
        super::sample::settings("ddim", a.steps, 0.0, a.seed)?
    };
    settings.target = match a.target.as_str() {
        "x0" => crate::diffusion::sampler::GuidanceTarget::PredictedX0,
        "mean" => crate::diffusion::sampler::GuidanceTarget::PosteriorMean,
        other => bail!("unknown guidance target '{other}' (x0 or mean)"),
    };
    let cfg = crate::eval::guidance::AblationConfig {
        per_task: a.per_task,
        settings,
        scale: a.scale,
        start: a.start,
        voxel: 0.005,
        exact: a.exact,
    };
    let res = crate::eval::guidance::run(&model, &ds, &db, &cfg)?;
    let text = crate::eval::guidance::markdown(&res);
    print!("{text}");
    if let Some(p) = &a.out {
        crate::util::write_atomic(p, text.as_bytes())?;
    }
    Ok(())
}

/// Runs `sight eval`.
pub fn run(c: &EvalCommand) -> Result<()> {
    match c {
        EvalCommand::Guidance(a) => run_guidance(a),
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
            out,
        } => {
            let split = match split.as_str() {
                "test" => Split::Test,
                "train" => Split::Train,
                other => bail!("unknown split '{other}' (train or test)"),
            };
            let model = SightModel::load(checkpoint, &PretrainedPaths::default())?;
            let ds = Dataset::open(data)?;
            let ex = crate::train::data::prepare(
                &ds,
                Some(split),
                &model.cfg.layout,
                &model.cfg.crop,
                model.cfg.frames,
                Some(256),
            )?;
            let (val, rec, vel) = crate::train::validation_loss(&model, &ex, 64)?;
            let settings = super::sample::settings(sampler, *steps, 0.0, *seed)?;
            let rows =
                crate::eval::tasks::evaluate(&model, &ds, split, *per_task, &settings, *cfg_scale)?;
            let mut text = format!(
                "held-out loss on {} {split:?} sequences: {val:.4} (rec {rec:.4}, vel {vel:.4})\n\n",
                ex.len()
            );
            text += &crate::eval::tasks::markdown(&rows);
            print!("{text}");
            if let Some(p) = out {
                crate::util::write_atomic(p, text.as_bytes())?;
            }
            Ok(())
        }
    }
}
