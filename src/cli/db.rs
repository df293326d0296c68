//! `sight db`: build and query the mesh retrieval database.

use crate::data::format::Dataset;
use crate::model::{PretrainedPaths, SightModel};
use crate::retrieval::Database;
use anyhow::{Context, Result};
use std::path::PathBuf;

/// Subcommands of `sight db`.
#[derive(clap::Subcommand, Debug)]
pub enum DbCommand {
    /// Build a database from a dataset's training split with a checkpoint's encoders.
    Build {
        /// Dataset directory.
        #[arg(long)]
        data: PathBuf,
        /// Checkpoint whose encoders make the features.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// Signed-distance grid cell, metres.
        #[arg(long, default_value_t = 0.004)]
        grid_cell: f64,
        /// Minimum cosine similarity of task texts.
        #[arg(long, default_value_t = 0.9)]
        text_threshold: f64,
        /// MANO directory (MANO_RIGHT.pkl, MANO_LEFT.pkl) or one model file; must be the hand model
        /// the dataset and checkpoint record (default: the built-in hand).
        #[arg(long)]
        mano: Option<PathBuf>,
    },
    /// Retrieve the mesh for an image and a task.
    Query {
        /// Database directory.
        #[arg(long)]
        db: PathBuf,
        /// Image.
        #[arg(long)]
        image: PathBuf,
        /// Task text.
        #[arg(long)]
        task: String,
        /// Wrist pixel "X,Y" (default: the image centre).
        #[arg(long)]
        wrist: Option<String>,
        /// Checkpoint (default: the one the database was built with).
        #[arg(long)]
        checkpoint: Option<PathBuf>,
    },
}

/// Runs `sight db`.
pub fn run(c: &DbCommand) -> Result<()> {
    match c {
        DbCommand::Build {
            data,
            checkpoint,
            out,
            grid_cell,
            text_threshold,
            mano,
        } => {
            let ds = Dataset::open(data)?;
            let model = SightModel::load(checkpoint, &PretrainedPaths::default())?;
            // The grids are of objects only, but a database pairs a dataset with a checkpoint:
            // both must be of the same hand model.
            crate::hand::pair::for_run(mano.as_deref(), Some((checkpoint, &model)), Some(&ds))?;
            let start = std::time::Instant::now();
            let db =
                crate::retrieval::build(&ds, &model, checkpoint, out, *grid_cell, *text_threshold)?;
            println!(
                "{}: {} entries, {} meshes, in {:.1} s",
                out.display(),
                db.index.entries.len(),
                db.index.meshes.len(),
                start.elapsed().as_secs_f64()
            );
            Ok(())
        }
        DbCommand::Query {
            db,
            image,
            task,
            wrist,
            checkpoint,
        } => {
            let db = Database::open(db)?;
            let ck = checkpoint
                .clone()
                .unwrap_or_else(|| PathBuf::from(&db.index.checkpoint));
            let model = SightModel::load(&ck, &PretrainedPaths::default())?;
            db.require_model(&model)?;
            let img = image::open(image)
                .with_context(|| format!("cannot decode image {}", image.display()))?
                .to_rgb8();
            let w = wrist
                .as_deref()
                .map(super::sample::parse_pair)
                .transpose()?
                .unwrap_or_else(|| crate::vision::image_centre(&img));
            let start = std::time::Instant::now();
            let hit = db.query_image(&model, &img, w, task)?;
            let ms = start.elapsed().as_secs_f64() * 1e3;
            println!(
                "{}",
                serde_json::json!({"instance": hit.entry.instance, "category": hit.entry.category, "sequence": hit.entry.sequence, "task": hit.entry.task,
                    "image_score": hit.image_score, "text_score": hit.text_score, "mesh_parts": db.index.meshes[&hit.entry.instance].parts, "milliseconds": ms})
            );
            Ok(())
        }
    }
}
