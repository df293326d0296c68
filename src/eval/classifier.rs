//! The action classifier of the action2motion / MDM protocol: GRU(hidden 128, 2 layers) over the
//! frames, the hidden state at the last frame -> Linear(128, 30) -> tanh -> Linear(30, classes).
//! The 30-dim tanh layer is the feature FID and DIV are computed from. It is trained on
//! ground-truth train motions (`sight eval classifier`) and saved next to its config.
//!
//! Input: the motion normalised to the right wrist's first frame (as the model sees it), packed in
//! the full layout (two hands, two parts), standardised by the classifier's own statistics, and
//! absent slots zeroed. Ground truth and samples therefore go through the same representation.

use crate::data::format::{Dataset, Split};
use crate::motion::Motion;
use crate::motion::normalize::{NormStats, normalize};
use crate::motion::pack::{Layout, SLOT, pack};
use crate::train::adamw::AdamW;
use anyhow::{Context, Result, anyhow, bail};
use candle_core::{D, DType, Device, Module, Tensor};
use candle_nn::{Linear, VarBuilder, VarMap, linear};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// The `format` of a classifier weights file.
pub const CLASSIFIER_FORMAT: &str = "sight-classifier";
/// The weights file in a classifier directory.
pub const WEIGHTS: &str = "classifier.safetensors";
/// The config file in a classifier directory.
pub const CONFIG: &str = "classifier.json";

/// Sizes, classes and training figures of a classifier.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClassifierConfig {
    /// Always "sight-classifier".
    pub format: String,
    /// Class names (the tasks), in logit order.
    pub classes: Vec<String>,
    /// GRU hidden width.
    pub hidden: usize,
    /// GRU layers.
    pub layers: usize,
    /// Width of the tanh feature layer.
    pub feature_dim: usize,
    /// Frames per sequence it was trained on.
    pub frames: usize,
    /// Training epochs run.
    pub epochs: usize,
    /// Accuracy on the ground-truth train and test splits after training.
    pub accuracy: (f64, f64),
}

/// A multi-layer GRU with PyTorch's gate equations; the input projections of all frames are one
/// matmul, so only the recurrent part loops over frames.
struct Gru {
    ih: Vec<Linear>,
    hh: Vec<Linear>,
    hidden: usize,
}

impl Gru {
    fn new(input: usize, hidden: usize, layers: usize, vb: VarBuilder) -> candle_core::Result<Gru> {
        let mut ih = Vec::new();
        let mut hh = Vec::new();
        for l in 0..layers {
            ih.push(linear(
                if l == 0 { input } else { hidden },
                3 * hidden,
                vb.pp(format!("gru.{l}.ih")),
            )?);
            hh.push(linear(hidden, 3 * hidden, vb.pp(format!("gru.{l}.hh")))?);
        }
        Ok(Gru { ih, hh, hidden })
    }

    /// `x` `(B, F, In)` -> the last layer's hidden state at the last frame `(B, H)`.
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (b, f, _) = x.dims3()?;
        let hd = self.hidden;
        let mut seq = x.clone();
        let mut last = Tensor::zeros((b, hd), DType::F32, x.device())?;
        for (ih, hh) in self.ih.iter().zip(&self.hh) {
            let gi = ih.forward(&seq)?; // (B, F, 3H)
            let mut h = Tensor::zeros((b, hd), DType::F32, x.device())?;
            let mut outs = Vec::with_capacity(f);
            for t in 0..f {
                let gx = gi.narrow(1, t, 1)?.squeeze(1)?;
                let gh = hh.forward(&h)?;
                let r = candle_nn::ops::sigmoid(&(gx.narrow(1, 0, hd)? + gh.narrow(1, 0, hd)?)?)?;
                let z = candle_nn::ops::sigmoid(&(gx.narrow(1, hd, hd)? + gh.narrow(1, hd, hd)?)?)?;
                let n = (gx.narrow(1, 2 * hd, hd)? + (r * gh.narrow(1, 2 * hd, hd)?)?)?.tanh()?;
                h = ((z.ones_like()? - &z)? * n)?.add(&(z * &h)?)?;
                outs.push(h.clone());
            }
            last = h;
            seq = Tensor::stack(&outs, 1)?;
        }
        Ok(last)
    }
}

/// A trained (or freshly initialised) action classifier.
pub struct Classifier {
    /// Configuration.
    pub cfg: ClassifierConfig,
    /// Input standardisation (computed on the training motions).
    pub stats: NormStats,
    varmap: VarMap,
    gru: Gru,
    fc1: Linear,
    fc2: Linear,
}

