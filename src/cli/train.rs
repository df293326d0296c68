//! `sight train`: train a model on a dataset.

use crate::model::PretrainedPaths;
use crate::train::{TrainConfig, train};
use anyhow::{Context, Result};
use std::path::PathBuf;

/// Arguments of `sight train`.
#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// Dataset directory.
    #[arg(long)]
    pub data: PathBuf,
    /// Checkpoint directory (model.safetensors, config.json, optimizer state, train_log.csv).
    #[arg(long)]
    pub out: PathBuf,
    /// Training settings as JSON (fields of TrainConfig; missing fields take defaults).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override: epochs.
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Override: batch size.
    #[arg(long)]
    pub batch: Option<usize>,
    /// Override: network family (sight, mdm, motiondiffuse, remodiffuse, text2hoi).
    #[arg(long, value_enum)]
    pub arch: Option<crate::denoiser::Arch>,
    /// Condition a baseline on the crop image as well (the paper's "-I" variants).
    #[arg(long)]
    pub image_cond: bool,
    /// Conditions to train on: both (text and image), text or image (one model per row of the
    /// paper's Table 3).
    #[arg(long, value_enum)]
    pub cond: Option<crate::train::CondSet>,
    /// Override: size preset (small or paper).
    #[arg(long)]
    pub preset: Option<String>,
    /// Override: stop after this many minutes.
    #[arg(long)]
    pub max_minutes: Option<f64>,
    /// Continue from the checkpoint in --out.
    #[arg(long)]
    pub resume: bool,
    /// MANO directory (MANO_RIGHT.pkl, MANO_LEFT.pkl) or one model file: must be the hand model the
    /// dataset records; the checkpoint records it (default: the built-in hand).
    #[arg(long)]
    pub mano: Option<PathBuf>,
}

/// Runs `sight train`.
pub fn run(a: &TrainArgs) -> Result<()> {
    let mut tc: TrainConfig = match &a.config {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read {}", p.display()))?;
            serde_json::from_str(&text)
                .with_context(|| format!("{}: invalid training config", p.display()))?
        }
        None => TrainConfig::default(),
    };
    if let Some(e) = a.epochs {
        tc.epochs = e;
    }
    if let Some(b) = a.batch {
        tc.batch = b;
    }
    if let Some(arch) = a.arch {
        tc.arch = arch;
    }
    if a.image_cond {
        tc.image_cond = true;
    }
    if let Some(c) = a.cond {
        tc.cond = c;
    }
    if let Some(p) = &a.preset {
        tc.preset = p.clone();
    }
    if a.max_minutes.is_some() {
        tc.max_minutes = a.max_minutes;
    }
    let ds = crate::data::format::Dataset::open(&a.data)?;
    let hands = crate::hand::pair::for_run(a.mano.as_deref(), None, Some(&ds))?;
    eprintln!("hand model: {}", hands.id);
    let logs = train(&a.data, &a.out, &tc, a.resume, &PretrainedPaths::default())?;
    if let Some(last) = logs.last() {
        println!(
            "trained {} epochs ({} steps) in {:.1} min; last train loss {:.4}{}; checkpoint {}",
            last.epoch,
            last.step,
            last.seconds / 60.0,
            last.train.0,
            last.val
                .map_or(String::new(), |v| format!(", validation loss {:.4}", v.0)),
            a.out.display()
        );
    }
    Ok(())
}
