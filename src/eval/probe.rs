//! Linear probes: what a model's crop features know about the present.
//!
//! Ridge regression from features of the training split's crops to quantities of the first
//! frame, scored on the test split against predicting the training mean: the object's offset from
//! the right wrist (camera axes, mm), the wrist's orientation (6D, reported as the angle of the
//! recovered rotation, degrees), and the table's up direction in camera axes (the object base's
//! z axis at the first frame, where every object stands on the table; degrees). The same probe
//! over the crop's own pixels (downsampled) says what the crop contains at all, so a feature that
//! falls short of it has lost information the pixels carry. Beside it, how much of the object
//! the crop holds (the share of its vertices that project inside the crop square).

use crate::data::format::{Dataset, SequenceInfo, Split};
use crate::model::SightModel;
use crate::motion::Side;
use crate::motion::rotation::{rot6d_from_rotation, rotation_from_rot6d};
use crate::train::data::crop_centre;
use anyhow::{Result, anyhow, bail};
use candle_core::{DType, Device, Tensor};
use nalgebra::{DMatrix, Vector3};
use serde::Serialize;

/// What the probes predict, per sequence.
#[derive(Clone, Debug)]
struct Targets {
    offset: Vector3<f64>,
    rot6d: [f64; 6],
    up: Vector3<f64>,
    in_crop: f64,
    task: usize,
    base: nalgebra::Rotation3<f64>,
}

fn targets(ds: &Dataset, s: &SequenceInfo, scale: f64, task: usize) -> Result<Targets> {
    let m = ds.load_motion(s)?;
    let h = m
        .hand(Side::Right)
        .or(m.hands.first())
        .ok_or_else(|| anyhow!("sequence {}: no hand", s.id))?;
    let base = m
        .object
        .as_ref()
        .and_then(|o| o.parts.first())
        .and_then(|p| p.first())
        .ok_or_else(|| anyhow!("sequence {}: no object", s.id))?;
    let mesh = ds.load_mesh(&s.mesh)?;
    let k = &s.intrinsics;
    let (u0, v0) = crop_centre(s);
    let half = scale * k.width.min(k.height) as f64 / 2.0;
    let (mut inside, mut total) = (0usize, 0usize);
    for (p, part) in mesh.parts.iter().enumerate() {
        let pose = m
            .object
            .as_ref()
            .and_then(|o| o.parts.get(p))
            .and_then(|q| q.first())
            .copied()
            .unwrap_or(*base);
        for v in &part.vertices {
            let c = pose * nalgebra::Point3::from(*v);
            total += 1;
            if c.z > 1e-3 {
                let (u, w) = (k.fx * c.x / c.z + k.cx, k.fy * c.y / c.z + k.cy);
                inside += usize::from((u - u0).abs() <= half && (w - v0).abs() <= half);
            }
        }
    }
    Ok(Targets {
        offset: base.translation.vector - h.wrist[0],
        rot6d: rot6d_from_rotation(&h.rotations[0][0]),
        up: base
            .rotation
            .to_rotation_matrix()
            .matrix()
            .column(2)
            .into_owned(),
        in_crop: inside as f64 / total.max(1) as f64,
        task,
        base: base.rotation.to_rotation_matrix(),
    })
}

/// Ridge regression `W` (with a bias row) from rows `x` `(N, D)` to `y` `(N, T)`.
fn ridge(x: &DMatrix<f64>, y: &DMatrix<f64>, lambda: f64) -> Result<DMatrix<f64>> {
    let xb = x.clone().insert_column(x.ncols(), 1.0);
    let mut a = xb.transpose() * &xb;
    for i in 0..x.ncols() {
        a[(i, i)] += lambda;
    }
    let b = xb.transpose() * y;
    a.cholesky()
        .map(|c| c.solve(&b))
        .ok_or_else(|| anyhow!("the probe's normal equations are singular"))
}

