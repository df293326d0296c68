//! Answers that cannot be right are never handed out: every generated trajectory is checked for
//! finite, plausible values before it is written or published, and a checkpoint is checked at
//! load by generating from canned inputs (a weight damaged into a huge but finite value, such as
//! one flipped exponent bit, passes the loader's finiteness test but not this one).

use super::SightModel;
use super::infer::Request;
use super::output::{PoseJson, TrajectoriesJson};
use crate::diffusion::sampler::{GuidanceTarget, SampleSettings, SamplerKind};
use crate::motion::Motion;
use anyhow::{Result, bail};

/// The error of an answer that failed [`check_trajectories`] (the node counts these apart).
#[derive(Debug, thiserror::Error)]
#[error("refused an implausible answer: {0}")]
pub struct Implausible(pub String);

/// Largest plausible position in an answer, metres from its frame's origin. Answers anchored at
/// a wrist pose are at most `max_wrist_distance` (10 m by default) plus the motion's reach away;
/// anything beyond this comes from a broken model, not a hand.
pub const MAX_POSITION: f64 = 100.0;

fn position(p: &[f64; 3], what: &dyn Fn() -> String) -> Result<()> {
    if p.iter().any(|v| !v.is_finite()) {
        bail!("{} is not finite: {p:?}", what());
    }
    let n = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
    if n > MAX_POSITION {
        bail!(
            "{} is {n:.3e} m from the origin (more than {MAX_POSITION} m)",
            what()
        );
    }
    Ok(())
}

fn quaternion(q: &[f64; 4], what: &dyn Fn() -> String) -> Result<()> {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !n.is_finite() || (n - 1.0).abs() > 1e-3 {
        bail!("{} is not a unit quaternion: {q:?}", what());
    }
    Ok(())
}

fn pose(p: &PoseJson, what: &dyn Fn() -> String) -> Result<()> {
    position(&p.position, &|| format!("{} position", what()))?;
    quaternion(&p.orientation, &|| format!("{} orientation", what()))
}

/// Checks every value of a trajectories answer: finite positions within [`MAX_POSITION`], unit
/// quaternions, finite betas. The error names the sample, hand or part, frame and field.
pub fn check_trajectories(json: &TrajectoriesJson) -> Result<()> {
    if !json.fps.is_finite() || json.fps <= 0.0 {
        bail!("the answer's frame rate {} is not positive", json.fps);
    }
    for (si, s) in json.samples.iter().enumerate() {
        for h in &s.hands {
            let side = format!("{:?}", h.side).to_lowercase();
            if h.betas.iter().any(|b| !b.is_finite()) {
                bail!("sample {si}, {side} hand: betas are not finite");
            }
            for (f, fr) in h.frames.iter().enumerate() {
                let at = || format!("sample {si}, {side} hand, frame {f}");
                pose(&fr.wrist, &|| format!("{}: wrist", at()))?;
                for (j, q) in fr.joint_rotations.iter().enumerate() {
                    quaternion(q, &|| format!("{}: joint rotation {}", at(), j + 1))?;
                }
                for (j, p) in fr.joints.iter().enumerate() {
                    position(p, &|| format!("{}: joint {j}", at()))?;
                }
            }
        }
        for (pi, part) in s.object.iter().flat_map(|o| o.parts.iter()).enumerate() {
            for (f, p) in part.iter().enumerate() {
                pose(p, &|| format!("sample {si}, object part {pi}, frame {f}"))?;
            }
        }
    }
    Ok(())
}

/// Checks a generated motion's wrist paths, rotations, betas and object poses the same way.
pub fn check_motion(m: &Motion) -> Result<()> {
    for h in &m.hands {
        let side = format!("{:?}", h.side).to_lowercase();
        if h.betas.iter().any(|b| !b.is_finite()) {
            bail!("{side} hand: betas are not finite");
        }
        for (f, w) in h.wrist.iter().enumerate() {
            position(&[w.x, w.y, w.z], &|| {
                format!("{side} hand, frame {f}: wrist")
            })?;
        }
        for (f, rs) in h.rotations.iter().enumerate() {
            if rs.iter().any(|r| r.matrix().iter().any(|v| !v.is_finite())) {
                bail!("{side} hand, frame {f}: a joint rotation is not finite");
            }
        }
    }
    for (pi, part) in m.object.iter().flat_map(|o| o.parts.iter()).enumerate() {
        for (f, p) in part.iter().enumerate() {
            let v = p.translation.vector;
            position(&[v.x, v.y, v.z], &|| {
                format!("object part {pi}, frame {f}: position")
            })?;
            if p.rotation.coords.iter().any(|c| !c.is_finite()) {
                bail!("object part {pi}, frame {f}: the orientation is not finite");
            }
        }
    }
    Ok(())
}

/// Generates from canned inputs (a smooth synthetic image, each task the model knows, at most 12,
/// DDIM with 3 steps, so the noisiest, a middle and a late timestep are all evaluated) and checks
/// every value, so a checkpoint whose weights give non-finite or absurd answers is refused at
/// load rather than answering with them.
pub fn canary(model: &SightModel) -> Result<()> {
    let img = image::RgbImage::from_fn(96, 96, |x, y| {
        image::Rgb([(x * 2 + 40) as u8, (y * 2 + 30) as u8, ((x + y) + 60) as u8])
    });
    let mut tasks: Vec<(&str, bool)> = model
        .cfg
        .tasks
        .iter()
        .take(12)
        .map(|(t, i)| (t.as_str(), i.articulated))
        .collect();
    if tasks.is_empty() {
        tasks.push(("pour kettle", false));
    }
    // A canned object for Text2HOI (others ignore it): a 4 x 4 x 4 grid, 10 cm on a side.
    let object: Vec<f32> = (0..crate::denoiser::text2hoi::POINTS)
        .flat_map(|i| {
            let c = |k: usize| ((i / 4usize.pow(k as u32)) % 4) as f32 * 0.033 - 0.05;
            [c(0), c(1), c(2), 0.0]
        })
        .collect();
    let reqs: Vec<Request> = tasks
        .iter()
        .map(|&(t, articulated)| {
            let mut r = Request::new(model, &img, None, t);
            r.object = Some(&object);
            r.settings = SampleSettings {
                kind: SamplerKind::Ddim { steps: 3, eta: 0.0 },
                seed: 0,
                target: GuidanceTarget::PredictedX0,
            };
            r.articulated = Some(articulated);
            // The refiner needs the model's hands, which a MANO model gets only after loading.
            r.refine = model.cfg.hand_model() == crate::hand::model_id::HandModelId::Builtin;
            r
        })
        .collect();
    let none = vec![None; reqs.len()];
    let out = model.generate_batch(&reqs, &none, &mut |_, _| {})?;
    for ((task, _), motions) in tasks.iter().zip(&out) {
        for m in motions {
            check_motion(m).map_err(|e| {
                anyhow::anyhow!(
                    "a test generation for '{task}' from a canned image gives an implausible answer ({e}): \
                     the weights are damaged or the training diverged"
                )
            })?;
        }
    }
    Ok(())
}
