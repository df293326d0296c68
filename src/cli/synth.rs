//! `sight synth`: write a synthetic dataset.

use crate::data::synth::{SynthConfig, generate};
use anyhow::Result;
use std::path::PathBuf;

/// Arguments of `sight synth`.
#[derive(clap::Args, Debug)]
pub struct SynthArgs {
    /// Output dataset directory (created; existing files of the same names are replaced).
    #[arg(long)]
    pub out: PathBuf,
    /// Number of sequences.
    #[arg(long, default_value_t = 2000)]
    pub sequences: usize,
    /// Master seed: the same seed and settings give the same dataset.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Frames per sequence (F).
    #[arg(long, default_value_t = crate::motion::DEFAULT_FRAMES)]
    pub frames: usize,
    /// Frame rate, Hz: the scripted motions span the same seconds whatever the frame count, so
    /// fewer frames at a lower rate give the same motion, sampled more coarsely.
    #[arg(long, default_value_t = crate::motion::DEFAULT_FPS)]
    pub fps: f64,
    /// Image width and height, pixels.
    #[arg(long, default_value_t = 256)]
    pub image_size: u32,
    /// Object instances per category (split about 3:1 into train and test).
    #[arg(long, default_value_t = 16)]
    pub instances: usize,
    /// A right-hand MANO file; without it the built-in hands are used.
    #[arg(long)]
    pub mano: Option<PathBuf>,
    /// A left-hand MANO file (for two-hand sequences when --mano is given).
    #[arg(long)]
    pub mano_left: Option<PathBuf>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
}

/// Runs `sight synth`.
pub fn run(a: &SynthArgs) -> Result<()> {
    let mut cfg = SynthConfig {
        sequences: a.sequences,
        seed: a.seed,
        frames: a.frames,
        fps: a.fps,
        image_size: a.image_size,
        instances: a.instances,
        ..SynthConfig::default()
    };
    if let Some(t) = a.threads {
        cfg.threads = t;
    }
    cfg.mano = a.mano.clone().map(|r| (r, a.mano_left.clone()));
    let start = std::time::Instant::now();
    let ds = generate(&a.out, &cfg)?;
    let train = ds
        .sequences(Some(crate::data::format::Split::Train))
        .count();
    println!(
        "wrote {} sequences ({} train, {} test) and {} object instances to {} in {:.1} s; contact sheet: {}",
        ds.index.sequences.len(),
        train,
        ds.index.sequences.len() - train,
        ds.index.meshes.len(),
        a.out.display(),
        start.elapsed().as_secs_f64(),
        a.out.join("contact_sheet.png").display()
    );
    Ok(())
}
