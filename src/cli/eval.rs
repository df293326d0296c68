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
        /// Also write the table to this Markdown file.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

/// Runs `sight eval`.
pub fn run(c: &EvalCommand) -> Result<()> {
    match c {
        EvalCommand::Tasks { checkpoint, data, split, per_task, sampler, steps, seed, out } => {
            let split = match split.as_str() {
                "test" => Split::Test,
                "train" => Split::Train,
                other => bail!("unknown split '{other}' (train or test)"),
            };
            let model = SightModel::load(checkpoint, &PretrainedPaths::default())?;
            let ds = Dataset::open(data)?;
            let ex = crate::train::data::prepare(&ds, Some(split), &model.cfg.layout, &model.cfg.crop, model.cfg.frames, Some(256))?;
            let (val, rec, vel) = crate::train::validation_loss(&model, &ex, 64)?;
            let settings = super::sample::settings(sampler, *steps, 0.0, *seed)?;
            let rows = crate::eval::tasks::evaluate(&model, &ds, split, *per_task, &settings)?;
            let mut text = format!("held-out loss on {} {split:?} sequences: {val:.4} (rec {rec:.4}, vel {vel:.4})\n\n", ex.len());
            text += &crate::eval::tasks::markdown(&rows);
            print!("{text}");
            if let Some(p) = out {
                crate::util::write_atomic(p, text.as_bytes())?;
            }
            Ok(())
        }
    }
}