fn predict(w: &DMatrix<f64>, x: &DMatrix<f64>) -> DMatrix<f64> {
    x.clone().insert_column(x.ncols(), 1.0) * w
}

/// One probe's test error beside the training mean's.
#[derive(Clone, Debug, Serialize)]
pub struct ProbeRow {
    /// The quantity.
    pub target: String,
    /// Its unit.
    pub unit: String,
    /// The features probed.
    pub features: String,
    /// Mean test error of the probe.
    pub probe: f64,
    /// Mean test error of the training mean.
    pub mean: f64,
}

fn angle_between(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    let (na, nb) = (a.norm(), b.norm());
    if na < 1e-12 || nb < 1e-12 {
        return 180.0;
    }
    (a.dot(b) / (na * nb)).clamp(-1.0, 1.0).acos().to_degrees()
}

fn rows_of(
    name: &str,
    xtr: &DMatrix<f64>,
    xte: &DMatrix<f64>,
    ttr: &[Targets],
    tte: &[Targets],
) -> Result<Vec<ProbeRow>> {
    let y = |t: &[Targets]| {
        DMatrix::from_fn(t.len(), 12, |r, c| match c {
            0..3 => t[r].offset[c],
            3..9 => t[r].rot6d[c - 3],
            _ => t[r].up[c - 9],
        })
    };
    let (ytr, yte) = (y(ttr), y(tte));
    // The task is known to every forecast: it joins the features as a one-hot code, and the
    // baseline is the task's training mean.
    let tasks = ttr.iter().chain(tte).map(|t| t.task).max().unwrap_or(0) + 1;
    let with_task = |x: &DMatrix<f64>, t: &[Targets]| {
        DMatrix::from_fn(x.nrows(), x.ncols() + tasks, |r, c| {
            if c < x.ncols() {
                x[(r, c)]
            } else {
                f64::from(u8::from(t[r].task == c - x.ncols()))
            }
        })
    };
    let (xtr, xte) = (&with_task(xtr, ttr), &with_task(xte, tte));
    // Standardise the features so one ridge strength fits every feature set.
    let mu = DMatrix::from_fn(1, xtr.ncols(), |_, c| xtr.column(c).mean());
    let sd = DMatrix::from_fn(1, xtr.ncols(), |_, c| {
        xtr.column(c).variance().sqrt().max(1e-8)
    });
    let norm = |x: &DMatrix<f64>| {
        DMatrix::from_fn(x.nrows(), x.ncols(), |r, c| {
            (x[(r, c)] - mu[(0, c)]) / sd[(0, c)]
        })
    };
    let w = ridge(&norm(xtr), &ytr, 1.0)?;
    let p = predict(&w, &norm(xte));
    let m = DMatrix::from_fn(tasks, 12, |task, c| {
        let v: Vec<f64> = (0..ttr.len())
            .filter(|&r| ttr[r].task == task)
            .map(|r| ytr[(r, c)])
            .collect();
        v.iter().sum::<f64>() / v.len().max(1) as f64
    });
    let n = tte.len() as f64;
    let offset = |row: &dyn Fn(usize, usize) -> f64| -> f64 {
        (0..tte.len())
            .map(|r| {
                (0..3)
                    .map(|c| (row(r, c) - yte[(r, c)]).powi(2))
                    .sum::<f64>()
                    .sqrt()
            })
            .sum::<f64>()
            / n
            * 1000.0
    };
    let rot = |row: &dyn Fn(usize, usize) -> f64| -> f64 {
        (0..tte.len())
            .map(|r| {
                let est: [f64; 6] = std::array::from_fn(|c| row(r, 3 + c));
                let truth: [f64; 6] = std::array::from_fn(|c| yte[(r, 3 + c)]);
                let (a, b) = (rotation_from_rot6d(&est), rotation_from_rot6d(&truth));
                (a.inverse() * b).angle().to_degrees()
            })
            .sum::<f64>()
            / n
    };
    let up = |row: &dyn Fn(usize, usize) -> f64| -> f64 {
        (0..tte.len())
            .map(|r| {
                let e = Vector3::new(row(r, 9), row(r, 10), row(r, 11));
                angle_between(&e, &Vector3::new(yte[(r, 9)], yte[(r, 10)], yte[(r, 11)]))
            })
            .sum::<f64>()
            / n
    };
    let probe = |r: usize, c: usize| p[(r, c)];
    let mean = |r: usize, c: usize| m[(tte[r].task, c)];
    let row = |target: &str, unit: &str, a: f64, b: f64| ProbeRow {
        target: target.into(),
        unit: unit.into(),
        features: name.into(),
        probe: a,
        mean: b,
    };
    Ok(vec![
        row(
            "object offset from the wrist",
            "mm",
            offset(&probe),
            offset(&mean),
        ),
        row("wrist orientation", "deg", rot(&probe), rot(&mean)),
        row("table up direction", "deg", up(&probe), up(&mean)),
    ])
}

