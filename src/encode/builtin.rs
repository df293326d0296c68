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
}

impl BuiltinImage {
    /// Channel widths of the four convolutions.
    pub const CHANNELS: [usize; 4] = [16, 32, 64, 64];

    /// Creates the encoder under `vb` (`image.conv{0..3}`, `image.out`); `spatial` keeps the last
    /// feature map's layout (its `size / 16` squared cells) instead of averaging it.
    pub fn new(size: u32, dim: usize, spatial: bool, vb: VarBuilder) -> Result<Self> {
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
        let out = candle_nn::linear(width, dim, vb.pp("out"))?;
        Ok(BuiltinImage {
            convs,
            out,
            dim,
            size,
            spatial,
        })
    }
}

impl ImageEncoder for BuiltinImage {
    fn encode(&self, crops: &Tensor) -> Result<Tensor> {
        // Centre the input around zero for the first convolution.
        let mut x = (crops - 0.5)?;
        for c in &self.convs {
            x = candle_nn::ops::silu(&c.forward(&x)?)?;
        }
        let pooled = if self.spatial {
            x.flatten_from(1)?
        } else {
            x.mean(D::Minus1)?.mean(D::Minus1)?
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
        let img = BuiltinImage::new(64, 32, false, vb.pp("image")).unwrap();
        let x = Tensor::rand(0f32, 1f32, (3, 3, 64, 64), &Device::Cpu).unwrap();
        assert_eq!(img.encode(&x).unwrap().dims(), &[3, 32]);
        // The spatial variant's output layer reads the whole 4 x 4 map of 64 channels.
        let sp = BuiltinImage::new(64, 32, true, vb.pp("spatial")).unwrap();
        assert_eq!(sp.encode(&x).unwrap().dims(), &[3, 32]);
        assert_eq!(
            vm.data().lock().unwrap()["spatial.out.weight"].dims(),
            &[32, 1024]
        );
    }
}
