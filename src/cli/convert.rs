//! `sight convert hoi4d|h2o`: a released dataset into the dataset format (docs/datasets.md).

use crate::data::converters::{ManoPair, Options, ShortPolicy, WindowPolicy, h2o, hoi4d};
use anyhow::{Result, anyhow};
use std::path::PathBuf;

/// Options both converters take.
#[derive(clap::Args, Debug)]
pub struct CommonArgs {
    /// The dataset's root folder, as released (and, for HOI4D, with the videos decoded).
    pub root: PathBuf,
    /// Folder holding MANO_RIGHT.pkl and MANO_LEFT.pkl (required: the wrists need J0(betas)).
    #[arg(long)]
    pub mano: Option<PathBuf>,
    /// Output dataset folder; it must not exist, and appears only when the conversion is complete.
    #[arg(long)]
    pub out: PathBuf,
    /// HOI4D: lines '<C<cat>/N<inst> or a sequence path> train|test' replacing the instance
    /// split rule. H2O: the folder holding action_train.txt and action_val.txt.
    #[arg(long)]
    pub split_file: Option<PathBuf>,
    /// Frames per sample (the model's F).
    #[arg(long, default_value_t = crate::motion::DEFAULT_FRAMES)]
    pub frames: usize,
    /// Frame rate of the samples (the model's rate), Hz.
    #[arg(long, default_value_t = crate::motion::DEFAULT_FPS)]
    pub fps: f64,
    /// Fail at the first skipped sample instead of reporting it and going on.
    #[arg(long)]
    pub strict: bool,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// A stretch shorter than one window: one sample holding its last frame, or none.
    #[arg(long, value_enum, default_value_t = ShortPolicy::Hold)]
    pub short: ShortPolicy,
    /// Which windows of a longer stretch become samples (default: all for HOI4D, the first
    /// for H2O, whose split rows are one sample each).
    #[arg(long, value_enum)]
    pub windows: Option<WindowPolicy>,
}

/// HOI4D's options.
#[derive(clap::Args, Debug)]
pub struct Hoi4dArgs {
    #[command(flatten)]
    common: CommonArgs,
    /// The laptop group's action word.
    #[arg(long, default_value = "open/close")]
    laptop_action: String,
    /// Part labels of a category, `CATEGORY=BASE[,MOVING]` (repeatable), e.g. `pliers=pliersright,pliersleft`.
    #[arg(long = "labels")]
    labels: Vec<String>,
    /// Largest angle between the mobility file's hinge and the one fitted from the part poses, degrees.
    #[arg(long, default_value_t = 10.0)]
    hinge_tolerance: f64,
    /// Frame rate of a sequence whose action/color.json gives no duration.
    #[arg(long, default_value_t = 15.0)]
    source_fps: f64,
}

/// H2O's options.
#[derive(clap::Args, Debug)]
pub struct H2oArgs {
    #[command(flatten)]
    common: CommonArgs,
    /// Frame rate of the recordings.
    #[arg(long, default_value_t = 30.0)]
    source_fps: f64,
}

/// `sight convert` subcommands.
#[derive(clap::Subcommand, Debug)]
pub enum ConvertCommand {
    /// Convert HOI4D (the paper's ten category-task groups, right hand).
    Hoi4d(Hoi4dArgs),
    /// Convert H2O (egocentric camera, both hands, the official split).
    H2o(H2oArgs),
}

fn options(c: &CommonArgs) -> Result<Options> {
    if c.frames < 2 || !(c.fps.is_finite() && c.fps > 0.0) {
        return Err(anyhow!("--frames must be at least 2 and --fps positive"));
    }
    Ok(Options {
        frames: c.frames,
        fps: c.fps,
        strict: c.strict,
        threads: c
            .threads
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get())),
        split_file: c.split_file.clone(),
        short: c.short,
        windows: c.windows,
    })
}

/// Runs `sight convert`.
pub fn run(c: &ConvertCommand) -> Result<()> {
    let (common, result) = match c {
        ConvertCommand::Hoi4d(a) => {
            let mut labels = Vec::new();
            for l in &a.labels {
                let (cat, parts) = l
                    .split_once('=')
                    .ok_or_else(|| anyhow!("--labels '{l}': expected CATEGORY=BASE[,MOVING]"))?;
                let mut p = parts.split(',');
                let base = p.next().unwrap_or("").trim().to_string();
                if base.is_empty() {
                    return Err(anyhow!("--labels '{l}': the base label is empty"));
                }
                labels.push((
                    cat.trim().to_string(),
                    base,
                    p.next().map(|m| m.trim().to_string()),
                ));
            }
            if !(a.hinge_tolerance.is_finite() && a.hinge_tolerance > 0.0) {
                return Err(anyhow!("--hinge-tolerance must be positive"));
            }
            let h = hoi4d::Hoi4dOptions {
                laptop_action: a.laptop_action.clone(),
                labels,
                hinge_angle_tol: a.hinge_tolerance.to_radians(),
                default_fps: a.source_fps,
                ..Default::default()
            };
            let opts = options(&a.common)?;
            let mano = ManoPair::load(a.common.mano.as_deref())?;
            (
                &a.common,
                hoi4d::convert(&a.common.root, &mano, &a.common.out, &opts, &h),
            )
        }
        ConvertCommand::H2o(a) => {
            let opts = options(&a.common)?;
            let mano = ManoPair::load(a.common.mano.as_deref())?;
            let h = h2o::H2oOptions {
                source_fps: a.source_fps,
            };
            (
                &a.common,
                h2o::convert(&a.common.root, &mano, &a.common.out, &opts, &h),
            )
        }
    };
    let (path, report) = result?;
    println!("{}", report.summary());
    if report.out_of_scope > 0 {
        println!(
            "{} sequences or rows outside the conversion (not one of the paper's groups, or H2O's unlabelled test split)",
            report.out_of_scope
        );
    }
    println!("{} -> {}", common.root.display(), path.display());
    Ok(())
}
