//! The evaluation report: Markdown tables shaped like the paper's, a JSON file with every number
//! (per run), a per-action accuracy chart and generated-vs-ground-truth trajectory strips.

use super::stats::Intervals;
use super::suite::{MethodResult, Report, Scores};
use crate::data::format::Dataset;
use crate::render::text::{draw_text, grid};
use anyhow::{Context, Result};
use image::{Rgb, RgbImage};
use std::path::Path;

fn cell(
    r: &MethodResult,
    f: impl Fn(&Scores) -> f64,
    g: impl Fn(&Intervals) -> (f64, f64),
) -> String {
    let (m, lo, hi) = r.stat(f, g);
    format!("{m:.3} [{lo:.3}, {hi:.3}]")
}

fn row(r: &MethodResult) -> String {
    format!(
        "| {} | {} | {} | {} | {} | {} | {} | {} |\n",
        r.label,
        cell(r, |s| s.acc, |i| i.acc),
        cell(r, |s| s.div_halves, |i| i.div_halves),
        cell(r, |s| s.div_pairs, |i| i.div_pairs),
        cell(r, |s| s.fid, |i| i.fid),
        cell(r, |s| s.id_cm, |i| i.id_cm),
        cell(r, |s| s.iv_cm3, |i| i.iv_cm3),
        cell(r, |s| s.cr, |i| i.cr)
    )
}

/// The report's tables as Markdown (every cell: mean over the runs [bootstrap 95% interval]).
pub fn markdown(rep: &Report, header: &str) -> String {
    let mut s = String::from(header);
    s += &format!(
        "\n{} sequences per run, {} runs, sampler {}; guidance on the {}, scale {} from {:.0}% of the steps. Each cell: the mean over the runs [the 2.5 and 97.5 percentiles of {} bootstrap replicates that resample the sequences and, per drawn sequence, the run (seed)].\n\
         FID is held out: each task's test sequences are split into two alternating halves, and the samples of one half are compared with the ground truth of the other (never a sample with its own sequence); the ground-truth row is computed the same way with the ground-truth motions as samples, so it is the floor of two independent draws. DIV (halves) is the paper's wording, the FID between two random halves of the samples; DIV (pairs) is action2motion's, the mean feature distance over 200 random pairs; for both, closer to the ground truth is better.\n",
        rep.sequences,
        rep.config.runs,
        rep.config.sampler,
        match rep.config.settings.target {
            crate::diffusion::sampler::GuidanceTarget::PredictedX0 => "predicted x0",
            crate::diffusion::sampler::GuidanceTarget::PosteriorMean => "posterior mean",
        },
        rep.config.scale,
        rep.config.start * 100.0,
        rep.config.bootstrap
    );
    for (t, rows) in &rep.tables {
        s += &format!(
            "\n### {}\n\n| Method | ACC ↑ | DIV (halves) → | DIV (pairs) → | FID ↓ | ID (cm) ↓ | IV (cm³) ↓ | CR → |\n|---|---|---|---|---|---|---|---|\n",
            t.title
        );
        s += &row(&rep.truth);
        for r in rows {
            s += &row(r);
        }
    }
    if !rep.chamfer.is_empty() {
        s += "\n### Mesh retrieval: Chamfer distance to the ground-truth mesh (Supp.)\n\n| Query | CD (cm) ↓ |\n|---|---|\n";
        for c in &rep.chamfer {
            s += &format!("| {} | {:.3} ± {:.3} |\n", c.query, c.mean_cm, c.ci_cm);
        }
    }
    s += &accuracy_section(rep);
    s += &format!("\nSuite time: {:.1} min.\n", rep.seconds / 60.0);
    s
}

/// The accuracy rows of a suite run: each method once, then the baselines (none without methods).
fn accuracy_rows(rep: &Report) -> Vec<super::accuracy::Row> {
    let mut rows: Vec<super::accuracy::Row> = Vec::new();
    for r in rep.tables.iter().flat_map(|(_, rows)| rows) {
        if let Some(a) = &r.accuracy
            && !rows.iter().any(|x| x.label == a.label)
        {
            rows.push(a.clone());
        }
    }
    if !rows.is_empty() {
        rows.extend(rep.accuracy_baselines.iter().cloned());
    }
    rows
}

