//! `sight sample`: generate trajectories for one image and task.

use crate::data::format::{Dataset, SequenceInfo};
use crate::diffusion::sampler::{GuidanceTarget, SampleSettings, SamplerKind};
use crate::geometry::mesh::Mesh;
use crate::model::infer::Request;
use crate::model::{PretrainedPaths, SightModel};
use crate::motion::Side;
use crate::render::overlay::{Anchor, View};
use anyhow::{Context, Result, anyhow, bail};
use std::path::{Path, PathBuf};

/// Frame of the written trajectories.
pub const WRIST_FRAME: &str = "wrist frame: axes of the input camera's optical frame (+x right, +y down, +z forward), origin at the right wrist's position in the first frame";

/// Arguments of `sight sample`.
#[derive(clap::Args, Debug)]
pub struct SampleArgs {
    /// Checkpoint directory (or its model.safetensors); default: the embedded model.
    #[arg(long, default_value = "models/default")]
    pub checkpoint: PathBuf,
    /// Input image (PNG or JPEG); default with `--id`: the sequence's image.
    #[arg(long, required_unless_present = "id")]
    pub image: Option<PathBuf>,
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
    /// Write a PNG of the first sample: its first frame and paths over the input image, beside six
    /// of its frames.
    #[arg(long)]
    pub preview: Option<PathBuf>,
    /// Camera intrinsics "FX,FY,CX,CY" (pixels) of the input image, for the preview (default: the
    /// sequence's with `--id`, else a 60 degree field of view, said so in the caption).
    #[arg(long)]
    pub intrinsics: Option<String>,
    /// Depth (metres along the optical axis) at which the preview puts the wrist, on the ray
    /// through the wrist pixel (default 0.36, the synthetic world's median; with `--id` the true
    /// wrist anchors the preview unless this is given).
    #[arg(long)]
    pub wrist_depth: Option<f64>,
    /// Dataset directory of `--id`.
    #[arg(long, requires = "id")]
    pub data: Option<PathBuf>,
    /// A sequence of `--data` whose image this is: its image, wrist pixel and intrinsics are the
    /// defaults, its true first-frame wrist anchors the preview, and its ground truth is drawn.
    #[arg(long, requires = "data")]
    pub id: Option<String>,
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

/// A dataset sequence named by `--data` and `--id`.
struct Sequence {
    ds: Dataset,
    info: SequenceInfo,
}

impl Sequence {
    fn open(dir: &Path, id: &str) -> Result<Sequence> {
        let ds = Dataset::open(dir)?;
        let info = ds
            .index
            .sequences
            .iter()
            .find(|s| s.id == id)
            .cloned()
            .ok_or_else(|| anyhow!("{}: no sequence '{id}'", dir.display()))?;
        Ok(Sequence { ds, info })
    }

    /// The right wrist's pixel (the first hand's without a right hand).
    fn wrist_px(&self) -> Option<(f64, f64)> {
        let w = &self.info.wrist_px;
        w.iter()
            .find(|p| p.side == Side::Right)
            .or(w.first())
            .map(|p| (p.u, p.v))
    }

