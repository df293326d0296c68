//! Diagnostic: the right wrist's path (metres, normalised wrist frame) of the first 4 test
//! sequences, ground truth against the denoiser's x0 prediction from x_t at t = 999, 500 and 10,
//! at frames 0, 1, 12, 24, 36 and 47. A network that uses its input reproduces the ground truth
//! at t = 10; frame 0 is always the origin.
//!
//! `cargo run --release --example wrist_probe -- CHECKPOINT DATA`

use candle_core::{DType, Tensor};
use sight::data::format::{Dataset, Split};
fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let (Some(ck), Some(data)) = (args.get(1), args.get(2)) else {
        anyhow::bail!("usage: wrist_probe CHECKPOINT DATA")
    };
    let model = sight::model::SightModel::load(std::path::Path::new(ck), &Default::default())?;
    let ds = Dataset::open(std::path::Path::new(data))?;
    let ex = sight::train::data::prepare(
        &ds,
        Some(Split::Test),
        &model.cfg.layout,
        &model.cfg.crop,
        model.cfg.frames,
        Some(4),
    )?;
    let refs: Vec<&sight::train::data::Example> = ex.iter().collect();
    let (x0, _mask, crops, texts) = sight::train::data::batch(
        &refs,
        &model.stats,
        model.cfg.encoders.crop_size(),
        &model.device,
    )?;
    let texts: Vec<&str> = texts.iter().map(String::as_str).collect();
    let (b, f, _feats) = x0.dims3()?;
    let frame_mask = Tensor::ones((b, f), DType::F32, &model.device)?;
    let c = model.conditions(&texts, &crops)?;
    let enc = model.denoiser.encode_conditions(&c)?;
    let (std, mean) = (model.stats.std[6], &model.stats.mean);
    let show = |name: &str, x: &Tensor| -> anyhow::Result<()> {
        let v: Vec<Vec<Vec<f32>>> = x.to_vec3()?;
        for i in 0..b {
            let w: Vec<String> = [0usize, 1, 12, 24, 36, 47]
                .iter()
                .map(|&fr| {
                    let r = &v[i][fr];
                    format!(
                        "[{:.3} {:.3} {:.3}]",
                        r[6] * std + mean[6],
                        r[7] * std + mean[7],
                        r[8] * std + mean[8]
                    )
                })
                .collect();
            println!("{name} {} {}: {}", i, texts[i], w.join(" "));
        }
        Ok(())
    };
    show("GT", &x0)?;
    for t in [999usize, 500, 10] {
        let noise = Tensor::randn(0f32, 1.0, x0.shape(), &model.device)?;
        let xt = model.schedule.q_sample(&x0, &vec![t; b], &noise)?;
        let tt = Tensor::full(t as f32, b, &model.device)?;
        show(
            &format!("t{t}"),
            &model.predict_x0(&xt, t, &tt, &enc, &frame_mask)?,
        )?;
    }
    Ok(())
}