/// The accuracy table of a suite run: every method of every table once (its runs as K samples
/// per sequence), then the rows that ignore or look up the image.
fn accuracy_section(rep: &Report) -> String {
    let rows = accuracy_rows(rep);
    if rows.is_empty() {
        return String::new();
    }
    format!(
        "\n### Accuracy against the recorded future\n\nEvery position in the answer's frame (camera axes, origin at the right wrist's first-frame position); each run's sample is one of K = {} samples per sequence. `sight eval accuracy` gives the same table with more samples per sequence.\n{}",
        rep.config.runs,
        super::accuracy::markdown(&rows)
    )
}

const PALETTE: [[u8; 3]; 10] = [
    [90, 90, 90],
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [188, 189, 34],
    [23, 190, 207],
];

/// A grouped bar chart of values in [0, 1]: one group per label, one bar per series.
pub fn bar_chart(title: &str, groups: &[String], series: &[(String, Vec<f64>)]) -> RgbImage {
    let (bar, gap, left, top, plot_h) = (7u32, 10u32, 40u32, 30u32, 200u32);
    let group_w = bar * series.len() as u32 + gap;
    let legend_h = 14 * series.len() as u32 + 6;
    let w = left + group_w * groups.len() as u32 + 20;
    let h = top + plot_h + 110 + legend_h;
    let mut img = RgbImage::from_pixel(
        w.max(300).max(12 + 8 * title.chars().count() as u32),
        h,
        Rgb([255, 255, 255]),
    );
    draw_text(&mut img, 6, 8, title, 1, Rgb([0, 0, 0]));
    for k in 0..=4 {
        let y = top + plot_h - plot_h * k / 4;
        for x in left..left + group_w * groups.len() as u32 {
            img.put_pixel(x, y, Rgb([215, 215, 215]));
        }
        draw_text(
            &mut img,
            4,
            y as i64 - 4,
            &format!("{:.2}", k as f64 / 4.0),
            1,
            Rgb([60, 60, 60]),
        );
    }
    for (g, name) in groups.iter().enumerate() {
        let x0 = left + g as u32 * group_w + gap / 2;
        for (si, (_, vals)) in series.iter().enumerate() {
            let v = vals.get(g).copied().unwrap_or(0.0).clamp(0.0, 1.0);
            let bh = (v * plot_h as f64).round() as u32;
            let c = PALETTE[si % PALETTE.len()];
            for x in x0 + si as u32 * bar..x0 + (si as u32 + 1) * bar - 1 {
                for y in top + plot_h - bh..top + plot_h {
                    img.put_pixel(x, y, Rgb(c));
                }
            }
        }
        // Vertical label: one character per line, at most 12.
        for (k, ch) in name.chars().take(12).enumerate() {
            draw_text(
                &mut img,
                (x0 + group_w / 2 - 8) as i64,
                (top + plot_h + 6 + 8 * k as u32) as i64,
                &ch.to_string(),
                1,
                Rgb([0, 0, 0]),
            );
        }
    }
    for (si, (label, _)) in series.iter().enumerate() {
        let y = top + plot_h + 104 + 14 * si as u32;
        legend_entry(&mut img, left, y, Rgb(PALETTE[si % PALETTE.len()]), label);
    }
    img
}

fn per_action_series(r: &MethodResult, tasks: &[String]) -> Vec<f64> {
    tasks
        .iter()
        .map(|t| {
            r.per_action_acc
                .get(t)
                .map_or(0.0, |v| v.iter().sum::<f64>() / v.len().max(1) as f64)
        })
        .collect()
}