    /// The sequence's intrinsics, scaled to `img` (the image given may be a resized copy).
    fn intrinsics_for(&self, img: &image::RgbImage) -> [f64; 4] {
        let k = &self.info.intrinsics;
        let (sx, sy) = (
            img.width() as f64 / k.width.max(1) as f64,
            img.height() as f64 / k.height.max(1) as f64,
        );
        [k.fx * sx, k.fy * sy, k.cx * sx, k.cy * sy]
    }
}

/// The object meshes the preview poses: the parts of the mesh `--db` retrieves, else boxes.
fn preview_parts(
    a: &SampleArgs,
    model: &SightModel,
    img: &image::RgbImage,
    wrist: Option<(f64, f64)>,
    first: &crate::motion::Motion,
    task: &str,
) -> Result<Vec<Mesh>> {
    let n_parts = first.object.as_ref().map_or(0, |o| o.parts.len());
    Ok(match &a.db {
        Some(db) => {
            let db = crate::retrieval::Database::open(db)?;
            let centre = wrist.unwrap_or_else(|| crate::vision::image_centre(img));
            let hit = db.query_image(model, img, centre, task)?;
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
    })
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
    // The preview's numbers are checked before the model runs, not after.
    let intrinsics = a
        .intrinsics
        .as_deref()
        .map(crate::render::overlay::parse_intrinsics)
        .transpose()?;
    if let Some(d) = a.wrist_depth
        && !(d.is_finite() && d > 0.0)
    {
        return Err(crate::render::overlay::OverlayError::Depth(d).into());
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
    let seq = match (&a.data, &a.id) {
        (Some(dir), Some(id)) => Some(Sequence::open(dir, id)?),
        _ => None,
    };
    let image_path = match (&a.image, &seq) {
        (Some(p), _) => p.clone(),
        (None, Some(s)) => s.ds.root.join(&s.info.image),
        (None, None) => bail!("pass --image, or --data and --id"),
    };
    let img = image::open(&image_path)
        .with_context(|| format!("cannot decode image {}", image_path.display()))?
        .to_rgb8();
    let hands = crate::hand::pair::for_run(a.mano.as_deref(), Some((&a.checkpoint, &model)), None)?;
    let (right, left) = (&hands.right, &hands.left);
    let wrist = match (a.wrist.as_deref(), &seq) {
        (Some(w), _) => Some(parse_pair(w)?),
        (None, Some(s)) => s.wrist_px(),
        (None, None) => None,
    };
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
    // As the node does: the answer frame's origin is the first-frame right wrist by definition,
    // and a sample puts it there only approximately.
    let motions: Vec<_> = motions
        .iter()
        .map(crate::motion::normalize::answer_frame)
        .collect();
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
        let parts = preview_parts(a, &model, &img, wrist, &motions[0], &matched.task)?;
        let truth = match &seq {
            Some(s) => {
                crate::hand::model_id::require_same(
                    (
                        &format!("the dataset {}", s.ds.root.display()),
                        &s.ds.index.hand_model(),
                    ),
                    ("the preview's hand", &hands.id),
                )?;
                Some(s.ds.load_motion(&s.info)?)
            }
            None => None,
        };
        let given = intrinsics.or_else(|| seq.as_ref().map(|s| s.intrinsics_for(&img)));
        // A true first-frame wrist anchors the answer as the node's wrist pose does; else the
        // origin goes on the ray through the wrist pixel at the assumed depth.
        let true_wrist = truth
            .as_ref()
            .filter(|_| a.wrist_depth.is_none())
            .and_then(|t| t.hand(Side::Right).or(t.hands.first()))
            .and_then(|h| h.wrist.first().copied());
        let anchor = match true_wrist {
            Some(_) => Anchor::Camera,
            None => Anchor::WristOrigin {
                wrist_px: wrist.unwrap_or_else(|| crate::vision::image_centre(&img)),
                depth: a
                    .wrist_depth
                    .unwrap_or(crate::render::overlay::DEFAULT_WRIST_DEPTH),
            },
        };
        let view = View::new(img.width(), img.height(), given, anchor)?.legible();
        let mut shown = motions[0].clone();
        shown.translate(&true_wrist.unwrap_or_else(nalgebra::Vector3::zeros));
        let panel = crate::render::overlay::overlay(
            &img,
            &shown,
            &parts,
            &view,
            truth.as_ref(),
            right,
            left,
        )?;
        // The frames from the same camera, the answer placed as in the overlay.
        shown.translate(&view.origin());
        let all = crate::render::preview::beside_overlay(
            &panel,
            &shown,
            &parts,
            view.intrinsics,
            right,
            left,
        )?;
        crate::util::write_png(p, &all)?;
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
