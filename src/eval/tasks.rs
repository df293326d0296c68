//! Task statistics: does a generated motion do what its task says? Per sequence, the object's
//! largest tilt from its first-frame orientation, the sweep of its hinge, and its largest
//! displacement; compared per task between ground truth and samples for the same images.

use crate::data::format::{Dataset, Split};
use crate::diffusion::sampler::SampleSettings;
use crate::model::SightModel;
use crate::motion::Motion;
use anyhow::Result;
use std::collections::BTreeMap;

/// Statistics of one motion.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TaskStats {
    /// Largest rotation of the base part away from its first-frame orientation, degrees.
    pub tilt_deg: f64,
    /// Range of the angle between moving and base part over the sequence, degrees (0 if rigid).
    pub hinge_deg: f64,
    /// Largest displacement of the base part from its first-frame position, cm.
    pub travel_cm: f64,
}

/// Computes [`TaskStats`] of a motion (frame-independent: everything is relative to frame 0).
pub fn stats(m: &Motion) -> TaskStats {
    let Some(o) = &m.object else {
        return TaskStats::default();
    };
    let base = &o.parts[0];
    let tilt = base
        .iter()
        .map(|p| p.rotation.angle_to(&base[0].rotation))
        .fold(0.0, f64::max);
    let travel = base
        .iter()
        .map(|p| (p.translation.vector - base[0].translation.vector).norm())
        .fold(0.0, f64::max);
    let hinge = match o.parts.get(1) {
        Some(moving) => {
            let angles: Vec<f64> = base
                .iter()
                .zip(moving)
                .map(|(b, mv)| b.rotation.angle_to(&mv.rotation))
                .collect();
            angles.iter().cloned().fold(f64::MIN, f64::max)
                - angles.iter().cloned().fold(f64::MAX, f64::min)
        }
        None => 0.0,
    };
    TaskStats {
        tilt_deg: tilt.to_degrees(),
        hinge_deg: hinge.to_degrees(),
        travel_cm: travel * 100.0,
    }
}

/// Mean statistics of one task.
#[derive(Clone, Debug, Default)]
pub struct TaskRow {
    /// Sequences evaluated.
    pub n: usize,
    /// Mean over ground truth.
    pub truth: TaskStats,
    /// Mean over generated samples.
    pub generated: TaskStats,
}

fn add(a: &mut TaskStats, b: &TaskStats, w: f64) {
    a.tilt_deg += b.tilt_deg * w;
    a.hinge_deg += b.hinge_deg * w;
    a.travel_cm += b.travel_cm * w;
}

/// For up to `per_task` sequences of each task in `split`, samples one motion from the sequence's
/// image and task (with `cfg_scale`, default the model's) and compares statistics with the ground
/// truth; samples shorter than the data are resampled to its frames with `interp`. Reports progress
/// per sequence.
pub fn evaluate(
    model: &SightModel,
    ds: &Dataset,
    split: Split,
    per_task: usize,
    settings: &SampleSettings,
    cfg_scale: Option<f64>,
    interp: crate::motion::resample::Interp,
) -> Result<BTreeMap<String, TaskRow>> {
    let chosen = super::pick_per_task(ds, split, per_task);
    let total: usize = chosen.values().map(Vec::len).sum();
    let pb = crate::util::progress(total as u64, "eval tasks");
    let mut rows = BTreeMap::new();
    for (task, seqs) in &chosen {
        let mut row = TaskRow {
            n: seqs.len(),
            ..Default::default()
        };
        for (i, s) in seqs.iter().enumerate() {
            let gt = ds.load_motion(s)?;
            let img = ds.load_image(s)?;
            let mut req = super::sequence_request(model, s, &img);
            req.settings = SampleSettings {
                seed: settings.seed + i as u64,
                ..settings.clone()
            };
            if let Some(c) = cfg_scale {
                req.cfg_scale = c;
            }
            let sampled = model.generate(&req, None, &mut |_, _| {})?;
            let w = 1.0 / seqs.len() as f64;
            add(&mut row.truth, &stats(&gt), w);
            // A model trained on fewer frames than the data is read at the data's frames, as the
            // node resamples its answers (motion::resample).
            let generated =
                crate::motion::resample::resample(&sampled[0], gt.frames(), gt.fps, interp);
            add(&mut row.generated, &stats(&generated), w);
            pb.inc(1);
        }
        rows.insert(task.clone(), row);
    }
    pb.finish_and_clear();
    Ok(rows)
}

/// The rows as a Markdown table.
pub fn markdown(rows: &BTreeMap<String, TaskRow>) -> String {
    let mut s = String::from(
        "| task | n | tilt GT (deg) | tilt gen | hinge GT (deg) | hinge gen | travel GT (cm) | travel gen |\n|---|---|---|---|---|---|---|---|\n",
    );
    for (t, r) in rows {
        s += &format!(
            "| {t} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} |\n",
            r.n,
            r.truth.tilt_deg,
            r.generated.tilt_deg,
            r.truth.hinge_deg,
            r.generated.hinge_deg,
            r.truth.travel_cm,
            r.generated.travel_cm
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motion::ObjectTrack;
    use nalgebra::{Isometry3, Vector3};

    #[test]
    fn stats_of_a_constructed_motion() {
        // Base tilts to 90 degrees about x and lifts 10 cm; the moving part sweeps 30 degrees.
        let base: Vec<Isometry3<f64>> = (0..=10)
            .map(|i| {
                Isometry3::new(
                    Vector3::new(0.0, 0.0, 0.01 * i as f64),
                    Vector3::x() * (i as f64 * 9f64).to_radians(),
                )
            })
            .collect();
        let moving: Vec<Isometry3<f64>> = base
            .iter()
            .enumerate()
            .map(|(i, b)| b * Isometry3::rotation(Vector3::z() * (i as f64 * 3f64).to_radians()))
            .collect();
        let m = Motion {
            fps: 30.0,
            hands: vec![],
            object: Some(ObjectTrack {
                parts: vec![base, moving],
            }),
        };
        let s = stats(&m);
        assert!((s.tilt_deg - 90.0).abs() < 1e-6);
        assert!((s.travel_cm - 10.0).abs() < 1e-6);
        assert!((s.hinge_deg - 30.0).abs() < 1e-6);
    }
}