/// The probe report: rows per feature set, and how much of the object the crops hold.
#[derive(Clone, Debug, Serialize)]
pub struct ProbeReport {
    /// Training and test sequences.
    pub sequences: (usize, usize),
    /// Probe rows.
    pub rows: Vec<ProbeRow>,
    /// Mean share of the object's vertices inside the crop (test split).
    pub object_in_crop: f64,
    /// Share of test sequences whose crop holds under half the object.
    pub object_mostly_outside: f64,
    /// For an object-axes model: how far the head's rotation to camera axes is from the
    /// recorded object's first-frame orientation (test split), over all tasks then per task.
    pub to_camera: Option<Vec<HeadTurn>>,
}

/// The head's reading of the view for one task (or all), beside the task's mean orientation.
#[derive(Clone, Debug, Serialize)]
pub struct HeadTurn {
    /// The task, or "all".
    pub task: String,
    /// Test sequences.
    pub sequences: usize,
    /// Mean angle between the head's rotation and the recorded one, degrees.
    pub head: f64,
    /// Of it, the mean turn about the object's own z axis (the table's up), degrees.
    pub head_twist: f64,
    /// The same for the task's mean orientation.
    pub mean: f64,
    /// Its turn about the object's z axis.
    pub mean_twist: f64,
}

/// One test sequence's task, then the head's and the task mean's (angle, twist) misses, degrees.
type Miss = (usize, (f64, f64), (f64, f64));