/// Renders the example sequences: per sequence a row of frames for the ground truth and for each
/// method of the first table, the samples placed at the ground truth's first-frame wrist and
/// drawn with the ground-truth mesh, in the sequence's camera at half resolution.
pub fn trajectories(
    rep: &Report,
    ds: &Dataset,
    hands: &crate::hand::pair::HandPair,
) -> Result<RgbImage> {
    let (right, left) = (&hands.right, &hands.left);
    let Some((_, rows)) = rep.tables.first() else {
        return Ok(RgbImage::new(1, 1));
    };
    let mut tiles = Vec::new();
    let frames = 4;
    for (e, id) in rep.examples.iter().enumerate() {
        let info = ds
            .index
            .sequences
            .iter()
            .find(|s| &s.id == id)
            .with_context(|| format!("example sequence '{id}'"))?;
        let mesh = ds.load_mesh(&info.mesh)?;
        let i = info.intrinsics;
        let k = crate::render::Intrinsics {
            fx: i.fx / 2.0,
            fy: i.fy / 2.0,
            cx: i.cx / 2.0,
            cy: i.cy / 2.0,
            width: i.width / 2,
            height: i.height / 2,
        };
        let gt = &rep.truth.examples[e];
        let origin = crate::motion::normalize::normalize(gt).origin;
        let mut shown = vec![(gt.clone(), format!("{}: ground truth", info.task))];
        for r in rows {
            let mut m = r.examples[e].clone();
            m.translate(&origin);
            shown.push((m, r.label.clone()));
        }
        for (m, label) in shown {
            let strip = crate::render::preview::strip(&m, &mesh.parts, k, frames, right, left)?;
            tiles.push((strip, label));
        }
    }
    Ok(grid(&tiles, 1))
}

/// Writes `report.md`, `report.json`, `per_action.png` and `trajectories.png` into `dir`.
pub fn write(
    rep: &Report,
    ds: &Dataset,
    hands: &crate::hand::pair::HandPair,
    dir: &Path,
    header: &str,
) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    crate::util::write_atomic(&dir.join("report.md"), markdown(rep, header).as_bytes())?;
    crate::util::write_atomic(
        &dir.join("report.json"),
        serde_json::to_string_pretty(rep)?.as_bytes(),
    )?;
    let tasks: Vec<String> = rep.truth.per_action_acc.keys().cloned().collect();
    if let Some((t, rows)) = rep.tables.first() {
        let mut series = vec![(
            rep.truth.label.clone(),
            per_action_series(&rep.truth, &tasks),
        )];
        series.extend(
            rows.iter()
                .map(|r| (r.label.clone(), per_action_series(r, &tasks))),
        );
        crate::util::write_png(
            &dir.join("per_action.png"),
            &bar_chart(
                &format!("Action accuracy per task ({})", t.title),
                &tasks,
                &series,
            ),
        )?;
    }
    crate::util::write_png(
        &dir.join("trajectories.png"),
        &trajectories(rep, ds, hands)?,
    )?;
    let rows = accuracy_rows(rep);
    if !rows.is_empty() {
        crate::util::write_png(&dir.join("accuracy.png"), &accuracy_chart(&rows))?;
    }
    Ok(())
}