/// Packs motions for the classifier, unstandardised: `(data per motion, mask per motion)`.
fn packed_inputs(motions: &[Motion], frames: usize) -> Result<Vec<(Vec<f32>, Vec<f32>)>> {
    let layout = Layout::full();
    let feats = layout.features();
    motions
        .iter()
        .enumerate()
        .map(|(i, m)| {
            let p = pack(&normalize(m).motion, &layout).map_err(|e| anyhow!("motion {i}: {e}"))?;
            if p.frames != frames {
                bail!(
                    "motion {i} has {} frames; the classifier takes {frames}",
                    p.frames
                );
            }
            let mask: Vec<f32> = (0..frames * feats)
                .map(|k| p.present[(k % feats) / SLOT] as u8 as f32)
                .collect();
            Ok((p.data, mask))
        })
        .collect()
}

impl Classifier {
    fn build(cfg: ClassifierConfig, stats: NormStats) -> Result<Classifier> {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let gru = Gru::new(stats.features(), cfg.hidden, cfg.layers, vb.clone())?;
        let fc1 = linear(cfg.hidden, cfg.feature_dim, vb.pp("fc1"))?;
        let fc2 = linear(cfg.feature_dim, cfg.classes.len(), vb.pp("fc2"))?;
        Ok(Classifier {
            cfg,
            stats,
            varmap,
            gru,
            fc1,
            fc2,
        })
    }

    /// The input tensor `(B, F, J*9)` of motions.
    pub fn inputs(&self, motions: &[Motion]) -> Result<Tensor> {
        let feats = self.stats.features();
        let mut all = Vec::with_capacity(motions.len() * self.cfg.frames * feats);
        for (mut d, m) in packed_inputs(motions, self.cfg.frames)? {
            self.stats.apply(&mut d);
            all.extend(d.iter().zip(&m).map(|(v, m)| v * m));
        }
        Ok(Tensor::from_vec(
            all,
            (motions.len(), self.cfg.frames, feats),
            &Device::Cpu,
        )?)
    }

    /// Features `(B, 30)` and logits `(B, classes)` of an input tensor.
    fn forward(&self, x: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        let feat = self.fc1.forward(&self.gru.forward(x)?)?.tanh()?;
        let logits = self.fc2.forward(&feat)?;
        Ok((feat, logits))
    }

    /// Per motion: the 30-dim feature and the predicted class index. Batched by 64.
    pub fn features(&self, motions: &[Motion]) -> Result<(Vec<Vec<f64>>, Vec<usize>)> {
        let (mut feats, mut preds) = (Vec::new(), Vec::new());
        for chunk in motions.chunks(64) {
            let (f, l) = self.forward(&self.inputs(chunk)?)?;
            feats.extend(f.to_dtype(DType::F64)?.to_vec2::<f64>()?);
            preds.extend(
                l.argmax(D::Minus1)?
                    .to_vec1::<u32>()?
                    .into_iter()
                    .map(|p| p as usize),
            );
        }
        Ok((feats, preds))
    }

    /// The class index of a task, if the classifier knows it.
    pub fn class_of(&self, task: &str) -> Option<usize> {
        self.cfg.classes.iter().position(|c| c == task)
    }

    /// Share of `motions` classified as their `labels`.
    pub fn accuracy(&self, motions: &[Motion], labels: &[usize]) -> Result<f64> {
        let (_, p) = self.features(motions)?;
        Ok(
            p.iter().zip(labels).filter(|(a, b)| a == b).count() as f64
                / labels.len().max(1) as f64,
        )
    }

