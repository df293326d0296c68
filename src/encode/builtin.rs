//! The built-in encoders, trained together with the denoiser: a word-level embedding over the task
//! vocabulary and a small CNN over the wrist crop.

use super::{ImageEncoder, TextEncoder, TextFeatures};
use candle_core::{D, Device, Result, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, Embedding, Linear, Module, VarBuilder};
use std::collections::HashMap;

/// Token id of padding.
const PAD: u32 = 0;
/// Token id of a word not in the vocabulary.
const UNK: u32 = 1;

/// Splits a task text into lower-case words.
pub fn words(text: &str) -> Vec<String> {
    text.split(|c: char| !c.is_alphanumeric())
        .filter(|w| !w.is_empty())
        .map(|w| w.to_lowercase())
        .collect()
}

/// The sorted, de-duplicated words of a set of task texts.
pub fn vocabulary<'a>(texts: impl IntoIterator<Item = &'a str>) -> Vec<String> {
    let mut v: Vec<String> = texts.into_iter().flat_map(words).collect();
    v.sort();
    v.dedup();
    v
}

/// Word embedding text encoder.
pub struct BuiltinText {
    ids: HashMap<String, u32>,
    emb: Embedding,
    max_tokens: usize,
    dim: usize,
    device: Device,
}

impl BuiltinText {
    /// Creates the encoder; its table lives under `vb` (`text.embedding`).
    pub fn new(vocab: &[String], dim: usize, max_tokens: usize, vb: VarBuilder) -> Result<Self> {
        let ids = vocab
            .iter()
            .enumerate()
            .map(|(i, w)| (w.clone(), i as u32 + 2))
            .collect();
        let emb = candle_nn::embedding(vocab.len() + 2, dim, vb.pp("embedding"))?;
        Ok(BuiltinText {
            ids,
            emb,
            max_tokens,
            dim,
            device: vb.device().clone(),
        })
    }

    /// Token ids `(B, L)` and mask `(B, L)` of a batch.
    pub fn tokenize(&self, texts: &[&str]) -> Result<(Tensor, Tensor)> {
        let l = self.max_tokens;
        let mut ids = Vec::with_capacity(texts.len() * l);
        let mut mask = Vec::with_capacity(texts.len() * l);
        for t in texts {
            let w = words(t);
            for k in 0..l {
                match w.get(k) {
                    Some(word) => {
                        ids.push(*self.ids.get(word).unwrap_or(&UNK));
                        mask.push(1f32);
                    }
                    None => {
                        ids.push(PAD);
                        mask.push(0f32);
                    }
                }
            }
        }
        Ok((
            Tensor::from_vec(ids, (texts.len(), l), &self.device)?,
            Tensor::from_vec(mask, (texts.len(), l), &self.device)?,
        ))
    }
}

impl TextEncoder for BuiltinText {
    fn encode(&self, texts: &[&str]) -> Result<TextFeatures> {
        let (ids, mask) = self.tokenize(texts)?;
        Ok(TextFeatures {
            tokens: self.emb.forward(&ids)?,
            mask,
        })
    }
    fn dim(&self) -> usize {
        self.dim
    }
}

/// Small CNN image encoder: four stride-2 3x3 convolutions, then global average pooling (or, when
/// spatial, the whole last feature map flattened) and a linear layer.
pub struct BuiltinImage {
    convs: Vec<Conv2d>,
    out: Linear,
    dim: usize,
    size: u32,
    spatial: bool,
    scene: bool,
}

impl BuiltinImage {
    /// Channel widths of the four convolutions.
    pub const CHANNELS: [usize; 4] = [16, 32, 64, 64];

    /// Creates the encoder under `vb` (`image.conv{0..3}`, `image.out`); `spatial` keeps the last
    /// feature map's layout (its `size / 16` squared cells) instead of averaging it; `scene` takes
    /// six channels (the crop's, then the scene's), each three through the same convolutions.
    pub fn new(size: u32, dim: usize, spatial: bool, scene: bool, vb: VarBuilder) -> Result<Self> {
        let cfg = Conv2dConfig {
            padding: 1,
            stride: 2,
            ..Default::default()
        };
        let mut convs = Vec::new();
        let mut c_in = 3;
        for (i, &c) in Self::CHANNELS.iter().enumerate() {
            convs.push(candle_nn::conv2d(
                c_in,
                c,
                3,
                cfg,
                vb.pp(format!("conv{i}")),
            )?);
            c_in = c;
        }
        // Four stride-2 convolutions with padding 1: each halves the side, rounding up.
        let side = (0..Self::CHANNELS.len()).fold(size as usize, |s, _| s.div_ceil(2));
        let width = if spatial { c_in * side * side } else { c_in };
        let width = if scene { 2 * width } else { width };
        let out = candle_nn::linear(width, dim, vb.pp("out"))?;
        Ok(BuiltinImage {
            convs,
            out,
            dim,
            size,
            spatial,
            scene,
        })
    }
}

