//! Diagnostic for noise-predicting checkpoints (the MotionDiffuse baseline): the masked MSE of the
//! predicted noise at a few timesteps on 32 test sequences. At t = 999, x_t is almost pure noise,
//! so a network that can pass its input through should reach an error near 0.
//!
//! `cargo run --release --example noise_error_by_t -- CHECKPOINT DATA`

use candle_core::{DType, Tensor};
use sight::data::format::{Dataset, Split};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let (Some(ck), Some(data)) = (args.get(1), args.get(2)) else {
        anyhow::bail!("usage: noise_error_by_t CHECKPOINT DATA")
    };
    let model = sight::model::SightModel::load(std::path::Path::new(ck), &Default::default())?;
    if !model.cfg.arch.predicts_noise() {
        anyhow::bail!(
            "{ck}: a {:?} model predicts x0, not the noise",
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
        Some(32),
    )?;
    let refs: Vec<&sight::train::data::Example> = ex.iter().collect();
    let (x0, mask, crops, texts) = sight::train::data::batch(
        &refs,
        &model.stats,
        model.cfg.encoders.crop_size(),
        &model.device,
    )?;
    let texts: Vec<&str> = texts.iter().map(String::as_str).collect();
    let enc = model
        .denoiser
        .encode_conditions(&model.conditions(&texts, &crops)?)?;
    let (b, f, _) = x0.dims3()?;
    let frame_mask = Tensor::ones((b, f), DType::F32, &model.device)?;
    for t in [999usize, 900, 500, 100, 10] {
        let noise = Tensor::randn(0f32, 1.0, x0.shape(), &model.device)?;
        let xt = model.schedule.q_sample(&x0, &vec![t; b], &noise)?;
        let out = model.denoiser.forward_encoded(
            &xt,
            &Tensor::full(t as f32, b, &model.device)?,
            &enc,
            &frame_mask,
        )?;
        let err = ((out - &noise)?.sqr()? * &mask)?
            .sum_all()?
            .to_scalar::<f32>()?
            / mask.sum_all()?.to_scalar::<f32>()?;
        println!("t = {t:>3}: noise MSE {err:.4}");
    }
    Ok(())
}
