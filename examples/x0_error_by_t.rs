//! Diagnostic for x0-predicting checkpoints: how much the conditions help at each noise level.
//! The masked MSE of the predicted x0 on 64 test sequences at a few timesteps, with all
//! conditions, without the text, without the image and without both, overall and on the wrist
//! translation alone (the values the task decides most). If the conditional and unconditional
//! errors match at t = 999, the model has not learnt to use its conditions.
//!
//! `cargo run --release --example x0_error_by_t -- CHECKPOINT DATA`

use candle_core::{DType, Tensor};
use sight::data::format::{Dataset, Split};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let (Some(ck), Some(data)) = (args.get(1), args.get(2)) else {
        anyhow::bail!("usage: x0_error_by_t CHECKPOINT DATA")
    };
    let model = sight::model::SightModel::load(std::path::Path::new(ck), &Default::default())?;
    if model.cfg.arch.predicts_noise() {
        anyhow::bail!(
            "{ck}: a {:?} model predicts the noise; see noise_error_by_t",
            model.cfg.arch
        );
    }
    let ds = Dataset::open(std::path::Path::new(data))?;
    let ex = sight::train::data::prepare(
        &ds,
        Some(Split::Test),
        &model.cfg.layout,
        &model.cfg.crop,
        model.cfg.frames,
        Some(64),
    )?;
    let refs: Vec<&sight::train::data::Example> = ex.iter().collect();
    let (x0, mask, crops, texts) = sight::train::data::batch(
        &refs,
        &model.stats,
        model.cfg.encoders.crop_size(),
        &model.device,
    )?;
    let texts: Vec<&str> = texts.iter().map(String::as_str).collect();
    let (b, f, feats) = x0.dims3()?;
    // The right wrist's translation: slot 0, values 6..9.
    let wrist: Vec<f32> = (0..feats)
        .map(|i| if (6..9).contains(&i) { 1.0 } else { 0.0 })
        .collect();
    let wrist = Tensor::from_vec(wrist, (1, 1, feats), &model.device)?.broadcast_mul(&mask)?;
    let frame_mask = Tensor::ones((b, f), DType::F32, &model.device)?;
    let full = model.conditions(&texts, &crops)?;
    let variants = [
        ("all", false, false),
        ("no text", true, false),
        ("no image", false, true),
        ("none", true, true),
    ];
    let mut encs = Vec::new();
    for (_, dt, di) in variants {
        let mut c = model.conditions(&texts, &crops)?;
        if dt {
            c.text_mask = full.text_mask.zeros_like()?;
        }
        if di {
            c.image_mask = full.image_mask.zeros_like()?;
        }
        encs.push(model.denoiser.encode_conditions(&c)?);
    }
    println!("x0 MSE (standardised units): overall / right wrist translation");
    println!(
        "{:>5} | {}",
        "t",
        variants.map(|v| format!("{:>15}", v.0)).join(" | ")
    );
    for t in [999usize, 900, 700, 500, 300, 100, 10] {
        let noise = Tensor::randn(0f32, 1.0, x0.shape(), &model.device)?;
        let xt = model.schedule.q_sample(&x0, &vec![t; b], &noise)?;
        let tt = Tensor::full(t as f32, b, &model.device)?;
        let mut cells = Vec::new();
        for enc in &encs {
            let sq = (model.predict_x0(&xt, t, &tt, enc, &frame_mask)? - &x0)?.sqr()?;
            let all = (&sq * &mask)?.sum_all()?.to_scalar::<f32>()?
                / mask.sum_all()?.to_scalar::<f32>()?;
            let w = (&sq * &wrist)?.sum_all()?.to_scalar::<f32>()?
                / wrist.sum_all()?.to_scalar::<f32>()?;
            cells.push(format!("{all:>6.3} / {w:>6.3}"));
        }
        println!("{t:>5} | {}", cells.join(" | "));
    }
    Ok(())
}