impl ImageEncoder for BuiltinImage {
    fn encode(&self, crops: &Tensor) -> Result<Tensor> {
        let want = if self.scene { 6 } else { 3 };
        let (b, c) = (crops.dim(0)?, crops.dim(1)?);
        if c != want {
            candle_core::bail!("the built-in image encoder takes {want} channels, got {c}");
        }
        // Centre the input around zero for the first convolution; crop and scene go through the
        // convolutions as one batch of 2B three-channel images.
        let mut x = (crops - 0.5)?;
        if self.scene {
            x = Tensor::cat(&[x.narrow(1, 0, 3)?, x.narrow(1, 3, 3)?], 0)?;
        }
        for c in &self.convs {
            x = candle_nn::ops::silu(&c.forward(&x)?)?;
        }
        let pooled = if self.spatial {
            x.flatten_from(1)?
        } else {
            x.mean(D::Minus1)?.mean(D::Minus1)?
        };
        let pooled = if self.scene {
            Tensor::cat(&[pooled.narrow(0, 0, b)?, pooled.narrow(0, b, b)?], 1)?
        } else {
            pooled
        };
        self.out.forward(&pooled)
    }
    fn dim(&self) -> usize {
        self.dim
    }
    fn input_size(&self) -> u32 {
        self.size
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;
    use candle_nn::VarMap;

    #[test]
    fn builtin_encoders_have_the_documented_shapes() {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let vocab = vocabulary(["pour kettle", "open laptop"]);
        assert_eq!(vocab, vec!["kettle", "laptop", "open", "pour"]);
        let t = BuiltinText::new(&vocab, 8, 4, vb.pp("text")).unwrap();
        let f = t.encode(&["pour kettle", "Open the LAPTOP"]).unwrap();
        assert_eq!(f.tokens.dims(), &[2, 4, 8]);
        let m: Vec<Vec<f32>> = f.mask.to_vec2().unwrap();
        assert_eq!(m, vec![vec![1.0, 1.0, 0.0, 0.0], vec![1.0, 1.0, 1.0, 0.0]]);
        let (ids, _) = t.tokenize(&["open the laptop"]).unwrap();
        assert_eq!(ids.to_vec2::<u32>().unwrap()[0], vec![4, UNK, 3, PAD]);
        let img = BuiltinImage::new(64, 32, false, false, vb.pp("image")).unwrap();
        let x = Tensor::rand(0f32, 1f32, (3, 3, 64, 64), &Device::Cpu).unwrap();
        assert_eq!(img.encode(&x).unwrap().dims(), &[3, 32]);
        // The spatial variant's output layer reads the whole 4 x 4 map of 64 channels.
        let sp = BuiltinImage::new(64, 32, true, false, vb.pp("spatial")).unwrap();
        assert_eq!(sp.encode(&x).unwrap().dims(), &[3, 32]);
        assert_eq!(
            vm.data().lock().unwrap()["spatial.out.weight"].dims(),
            &[32, 1024]
        );
        // With the scene beside the crop: six channels in, both maps into the output layer, and
        // each row's feature depends on its own crop and scene only.
        let both = BuiltinImage::new(64, 32, true, true, vb.pp("both")).unwrap();
        let x6 = Tensor::rand(0f32, 1f32, (3, 6, 64, 64), &Device::Cpu).unwrap();
        let f6 = both.encode(&x6).unwrap();
        assert_eq!(f6.dims(), &[3, 32]);
        assert_eq!(
            vm.data().lock().unwrap()["both.out.weight"].dims(),
            &[32, 2048]
        );
        let alone = both.encode(&x6.narrow(0, 1, 1).unwrap()).unwrap();
        let diff = (f6.narrow(0, 1, 1).unwrap() - alone)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(diff < 1e-5, "{diff}");
        let scene_only = Tensor::cat(
            &[
                x6.narrow(1, 0, 3).unwrap(),
                x6.narrow(1, 3, 3).unwrap().zeros_like().unwrap(),
            ],
            1,
        )
        .unwrap();
        assert_ne!(
            both.encode(&scene_only).unwrap().to_vec2::<f32>().unwrap(),
            f6.to_vec2::<f32>().unwrap(),
            "the scene's channels change the feature"
        );
        assert!(
            both.encode(&x).is_err(),
            "three channels into a six-channel encoder"
        );
    }
}
