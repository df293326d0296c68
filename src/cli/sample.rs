//! `sight sample`: generate trajectories for one image and task.

use crate::diffusion::sampler::{GuidanceTarget, SampleSettings, SamplerKind};
use crate::model::infer::Request;
use crate::model::{PretrainedPaths, SightModel};
use anyhow::{Context, Result, anyhow, bail};
use std::path::PathBuf;

/// Frame of the written trajectories.
pub const WRIST_FRAME: &str = "wrist frame: axes of the input camera's optical frame (+x right, +y down, +z forward), origin at the right wrist's position in the first frame";

/// Arguments of `sight sample`.
#[derive(clap::Args, Debug)]
pub struct SampleArgs {
    /// Checkpoint directory (or its model.safetensors); default: the embedded model.
    #[arg(long, default_value = "models/default")]
    pub checkpoint: PathBuf,
    /// Input image (PNG or JPEG).
    #[arg(long)]
    pub image: PathBuf,
    /// Task text, e.g. "pour kettle"; it must match one of the model's training tasks.
    #[arg(long)]
    pub task: String,
    /// Score in [0, 1] the task text needs to match a training task (word overlap for the built-in
    /// text encoder, cosine similarity for CLIP); default: the encoder's (0.75 built-in, 0.9 CLIP).
    #[arg(long)]
    pub task_threshold: Option<f64>,
    /// Wrist pixel "X,Y" the crop is centred on (default: the image centre).
    #[arg(long)]
    pub wrist: Option<String>,
    /// Number of samples K.
    #[arg(long, default_value_t = 1)]
    pub samples: usize,
    /// Sampler: ddpm (all 1000 steps, as the paper) or ddim.
    #[arg(long, default_value = "ddim")]
    pub sampler: String,
    /// DDIM steps.
    #[arg(long, default_value_t = 50)]
    pub steps: usize,
    /// DDIM eta (0 = deterministic).
    #[arg(long, default_value_t = 0.0)]
    pub eta: f64,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Classifier-free guidance scale (default: the model's).
    #[arg(long)]
    pub cfg_scale: Option<f64>,
    /// Generate both hands.
    #[arg(long)]
    pub two_hands: bool,
    /// CLIP text model (directory or hub name) for a checkpoint trained with it.
    #[arg(long)]
    pub clip: Option<String>,
    /// SigLIP vision model (directory or hub name) for a checkpoint trained with it.
    #[arg(long)]
    pub siglip: Option<String>,
    /// MANO directory (MANO_RIGHT.pkl, MANO_LEFT.pkl) or one model file, for the output joints and
    /// the preview; must be the hand model the checkpoint records (default: the built-in hand).
    #[arg(long)]
    pub mano: Option<PathBuf>,
    /// Write the trajectories JSON here (default: stdout).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Write a PNG strip of frames of the first sample.
    #[arg(long)]
    pub preview: Option<PathBuf>,
    /// Mesh retrieval database (`sight db build`): the preview shows the retrieved object's parts
    /// instead of boxes.
    #[arg(long)]
    pub db: Option<PathBuf>,
    /// Rate (Hz) of the output frames over the paper's 6.53 s horizon (30: 196 frames), resampled
    /// from the model's frames; 0 keeps the model's own frames and rate.
    #[arg(long, default_value_t = 30.0)]
    pub output_fps: f64,
    /// How translations are interpolated when resampling (rotations are slerped).
    #[arg(long, value_enum, default_value_t = crate::motion::resample::Interp::default())]
    pub interp: crate::motion::resample::Interp,
}

/// Parses "X,Y".
pub fn parse_pair(s: &str) -> Result<(f64, f64)> {
    let v: Vec<&str> = s.split(',').collect();
    let p = |x: &str| {
        x.trim()
            .parse::<f64>()
            .map_err(|_| anyhow!("'{s}' is not X,Y"))
    };
    match v.as_slice() {
        [a, b] => {
            let (a, b) = (p(a)?, p(b)?);
            if !(a.is_finite() && b.is_finite()) {
                bail!("'{s}' is not finite");
            }
            Ok((a, b))
        }
        _ => bail!("'{s}' is not X,Y"),
    }
}

/// Sampler settings from command-line words.
pub fn settings(sampler: &str, steps: usize, eta: f64, seed: u64) -> Result<SampleSettings> {
    let kind = match sampler {
        "ddpm" => SamplerKind::Ddpm,
        "ddim" => SamplerKind::Ddim { steps, eta },
        other => bail!("unknown sampler '{other}' (ddpm or ddim)"),
    };
    Ok(SampleSettings {
        kind,
        seed,
        target: GuidanceTarget::PosteriorMean,
    })
}

/// Runs `sight sample`.
pub fn run(a: &SampleArgs) -> Result<()> {
    if !(a.output_fps.is_finite() && (0.0..=1000.0).contains(&a.output_fps)) {
        anyhow::bail!(
            "--output-fps {} is not in [0, 1000] (0: the model's own rate)",
            a.output_fps
        );
    }
    if !a.checkpoint.exists() {
        bail!(
            "no checkpoint at {}: pass --checkpoint, or train the default model as models/README.md says",
            a.checkpoint.display()
        );
    }
    let model = SightModel::load(
        &a.checkpoint,
        &PretrainedPaths {
            clip: a.clip.clone(),
            siglip: a.siglip.clone(),
        },
    )?;
    // Refused before any work: an unknown task would still get a confident forecast.
    let matched = crate::encode::task_match::TaskMatcher::for_model(&model, a.task_threshold)?
        .find(&*model.text, &a.task)?;
    if matched.task != a.task {
        eprintln!(
            "task '{}' matched the known task '{}' (score {:.2})",
            a.task, matched.task, matched.score
        );
    }
    let img = image::open(&a.image)
        .with_context(|| format!("cannot decode image {}", a.image.display()))?
        .to_rgb8();
    let hands = crate::hand::pair::for_run(a.mano.as_deref(), Some((&a.checkpoint, &model)), None)?;
    let (right, left) = (&hands.right, &hands.left);
    let wrist = a.wrist.as_deref().map(parse_pair).transpose()?;
    let mut req = Request::new(&model, &img, wrist, &matched.task);
    req.samples = a.samples;
    req.settings = settings(&a.sampler, a.steps, a.eta, a.seed)?;
    if let Some(s) = a.cfg_scale {
        req.cfg_scale = s;
    }
    req.two_hands = a.two_hands;
    let total = match req.settings.kind {
        SamplerKind::Ddpm => model.schedule.steps(),
        SamplerKind::Ddim { steps, .. } => steps.min(model.schedule.steps()),
    };
    let pb = crate::util::progress(total as u64, "denoise");
    let start = std::time::Instant::now();
    let mut motions = model.generate(&req, None, &mut |_, _| pb.inc(1))?;
    pb.finish_and_clear();
    if a.output_fps != 0.0 {
        let n = crate::motion::resample::horizon_frames(a.output_fps);
        motions = motions
            .iter()
            .map(|m| crate::motion::resample::resample(m, n, a.output_fps, a.interp))
            .collect();
    }
    let secs = start.elapsed().as_secs_f64();
    let sampler = serde_json::json!({"kind": a.sampler, "steps": total, "eta": a.eta, "seed": a.seed, "cfg_scale": req.cfg_scale, "seconds": secs});
    let mut json =
        crate::model::output::to_json(&motions, &a.task, WRIST_FRAME, sampler, right, left)?;
    json.matched_task = Some(matched.task.clone());
    json.task_score = Some(matched.score);
    // Nothing is written when any value is non-finite or absurd (a damaged model gives such).
    crate::model::sanity::check_trajectories(&json).with_context(|| {
        format!(
            "refused the answer of checkpoint {}",
            a.checkpoint.display()
        )
    })?;
    let text = serde_json::to_string(&json)?;
    match &a.out {
        Some(p) => crate::util::write_atomic(p, text.as_bytes())
            .with_context(|| format!("cannot write {}", p.display()))?,
        None => println!("{text}"),
    }
    if let Some(p) = &a.preview {
        // The wrist frame has no depth: place the first-frame wrist 0.45 m in front of the camera.
        let mut shown = motions[0].clone();
        shown.translate(&nalgebra::Vector3::new(0.0, 0.0, 0.45));
        let n_parts = shown.object.as_ref().map_or(0, |o| o.parts.len());
        let parts = match &a.db {
            Some(db) => {
                let db = crate::retrieval::Database::open(db)?;
                let centre = wrist.unwrap_or_else(|| crate::vision::image_centre(&img));
                let hit = db.query_image(&model, &img, centre, &matched.task)?;
                eprintln!(
                    "preview mesh: {} (image score {:.2})",
                    hit.entry.instance, hit.image_score
                );
                db.meshes(&hit.entry.instance)?
                    .into_iter()
                    .take(n_parts)
                    .collect()
            }
            None => {
                let cube = crate::geometry::tube::slab(
                    nalgebra::Vector3::new(-0.03, 0.0, 0.0),
                    nalgebra::Vector3::new(0.03, 0.0, 0.0),
                    0.03,
                    0.03,
                    nalgebra::Vector3::z(),
                    2,
                );
                vec![cube; n_parts]
            }
        };
        let k = crate::render::Intrinsics::from_fov(img.width(), img.height(), 1.05);
        let strip = crate::render::preview::strip(&shown, &parts, k, 6, right, left)?;
        crate::util::write_png(p, &strip)?;
    }
    eprintln!(
        "{} sample(s) of '{}' in {:.2} s ({} steps)",
        motions.len(),
        a.task,
        secs,
        total
    );
    Ok(())
}
