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
    s += &format!("\nSuite time: {:.1} min.\n", rep.seconds / 60.0);
    s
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
        let c = PALETTE[si % PALETTE.len()];
        for x in left..left + 10 {
            for yy in y..y + 8 {
                img.put_pixel(x, yy, Rgb(c));
            }
        }
        draw_text(
            &mut img,
            (left + 16) as i64,
            y as i64,
            label,
            1,
            Rgb([0, 0, 0]),
        );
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
    Ok(())
}