/// The angle (degrees, absolute) of a rotation's twist about its own z axis: for the error
/// between two orientations of an object standing on a table, how much of it is a turn about the
/// table's up (the yaw the crop must read) rather than a tilt.
fn twist_about_z(e: &nalgebra::Rotation3<f64>) -> f64 {
    let q = nalgebra::UnitQuaternion::from_rotation_matrix(e);
    let t = 2.0 * q.k.atan2(q.w);
    // Wrap to [-pi, pi]: q and -q are the same rotation.
    let t = (t + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    t.abs().to_degrees()
}

/// One split's probe inputs and targets, per sequence.
struct Set {
    feats: Vec<Vec<f64>>,
    pixels: Vec<Vec<f64>>,
    head: Vec<Vec<f64>>,
    targets: Vec<Targets>,
}

fn pixels(img: &image::RgbImage, side: u32) -> Vec<f64> {
    let small = image::imageops::resize(img, side, side, image::imageops::FilterType::Triangle);
    small
        .pixels()
        .flat_map(|p| p.0.map(|c| c as f64 / 255.0))
        .collect()
}

/// Probes `model`'s crop features (and, when it has one, its present-state head's prediction and
/// the crop's 16 x 16 pixels) on `ds`, at most `max` sequences per split.
pub fn run(model: &SightModel, ds: &Dataset, max: usize) -> Result<ProbeReport> {
    let pick = |split| -> Vec<&SequenceInfo> { ds.sequences(Some(split)).take(max).collect() };
    let (tr, te) = (pick(Split::Train), pick(Split::Test));
    if tr.len() < 20 || te.len() < 4 {
        bail!(
            "{}: too few sequences with an object to probe ({} train, {} test)",
            ds.root.display(),
            tr.len(),
            te.len()
        );
    }
    let tasks: Vec<String> = tr
        .iter()
        .map(|s| s.task.clone())
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    let pb = crate::util::progress((tr.len() + te.len()) as u64, "probe");
    let mut sets: Vec<Set> = Vec::new();
    let mut turns = Vec::new();
    for seqs in [&tr, &te] {
        let (mut feats, mut pix, mut pres, mut tg) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for chunk in seqs.chunks(64) {
            let mut crops = Vec::new();
            for s in chunk {
                let img = ds.load_image(s)?;
                let (u, v) = crop_centre(s);
                let c = crate::vision::crop(&img, u, v, &model.cfg.crop)
                    .map_err(|e| anyhow!("sequence {}: crop: {e}", s.id))?;
                pix.push(pixels(&c, 16));
                crops.push(crate::vision::to_tensor(&c, &Device::Cpu)?);
                let task = tasks.iter().position(|t| *t == s.task).unwrap_or(0);
                tg.push(targets(ds, s, model.cfg.crop.scale, task)?);
                pb.inc(1);
            }
            let crops = Tensor::stack(&crops, 0)?;
            let texts: Vec<&str> = chunk.iter().map(|s| s.task.as_str()).collect();
            let f = model.image.encode(&crops)?.to_dtype(DType::F64)?;
            feats.extend(f.to_vec2::<f64>()?);
            if let Some(h) = &model.present {
                let cond = model.conditions(&texts, &crops)?;
                let out = h.forward(&cond)?;
                if let Some(rs) = h.to_camera(&out)? {
                    turns.extend(rs);
                }
                pres.extend(out.to_dtype(DType::F64)?.to_vec2::<f64>()?);
            }
        }
        sets.push(Set {
            feats,
            pixels: pix,
            head: pres,
            targets: tg,
        });
    }
    pb.finish_and_clear();
    let mat = |v: &[Vec<f64>]| DMatrix::from_fn(v.len(), v[0].len(), |r, c| v[r][c]);
    let (a, b) = (&sets[0], &sets[1]);
    let mut rows = rows_of(
        &format!("image features ({}-d)", a.feats[0].len()),
        &mat(&a.feats),
        &mat(&b.feats),
        &a.targets,
        &b.targets,
    )?;
    rows.extend(rows_of(
        "crop pixels (16 x 16 x 3)",
        &mat(&a.pixels),
        &mat(&b.pixels),
        &a.targets,
        &b.targets,
    )?);
    if !a.head.is_empty() {
        rows.extend(rows_of(
            "present-state head output",
            &mat(&a.head),
            &mat(&b.head),
            &a.targets,
            &b.targets,
        )?);
    }
    let shares: Vec<f64> = b.targets.iter().map(|t| t.in_crop).collect();
    // The head's rotations of the test split follow the training split's.
    let to_camera = (turns.len() == tr.len() + te.len()).then(|| {
        // The task's mean orientation: the chordal mean of its training rotations.
        let mean_of = |task: usize| {
            let m = a
                .targets
                .iter()
                .filter(|t| t.task == task)
                .fold(nalgebra::Matrix3::zeros(), |s, t| s + t.base.matrix());
            nalgebra::Rotation3::from_matrix(&m)
        };
        let miss = |est: &nalgebra::Rotation3<f64>, t: &Targets| -> (f64, f64) {
            let e = est.inverse() * t.base;
            (e.angle().to_degrees(), twist_about_z(&e))
        };
        let rows: Vec<Miss> = turns[tr.len()..]
            .iter()
            .zip(&b.targets)
            .map(|(r, t)| (t.task, miss(r, t), miss(&mean_of(t.task), t)))
            .collect();
        let summary = |task: Option<usize>| -> HeadTurn {
            let of: Vec<_> = rows
                .iter()
                .filter(|r| task.is_none_or(|t| r.0 == t))
                .collect();
            let n = of.len().max(1) as f64;
            let avg = |f: &dyn Fn(&Miss) -> f64| of.iter().map(|r| f(r)).sum::<f64>() / n;
            HeadTurn {
                task: task.map_or_else(|| "all".to_string(), |t| tasks[t].clone()),
                sequences: of.len(),
                head: avg(&|r| r.1.0),
                head_twist: avg(&|r| r.1.1),
                mean: avg(&|r| r.2.0),
                mean_twist: avg(&|r| r.2.1),
            }
        };
        std::iter::once(summary(None))
            .chain((0..tasks.len()).map(|t| summary(Some(t))))
            .filter(|h| h.sequences > 0)
            .collect()
    });
    Ok(ProbeReport {
        sequences: (tr.len(), te.len()),
        rows,
        object_in_crop: shares.iter().sum::<f64>() / shares.len() as f64,
        object_mostly_outside: shares.iter().filter(|&&s| s < 0.5).count() as f64
            / shares.len() as f64,
        to_camera,
    })
}

/// The report as a Markdown table.
pub fn markdown(r: &ProbeReport) -> String {
    let mut out = format!(
        "Linear probes (ridge, standardised inputs, with the task as a one-hot code), {} training and {} test sequences; mean test error, probe vs the task's training mean:\n\n| quantity | features | probe | task's training mean |\n|---|---|---|---|\n",
        r.sequences.0, r.sequences.1
    );
    for row in &r.rows {
        out.push_str(&format!(
            "| {} ({}) | {} | {:.1} | {:.1} |\n",
            row.target, row.unit, row.features, row.probe, row.mean
        ));
    }
    out.push_str(&format!(
        "\nThe crop holds {:.0}% of the object's vertices on average (test split); {:.0}% of crops hold under half.\n",
        100.0 * r.object_in_crop,
        100.0 * r.object_mostly_outside
    ));
    if let Some(turns) = &r.to_camera {
        out.push_str("\nThe head's rotation to camera axes against the object's recorded first-frame orientation (mean angle, deg; the twist is the part about the object's own z axis, the table's up):\n\n| task | n | head | head, twist | task's mean orientation | its twist |\n|---|---|---|---|---|---|\n");
        for t in turns {
            out.push_str(&format!(
                "| {} | {} | {:.1} | {:.1} | {:.1} | {:.1} |\n",
                t.task, t.sequences, t.head, t.head_twist, t.mean, t.mean_twist
            ));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    #[test]
    fn the_twist_is_the_turn_about_z() {
        let yaw = Rotation3::from_axis_angle(&Vector3::z_axis(), 0.5);
        assert!((twist_about_z(&yaw) - 0.5f64.to_degrees()).abs() < 1e-9);
        let tilt = Rotation3::from_axis_angle(&Vector3::x_axis(), 0.7);
        assert!(twist_about_z(&tilt) < 1e-9);
        let back = Rotation3::from_axis_angle(&Vector3::z_axis(), -3.0);
        assert!((twist_about_z(&back) - 3.0f64.to_degrees()).abs() < 1e-9);
    }

    #[test]
    fn ridge_recovers_a_linear_map() {
        let x = DMatrix::from_fn(50, 3, |r, c| ((r * 7 + c * 13) % 11) as f64 - 5.0);
        let y = DMatrix::from_fn(50, 1, |r, _| 2.0 * x[(r, 0)] - x[(r, 2)] + 0.5);
        let w = ridge(&x, &y, 1e-9).unwrap();
        let p = predict(&w, &x);
        assert!((p - y).abs().max() < 1e-6);
    }

    #[test]
    fn rotations_round_trip_for_the_orientation_error() {
        let r = Rotation3::from_euler_angles(0.3, -0.2, 1.1);
        let back = rotation_from_rot6d(&rot6d_from_rotation(&r));
        assert!((r.inverse() * back).angle() < 1e-9);
    }
}