/// A line chart: one line per series over the x positions `xs` (drawn evenly spaced, labelled
/// with `x_labels`), y from 0 to the largest value, with a legend.
pub fn line_chart(
    title: &str,
    y_label: &str,
    x_labels: &[String],
    series: &[(String, Vec<f64>)],
) -> RgbImage {
    let (left, top, plot_w, plot_h) = (48u32, 30u32, 360u32, 220u32);
    let legend_h = 14 * series.len() as u32 + 6;
    let (w, h) = (left + plot_w + 24, top + plot_h + 40 + legend_h);
    // Wide enough for the title and every legend label (8 px a character).
    let longest = series
        .iter()
        .map(|(l, _)| l.chars().count() as u32)
        .max()
        .unwrap_or(0);
    let mut img = RgbImage::from_pixel(
        w.max(12 + 8 * title.chars().count() as u32)
            .max(left + 24 + 8 * longest),
        h,
        Rgb([255, 255, 255]),
    );
    draw_text(&mut img, 6, 8, title, 1, Rgb([0, 0, 0]));
    let top_v = series
        .iter()
        .flat_map(|(_, v)| v.iter().copied())
        .filter(|v| v.is_finite())
        .fold(0.0f64, f64::max)
        .max(1e-9);
    // Round the axis up to a 1-2-5 step so gridlines fall on readable values.
    let step = {
        let raw = top_v / 4.0;
        let p = 10f64.powf(raw.log10().floor());
        [1.0, 2.0, 5.0, 10.0]
            .iter()
            .map(|m| m * p)
            .find(|s| *s >= raw)
            .unwrap_or(10.0 * p)
    };
    let y_max = step * 4.0;
    for k in 0..=4u32 {
        let y = top + plot_h - plot_h * k / 4;
        for x in left..left + plot_w {
            img.put_pixel(x, y, Rgb([215, 215, 215]));
        }
        draw_text(
            &mut img,
            4,
            y as i64 - 4,
            &format!("{:.0}", step * k as f64),
            1,
            Rgb([60, 60, 60]),
        );
    }
    draw_text(&mut img, 4, top as i64 - 14, y_label, 1, Rgb([60, 60, 60]));
    let n = x_labels.len().max(2);
    let px = |i: usize| left + 8 + (plot_w - 16) * i as u32 / (n as u32 - 1);
    let py = |v: f64| top + plot_h - ((v / y_max).clamp(0.0, 1.0) * plot_h as f64).round() as u32;
    for (i, l) in x_labels.iter().enumerate() {
        draw_text(
            &mut img,
            px(i) as i64 - 4 * l.chars().count() as i64,
            (top + plot_h + 8) as i64,
            l,
            1,
            Rgb([0, 0, 0]),
        );
    }
    for (si, (label, vals)) in series.iter().enumerate() {
        let c = Rgb(PALETTE[si % PALETTE.len()]);
        let pts: Vec<(u32, u32)> = vals
            .iter()
            .enumerate()
            .filter(|(_, v)| v.is_finite())
            .map(|(i, v)| (px(i), py(*v)))
            .collect();
        for w in pts.windows(2) {
            let ((x0, y0), (x1, y1)) = (w[0], w[1]);
            let steps = (x1 as i64 - x0 as i64)
                .abs()
                .max((y1 as i64 - y0 as i64).abs())
                .max(1);
            for s in 0..=steps {
                let x = x0 as f64 + (x1 as f64 - x0 as f64) * s as f64 / steps as f64;
                let y = y0 as f64 + (y1 as f64 - y0 as f64) * s as f64 / steps as f64;
                for (dx, dy) in [(0, 0), (0, 1), (1, 0)] {
                    img.put_pixel(x as u32 + dx, (y as u32 + dy).min(h - 1), c);
                }
            }
        }
        for &(x, y) in &pts {
            for dx in 0..4 {
                for dy in 0..4 {
                    img.put_pixel(x + dx - 1, (y + dy).saturating_sub(1).min(h - 1), c);
                }
            }
        }
        legend_entry(&mut img, left, top + plot_h + 30 + 14 * si as u32, c, label);
    }
    img
}

/// One legend line: a colour swatch at (`x`, `y`) and its label.
fn legend_entry(img: &mut RgbImage, x: u32, y: u32, c: Rgb<u8>, label: &str) {
    for xx in x..x + 10 {
        for yy in y..y + 8 {
            img.put_pixel(xx, yy, c);
        }
    }
    draw_text(img, (x + 16) as i64, y as i64, label, 1, Rgb([0, 0, 0]));
}

/// ADE against the horizon (the first frame, then each horizon of
/// [`super::accuracy::HORIZONS_S`] and the whole answer) of each accuracy row, one panel per
/// body the rows have, millimetres.
pub fn accuracy_chart(rows: &[super::accuracy::Row]) -> RgbImage {
    use super::accuracy::{Body, HORIZONS_S};
    let x_labels: Vec<String> = std::iter::once("0".to_string())
        .chain(HORIZONS_S.iter().map(|h| format!("{h}s")))
        .chain(std::iter::once("all".to_string()))
        .collect();
    let panels: Vec<(RgbImage, String)> = Body::ALL
        .iter()
        .filter(|b| rows.iter().any(|r| r.bodies.contains_key(b)))
        .map(|b| {
            let series: Vec<(String, Vec<f64>)> = rows
                .iter()
                .filter_map(|r| {
                    let s = r.bodies.get(b)?;
                    let v = std::iter::once(s.first.mean)
                        .chain(s.ade.iter().map(|a| a.mean))
                        .collect();
                    Some((format!("{} (K={})", r.label, r.samples), v))
                })
                .collect();
            (
                line_chart(
                    &format!("{}: ADE up to each horizon", b.label()),
                    "mm",
                    &x_labels,
                    &series,
                ),
                String::new(),
            )
        })
        .collect();
    grid(&panels, 2)
}
