//! `sight data`: inspect a dataset (check every file, preview a sequence).

use crate::data::format::Dataset;
use crate::hand::builtin::builtin;
use crate::motion::Side;
use anyhow::{Result, anyhow};
use std::path::PathBuf;

/// Subcommands of `sight data`.
#[derive(clap::Subcommand, Debug)]
pub enum DataCommand {
    /// Load every index entry, motion, image and mesh once and report the first problem.
    Check {
        /// Dataset directory.
        dir: PathBuf,
    },
    /// Render frames of one sequence side by side from its camera into a PNG.
    Preview {
        /// Dataset directory.
        #[arg(long)]
        data: PathBuf,
        /// Sequence id.
        #[arg(long)]
        id: String,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
        /// Number of frames shown.
        #[arg(long, default_value_t = 6)]
        frames: usize,
    },
}

/// Runs `sight data`.
pub fn run(c: &DataCommand) -> Result<()> {
    match c {
        DataCommand::Check { dir } => {
            let ds = Dataset::open(dir)?;
            let pb = crate::util::progress(ds.index.sequences.len() as u64, "check");
            for key in ds.index.meshes.keys() {
                ds.load_mesh(key)?;
            }
            for s in &ds.index.sequences {
                ds.load_motion(s)?;
                ds.load_image(s)?;
                pb.inc(1);
            }
            pb.finish_and_clear();
            println!(
                "{}: {} sequences and {} meshes, all readable and consistent",
                dir.display(),
                ds.index.sequences.len(),
                ds.index.meshes.len()
            );
            Ok(())
        }
        DataCommand::Preview {
            data,
            id,
            out,
            frames,
        } => {
            let ds = Dataset::open(data)?;
            let seq = ds
                .index
                .sequences
                .iter()
                .find(|s| &s.id == id)
                .ok_or_else(|| anyhow!("{}: no sequence '{id}'", data.display()))?;
            let motion = ds.load_motion(seq)?;
            let mesh = ds.load_mesh(&seq.mesh)?;
            let img = crate::render::preview::strip(
                &motion,
                &mesh.parts,
                seq.intrinsics,
                *frames,
                &builtin(Side::Right),
                &builtin(Side::Left),
            )?;
            crate::util::write_png(out, &img)?;
            println!(
                "{}: '{}', {} frames -> {}",
                seq.id,
                seq.task,
                motion.frames(),
                out.display()
            );
            Ok(())
        }
    }
}
