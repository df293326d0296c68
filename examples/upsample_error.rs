//! How well each temporal interpolation turns 48 frames into the paper's 196, on ground truth:
//! the same synthetic sequences written at 48 frames / 7.5 fps and at 196 / 30 fps (same seed),
//! the 48-frame motion resampled to 196 (`motion::resample`) and compared with the 196-frame
//! one: wrist and object position error, object rotation error, speed error, and (with a
//! classifier trained on 196-frame data) the FID of the resampled set against the real one.
//! Both recordings carry independent per-frame sensor noise (a few mm), a floor no interpolation
//! can go below. Used for docs/speed.md.
//!
//! `cargo run --release --example upsample_error -- DATA48 DATA196 [CLASSIFIER196] [--split test]`

use anyhow::{Result, bail};
use sight::data::format::{Dataset, Split};
use sight::motion::Motion;
use sight::motion::resample::{Interp, resample};
use std::path::Path;

/// Mean wrist error (mm), mean object-part position error (mm), mean object rotation error
/// (deg), mean wrist speed error (mm per 30 fps frame).
fn errors(a: &Motion, b: &Motion) -> [f64; 4] {
    let (ha, hb) = (&a.hands[0], &b.hands[0]);
    let f = ha.wrist.len().min(hb.wrist.len());
    let mut e = [0.0; 4];
    for i in 0..f {
        e[0] += (ha.wrist[i] - hb.wrist[i]).norm() * 1e3;
        if i > 0 {
            let (va, vb) = (ha.wrist[i] - ha.wrist[i - 1], hb.wrist[i] - hb.wrist[i - 1]);
            e[3] += (va - vb).norm() * 1e3;
        }
    }
    if let (Some(oa), Some(ob)) = (&a.object, &b.object) {
        for (pa, pb) in oa.parts.iter().zip(&ob.parts) {
            for i in 0..f {
                e[1] += (pa[i].translation.vector - pb[i].translation.vector).norm() * 1e3
                    / oa.parts.len() as f64;
                e[2] +=
                    pa[i].rotation.angle_to(&pb[i].rotation).to_degrees() / oa.parts.len() as f64;
            }
        }
    }
    e.map(|x| x / f as f64)
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 2 {
        bail!("usage: upsample_error DATA48 DATA196 [CLASSIFIER196] [--split test|train]");
    }
    let split = match args.iter().position(|a| a == "--split") {
        Some(i) if args.get(i + 1).map(String::as_str) == Some("train") => Split::Train,
        _ => Split::Test,
    };
    let (d48, d196) = (
        Dataset::open(Path::new(&args[0]))?,
        Dataset::open(Path::new(&args[1]))?,
    );
    let classifier = match args.get(2).filter(|a| !a.starts_with("--")) {
        Some(c) => Some(sight::eval::classifier::Classifier::load(Path::new(c))?),
        None => None,
    };
    let mut pairs = Vec::new();
    for s in d196.sequences(Some(split)) {
        let Some(s48) = d48.sequences(Some(split)).find(|x| x.id == s.id) else {
            continue;
        };
        if s48.task != s.task {
            bail!(
                "{}: task '{}' at 48 frames, '{}' at 196: not the same world",
                s.id,
                s48.task,
                s.task
            );
        }
        pairs.push((d48.load_motion(s48)?, d196.load_motion(s)?));
    }
    if pairs.len() < 4 {
        bail!(
            "only {} sequences in both datasets' {split:?} split",
            pairs.len()
        );
    }
    let truth: Vec<Motion> = pairs.iter().map(|p| p.1.clone()).collect();
    let truth_feats = match &classifier {
        Some(c) => Some(c.features(&truth)?.0),
        None => None,
    };
    println!("{} {split:?} sequences in both worlds\n", pairs.len());
    println!(
        "| interpolation | wrist (mm) | object position (mm) | object rotation (deg) | wrist speed (mm/frame) | FID vs 196-frame truth |"
    );
    println!("|---|---|---|---|---|---|");
    for interp in [Interp::Nearest, Interp::Linear, Interp::CatmullRom] {
        let up: Vec<Motion> = pairs
            .iter()
            .map(|(a, b)| resample(a, b.frames(), b.fps, interp))
            .collect();
        let mut sum = [0.0; 4];
        for (u, (_, b)) in up.iter().zip(&pairs) {
            let e = errors(u, b);
            (0..4).for_each(|k| sum[k] += e[k] / pairs.len() as f64);
        }
        let fid = match (&classifier, &truth_feats) {
            (Some(c), Some(t)) => {
                format!("{:.3}", sight::eval::metrics::fid(&c.features(&up)?.0, t))
            }
            _ => "-".into(),
        };
        println!(
            "| {interp:?} | {:.2} | {:.2} | {:.2} | {:.3} | {fid} |",
            sum[0], sum[1], sum[2], sum[3]
        );
    }
    Ok(())
}
