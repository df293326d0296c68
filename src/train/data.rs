//! Training examples: dataset sequences normalised, packed, masked and cropped, held in memory.

use crate::data::format::{Dataset, SequenceInfo, Split};
use crate::motion::Side;
use crate::motion::normalize::{Axes, NormStats, normalize};
use crate::motion::pack::{Layout, Packed, SLOT, pack};
use crate::vision::{CropConfig, crop};
use anyhow::{Result, anyhow};
use candle_core::{Device, Tensor};

/// One prepared sequence.
pub struct Example {
    /// Index entry.
    pub info: SequenceInfo,
    /// Packed motion in the normalised wrist frame (not yet standardised).
    pub packed: Packed,
    /// Per-value mask `(F * feats)`: 1 where the slot's hand or part is present.
    pub mask: Vec<f32>,
    /// The wrist crop, `(3, S, S)` values in `[0, 1]`.
    pub crop: Vec<f32>,
    /// The rotation from the model's axes to the camera's, as a 6D vector (the identity's for
    /// camera axes): what a present-state head of an object-axes model predicts.
    pub to_camera: [f32; 6],
}

/// The wrist pixel a crop is centred on: the right hand's, else the first hand's.
pub fn crop_centre(info: &SequenceInfo) -> (f64, f64) {
    let w = info
        .wrist_px
        .iter()
        .find(|w| w.side == Side::Right)
        .or(info.wrist_px.first());
    w.map_or((info.intrinsics.cx, info.intrinsics.cy), |w| (w.u, w.v))
}

/// Crops an image for the model as a `(3, S, S)` vector.
pub fn crop_values(
    img: &image::RgbImage,
    centre: (f64, f64),
    cfg: &CropConfig,
) -> Result<Vec<f32>> {
    let c = crop(img, centre.0, centre.1, cfg).map_err(|e| anyhow!(e))?;
    Ok(crate::vision::to_tensor(&c, &Device::Cpu)?
        .flatten_all()?
        .to_vec1()?)
}

/// Loads and prepares the sequences of `split` (all when None) in camera axes, with a progress
/// bar.
pub fn prepare(
    ds: &Dataset,
    split: Option<Split>,
    layout: &Layout,
    crop_cfg: &CropConfig,
    frames: usize,
    limit: Option<usize>,
) -> Result<Vec<Example>> {
    prepare_in(ds, split, layout, crop_cfg, frames, limit, Axes::Camera)
}

/// [`prepare`] with the motions expressed in `axes`.
pub fn prepare_in(
    ds: &Dataset,
    split: Option<Split>,
    layout: &Layout,
    crop_cfg: &CropConfig,
    frames: usize,
    limit: Option<usize>,
    axes: Axes,
) -> Result<Vec<Example>> {
    let seqs: Vec<&SequenceInfo> = ds
        .sequences(split)
        .take(limit.unwrap_or(usize::MAX))
        .collect();
    let pb = crate::util::progress(seqs.len() as u64, "load");
    let mut out = Vec::with_capacity(seqs.len());
    for s in seqs {
        if s.frames != frames {
            return Err(anyhow!(
                "sequence '{}' has {} frames; this model uses {frames}",
                s.id,
                s.frames
            ));
        }
        let motion = ds.load_motion(s)?;
        let r = axes.to_camera(&motion);
        let mut norm = normalize(&motion);
        // Object parts are stored relative to the reference wrist, so turning the hands turns
        // the whole normalised motion.
        let inv = r.inverse();
        norm.motion.hands.iter_mut().for_each(|h| h.rotate(&inv));
        let packed = pack(&norm.motion, layout).map_err(|e| anyhow!("sequence '{}': {e}", s.id))?;
        let feats = layout.features();
        let mut mask = vec![0f32; frames * feats];
        for f in 0..frames {
            for (j, present) in packed.present.iter().enumerate() {
                if *present {
                    mask[f * feats + j * SLOT..f * feats + (j + 1) * SLOT]
                        .iter_mut()
                        .for_each(|m| *m = 1.0);
                }
            }
        }
        let img = ds.load_image(s)?;
        let crop = crop_values(&img, crop_centre(s), crop_cfg)?;
        out.push(Example {
            info: s.clone(),
            packed,
            mask,
            crop,
            to_camera: crate::motion::rotation::rot6d_from_rotation(&r).map(|v| v as f32),
        });
        pb.inc(1);
    }
    pb.finish_and_clear();
    Ok(out)
}

/// A batch as tensors: standardised x0 `(B, F, feats)`, mask `(B, F, feats)`, crops `(B, 3, S, S)`
/// and task texts.
pub fn batch(
    examples: &[&Example],
    stats: &NormStats,
    crop_size: u32,
    device: &Device,
) -> Result<(Tensor, Tensor, Tensor, Vec<String>)> {
    let b = examples.len();
    let (f, feats) = (
        examples[0].packed.frames,
        examples[0].packed.layout.features(),
    );
    let mut x = Vec::with_capacity(b * f * feats);
    let mut m: Vec<f32> = Vec::with_capacity(b * f * feats);
    let mut c: Vec<f32> = Vec::with_capacity(b * 3 * (crop_size * crop_size) as usize);
    for e in examples {
        let mut d = e.packed.data.clone();
        stats.apply(&mut d);
        // Absent slots hold identity placeholders that the present-data statistics would blow up
        // (a left-hand std of 1e-4 makes them thousands): feed zeros instead.
        x.extend(d.iter().zip(&e.mask).map(|(v, m)| v * m));
        m.extend(&e.mask);
        c.extend(&e.crop);
    }
    let s = crop_size as usize;
    Ok((
        Tensor::from_vec(x, (b, f, feats), device)?,
        Tensor::from_vec(m, (b, f, feats), device)?,
        Tensor::from_vec(c, (b, 3, s, s), device)?,
        examples.iter().map(|e| e.info.task.clone()).collect(),
    ))
}

/// Fills ReMoDiffuse's retrieval bank with the first `per_task` training motions of each task.
pub(super) fn build_bank(
    model: &mut crate::model::SightModel,
    train_ex: &[Example],
    per_task: usize,
) -> Result<()> {
    let mut by_task: std::collections::BTreeMap<&str, Vec<&Example>> = Default::default();
    for e in train_ex {
        let v = by_task.entry(e.info.task.as_str()).or_default();
        if v.len() < per_task.max(1) {
            v.push(e);
        }
    }
    for (task, ex) in by_task {
        let (x0, ..) = batch(
            &ex,
            &model.stats,
            model.cfg.encoders.crop_size(),
            &model.device,
        )?;
        model.cfg.bank.push(crate::model::BankTask {
            task: task.to_string(),
            ids: ex.iter().map(|e| e.info.id.clone()).collect(),
        });
        model.bank.push(x0);
    }
    Ok(())
}
