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
        /// MANO directory (MANO_RIGHT.pkl, MANO_LEFT.pkl); required when the dataset was made
        /// with MANO (converted datasets), whose fingerprint it must match.
        #[arg(long)]
        mano: Option<PathBuf>,
        /// Largest preview tile width, pixels (real images are scaled down to it).
        #[arg(long, default_value_t = 480)]
        tile_width: u32,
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
            mano,
            tile_width,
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
            let recorded = ds.index.hand_model();
            let (right, left) = match mano {
                Some(dir) => {
                    let pair = crate::data::converters::ManoPair::load(Some(dir))?;
                    crate::hand::model_id::require_same(
                        (&format!("the dataset {}", data.display()), &recorded),
                        ("--mano", &pair.id),
                    )?;
                    (pair.right, pair.left)
                }
                None if recorded != crate::hand::model_id::HandModelId::Builtin => {
                    return Err(anyhow!(
                        "{}: the dataset was made with {recorded}; pass its --mano DIR so the preview draws that hand",
                        data.display()
                    ));
                }
                None => (builtin(Side::Right), builtin(Side::Left)),
            };
            let first = ds.load_image(seq)?;
            let k = scaled(seq.intrinsics, *tile_width);
            let img = crate::render::preview::strip_over_image(
                &motion,
                &mesh.parts,
                k,
                &first,
                *frames,
                &right,
                &left,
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

/// Intrinsics of the same camera for an image at most `max_width` pixels wide.
fn scaled(k: crate::render::Intrinsics, max_width: u32) -> crate::render::Intrinsics {
    if k.width <= max_width.max(16) {
        return k;
    }
    let s = max_width.max(16) as f64 / k.width as f64;
    crate::render::Intrinsics {
        fx: k.fx * s,
        fy: k.fy * s,
        cx: k.cx * s,
        cy: k.cy * s,
        width: max_width.max(16),
        height: ((k.height as f64 * s).round() as u32).max(1),
    }
}