    /// Writes `classifier.safetensors` (weights + statistics) and `classifier.json`, atomically.
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let mut t: std::collections::HashMap<String, Tensor> = self
            .varmap
            .data()
            .lock()
            .expect("no poisoned lock")
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        t.extend(self.stats.to_named_tensors()?);
        crate::util::save_tensors(
            &dir.join(WEIGHTS),
            &t,
            BTreeMap::from([("format".to_string(), CLASSIFIER_FORMAT.to_string())]),
        )?;
        crate::util::write_atomic(
            &dir.join(CONFIG),
            serde_json::to_string_pretty(&self.cfg)?.as_bytes(),
        )?;
        Ok(())
    }

    /// Reads a classifier written by [`Classifier::save`]; errors name the file and the problem.
    pub fn load(dir: &Path) -> Result<Classifier> {
        let cp = dir.join(CONFIG);
        let text = std::fs::read_to_string(&cp).map_err(|e| {
            anyhow!(
                "cannot read {}: {e} (train one with `sight eval classifier`)",
                cp.display()
            )
        })?;
        let cfg: ClassifierConfig = serde_json::from_str(&text)
            .map_err(|e| anyhow!("{}: not a classifier config: {e}", cp.display()))?;
        if cfg.format != CLASSIFIER_FORMAT {
            bail!(
                "{}: format '{}', expected '{CLASSIFIER_FORMAT}'",
                cp.display(),
                cfg.format
            );
        }
        let wp = dir.join(WEIGHTS);
        let (tensors, _) = crate::util::load_tensors(&wp, CLASSIFIER_FORMAT)?;
        let stats = NormStats::from_named_tensors(&tensors)
            .map_err(|e| anyhow!("{}: {e}", wp.display()))?;
        if stats.features() != Layout::full().features() {
            bail!(
                "{}: statistics of {} features, expected {}",
                wp.display(),
                stats.features(),
                Layout::full().features()
            );
        }
        let c = Classifier::build(cfg, stats)?;
        {
            let data = c.varmap.data().lock().expect("no poisoned lock");
            for (name, var) in data.iter() {
                let t = tensors
                    .get(name)
                    .ok_or_else(|| anyhow!("{}: missing tensor '{name}'", wp.display()))?;
                if t.dims() != var.dims() {
                    bail!(
                        "{}: tensor '{name}' has shape {:?}, expected {:?}",
                        wp.display(),
                        t.dims(),
                        var.dims()
                    );
                }
                var.set(&t.to_dtype(DType::F32)?)?;
            }
        }
        Ok(c)
    }
}

/// Settings of classifier training.
#[derive(Clone, Debug)]
pub struct TrainSettings {
    /// Epochs.
    pub epochs: usize,
    /// Batch size.
    pub batch: usize,
    /// Learning rate (Adam).
    pub lr: f64,
    /// Seed of initialisation order and batching.
    pub seed: u64,
}

impl Default for TrainSettings {
    fn default() -> Self {
        TrainSettings {
            epochs: 30,
            batch: 64,
            lr: 1e-3,
            seed: 0,
        }
    }
}

/// Trains a classifier on labelled motions (`labels[i]` indexes `classes`); `test` is only
/// measured. Reports progress per batch.
pub fn train(
    classes: Vec<String>,
    train: (&[Motion], &[usize]),
    test: (&[Motion], &[usize]),
    ts: &TrainSettings,
) -> Result<Classifier> {
    let (motions, labels) = train;
    let frames = motions
        .first()
        .map(|m| m.frames())
        .ok_or_else(|| anyhow!("no training motions for the classifier"))?;
    let layout = Layout::full();
    let packed: Vec<crate::motion::pack::Packed> = motions
        .iter()
        .map(|m| pack(&normalize(m).motion, &layout))
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| anyhow!(e))?;
    let stats = NormStats::compute(packed.iter()).map_err(|e| anyhow!(e))?;
    let cfg = ClassifierConfig {
        format: CLASSIFIER_FORMAT.into(),
        classes,
        hidden: 128,
        layers: 2,
        feature_dim: 30,
        frames,
        epochs: ts.epochs,
        accuracy: (0.0, 0.0),
    };
    let mut c = Classifier::build(cfg, stats)?;
    let x_all = c.inputs(motions)?;
    let y_all = Tensor::from_vec(
        labels.iter().map(|&l| l as u32).collect::<Vec<_>>(),
        labels.len(),
        &Device::Cpu,
    )?;
    let mut opt = AdamW::new(
        c.varmap
            .data()
            .lock()
            .expect("no poisoned lock")
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect(),
        ts.lr,
        0.0,
    )?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(ts.seed);
    let per_epoch = motions.len().div_ceil(ts.batch);
    let pb = crate::util::progress((per_epoch * ts.epochs) as u64, "classifier");
    for _ in 0..ts.epochs {
        let mut order: Vec<u32> = (0..motions.len() as u32).collect();
        for i in (1..order.len()).rev() {
            order.swap(i, rng.random_range(0..=i));
        }
        for chunk in order.chunks(ts.batch) {
            let idx = Tensor::new(chunk, &Device::Cpu)?;
            let (_, logits) = c.forward(&x_all.index_select(&idx, 0)?)?;
            let loss = candle_nn::loss::cross_entropy(&logits, &y_all.index_select(&idx, 0)?)?;
            opt.step_clipped(&loss.backward()?, Some(5.0))?;
            pb.set_message(format!("loss {:.3}", loss.to_scalar::<f32>()?));
            pb.inc(1);
        }
    }
    pb.finish_and_clear();
    c.cfg.accuracy = (
        c.accuracy(motions, labels)?,
        if test.0.is_empty() {
            0.0
        } else {
            c.accuracy(test.0, test.1)?
        },
    );
    Ok(c)
}

/// Ground-truth motions of a split and their class indices (classes: every task of the dataset,
/// sorted).
pub fn labelled(
    ds: &Dataset,
    split: Split,
    classes: &[String],
) -> Result<(Vec<Motion>, Vec<usize>)> {
    let seqs: Vec<_> = ds.sequences(Some(split)).collect();
    let pb = crate::util::progress(seqs.len() as u64, "load");
    let mut out = (Vec::new(), Vec::new());
    for s in seqs {
        out.0.push(ds.load_motion(s)?);
        out.1.push(
            classes
                .iter()
                .position(|c| *c == s.task)
                .ok_or_else(|| anyhow!("task '{}' is not a class", s.task))?,
        );
        pb.inc(1);
    }
    pb.finish_and_clear();
    Ok(out)
}

/// The tasks of a dataset, sorted: the classifier's classes.
pub fn classes_of(ds: &Dataset) -> Vec<String> {
    let set: std::collections::BTreeSet<String> =
        ds.index.sequences.iter().map(|s| s.task.clone()).collect();
    set.into_iter().collect()
}

/// Trains on the dataset's train split and measures the test split.
pub fn train_on(ds: &Dataset, ts: &TrainSettings) -> Result<Classifier> {
    let classes = classes_of(ds);
    let tr = labelled(ds, Split::Train, &classes)?;
    let te = labelled(ds, Split::Test, &classes)?;
    train(classes, (&tr.0, &tr.1), (&te.0, &te.1), ts)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motion::Side;
    use crate::motion::pack::tests::test_motion;
    use nalgebra::{Isometry3, Vector3};

    /// A motion whose object moves along +x (class 0) or +z (class 1), with jitter.
    fn toy(class: usize, rng: &mut impl Rng) -> Motion {
        let mut m = test_motion(&[Side::Right], 1, 12);
        let o = m.object.as_mut().expect("has an object");
        let dir = if class == 0 {
            Vector3::x()
        } else {
            Vector3::z()
        };
        let speed = 0.01 + 0.01 * rng.random::<f64>();
        for (f, p) in o.parts[0].iter_mut().enumerate() {
            *p = Isometry3::translation(0.0, 0.0, 0.3)
                * Isometry3::from_parts((dir * speed * f as f64).into(), p.rotation);
        }
        m
    }

    #[test]
    fn learns_a_separable_toy_set_and_round_trips() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let make = |n: usize, rng: &mut rand_chacha::ChaCha8Rng| -> (Vec<Motion>, Vec<usize>) {
            (0..n).map(|i| (toy(i % 2, rng), i % 2)).unzip()
        };
        let (tm, tl) = make(64, &mut rng);
        let (vm, vl) = make(32, &mut rng);
        let ts = TrainSettings {
            epochs: 60,
            batch: 16,
            lr: 3e-3,
            seed: 0,
        };
        let c = train(vec!["x".into(), "z".into()], (&tm, &tl), (&vm, &vl), &ts).unwrap();
        assert!(
            c.cfg.accuracy.1 >= 0.95,
            "held-out accuracy {:?}",
            c.cfg.accuracy
        );
        let dir = std::env::temp_dir().join(format!("sight-classifier-{}", std::process::id()));
        c.save(&dir).unwrap();
        let back = Classifier::load(&dir).unwrap();
        assert_eq!(back.features(&vm).unwrap(), c.features(&vm).unwrap());
        // A truncated weights file is named in the error.
        let w = dir.join(WEIGHTS);
        let bytes = std::fs::read(&w).unwrap();
        std::fs::write(&w, &bytes[..bytes.len() / 2]).unwrap();
        let err = Classifier::load(&dir).err().unwrap().to_string();
        let _ = std::fs::remove_dir_all(&dir);
        assert!(err.contains(WEIGHTS), "{err}");
    }
}
