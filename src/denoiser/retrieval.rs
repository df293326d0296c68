//! ReMoDiffuse's retrieval path as its official code has it (github mingyuan-zhang/ReMoDiffuse,
//! `mogen/models/transformers/remodiffuse.py` `RetrievalDatabase` and
//! `mogen/models/attentions/semantics_modulated.py`): the retrieved motions go through an encoder
//! of their own (projection, a learned position table, efficient self-attention + FFN blocks,
//! then every `stride`-th frame), the retrieved text joins their keys only, and the decoder's
//! attention gets key / value projections for them (`key_retr`, `value_retr`), gated by a mask of
//! their own so that training can drop them independently of the text and sampling can mix four
//! condition sets ([`Mix`]).

use super::gelu::GeluKind;
use super::layers::{linear_attention, zero_linear};
use candle_core::{D, DType, Module, Result, Tensor};
use candle_nn::{LayerNorm, Linear, VarBuilder, layer_norm, linear};
use serde::{Deserialize, Serialize};

/// ReMoDiffuse's retrieval path (`RetrievalDatabase` + SMA's `key_retr` / `value_retr`); None in
/// a [`super::DenoiserConfig`] keeps the retrieved motions as raw condition tokens.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RetrievalConfig {
    /// Blocks of the retrieved-motion encoder (`num_motion_layers`, 2).
    pub layers: usize,
    /// Every `stride`-th encoded frame is kept (`stride`, 4).
    pub stride: usize,
    /// Probability of dropping the retrieval in training, independent of the text's (0.1).
    pub drop: f64,
    /// The four-way condition mix at sampling (None: the two-way classifier-free guidance).
    pub mix: Option<Mix>,
}

impl Default for RetrievalConfig {
    fn default() -> Self {
        RetrievalConfig {
            layers: 2,
            stride: 4,
            drop: 0.1,
            mix: Some(Mix::T2M),
        }
    }
}

/// The coefficients of ReMoDiffuse's four-way mix of the x0 predictions with both conditions,
/// the text only, the retrieval only and none (`remodiffuse.py` L269-298, L329-361).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Mix {
    /// `w = 1 + coarse_scale * t / T` of the coarse steps (t > T / 10).
    pub coarse_scale: f64,
    /// The weight of the prediction with both conditions at the fine steps.
    pub both: f64,
    /// The weight of the text-only prediction at the fine steps.
    pub text: f64,
    /// The weight of the retrieval-only prediction at the fine steps.
    pub retr: f64,
}

impl Mix {
    /// HumanML3D's coefficients (`configs/remodiffuse/remodiffuse_t2m.py` L93-98).
    pub const T2M: Mix = Mix {
        coarse_scale: 6.5,
        both: 0.52351,
        text: -0.28419,
        retr: 2.39872,
    };
    /// KIT-ML's coefficients (`configs/remodiffuse/remodiffuse_kit.py` L93-98).
    pub const KIT: Mix = Mix {
        coarse_scale: 4.0,
        both: 0.78123,
        text: 0.39284,
        retr: -0.12475,
    };

    /// The weights `[both, text, retr, none]` at `u = t / T`. Above u = 0.1 the official code
    /// flips one coin per step for the batch (`coin`): `w both + (1 - w) retr` or
    /// `w text + (1 - w) none`; below, fixed weights whose remainder goes to `none`.
    pub fn weights(&self, u: f64, coin: bool) -> [f64; 4] {
        let w = 1.0 + self.coarse_scale * u;
        if u > 0.1 {
            if coin {
                [w, 0.0, 1.0 - w, 0.0]
            } else {
                [0.0, w, 0.0, 1.0 - w]
            }
        } else {
            [
                self.both,
                self.text,
                self.retr,
                1.0 - self.both - self.text - self.retr,
            ]
        }
    }
}

/// The retrieved motions of a batch of B and what comes with them.
#[derive(Clone, Debug)]
pub struct Retrieved {
    /// Standardised motions `(B, R, F, feats)`.
    pub motions: Tensor,
    /// Raw token features `(B, L, Dt)` of the retrieved entry's task text (the raw-token path,
    /// [`RetrievalConfig`] None, reads only `motions`).
    pub text: Tensor,
    /// Their mask `(B, L)`, f32.
    pub text_mask: Tensor,
    /// `(B,)` f32; 0 drops the row's retrieval (training dropout, the mix's condition sets).
    pub mask: Tensor,
}

impl Retrieved {
    /// Concatenates along the batch `parts`, with the retrieval mask of each part times its
    /// factor (1 keeps it, 0 drops it): the batched condition sets of guided sampling.
    pub fn repeat_masked(&self, parts: &[f32]) -> Result<Retrieved> {
        let cat = |t: &Tensor| Tensor::cat(&vec![t; parts.len()], 0);
        let masks = parts
            .iter()
            .map(|&f| &self.mask * f as f64)
            .collect::<Result<Vec<_>>>()?;
        Ok(Retrieved {
            motions: cat(&self.motions)?,
            text: cat(&self.text)?,
            text_mask: cat(&self.text_mask)?,
            mask: Tensor::cat(&masks, 0)?,
        })
    }

    /// Drops each row's retrieval with probability `p` (training dropout).
    pub fn drop_rows(&mut self, p: f64, rng: &mut impl rand::Rng) -> Result<()> {
        let b = self.mask.dims1()?;
        let keep: Vec<f32> = (0..b)
            .map(|_| if rng.random_bool(p) { 0.0 } else { 1.0 })
            .collect();
        self.mask = (&self.mask * Tensor::from_vec(keep, b, self.mask.device())?)?;
        Ok(())
    }

    /// The rows `start..start + len`.
    pub fn narrow(&self, start: usize, len: usize) -> Result<Retrieved> {
        Ok(Retrieved {
            motions: self.motions.narrow(0, start, len)?,
            text: self.text.narrow(0, start, len)?,
            text_mask: self.text_mask.narrow(0, start, len)?,
            mask: self.mask.narrow(0, start, len)?,
        })
    }
}

/// What the encoder hands each decoder layer: the retrieved keys' input `(B, M, 2C)` (motion and
/// text features side by side), the values' input `(B, M, C)` and their mask `(B, M)`.
pub type RetrInputs = (Tensor, Tensor, Tensor);

/// One block of the motion encoder: efficient self-attention without stylization, then the
/// FFN of `remodiffuse.py` L39-51 (no layer norm), each added residually.
struct Block {
    norm: LayerNorm,
    query: Linear,
    key: Linear,
    value: Linear,
    l1: Linear,
    l2: Linear,
}

/// The retrieved-motion encoder (`RetrievalDatabase`'s motion half; the text half is reduced to
/// one projection of the pooled tokens, see `docs/deviations.md`).
pub struct RetrievalEncoder {
    motion_proj: Linear,
    pos: Tensor,
    blocks: Vec<Block>,
    text_proj: Linear,
    stride: usize,
    heads: usize,
    gelu: GeluKind,
    feats: usize,
    text_dim: usize,
}

impl RetrievalEncoder {
    /// The encoder of width `latent` (heads, FFN width and GELU as the decoder's) for motions of
    /// `feats` values over at most `max_frames` frames and text tokens of width `text_dim`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        rc: &RetrievalConfig,
        latent: usize,
        heads: usize,
        ff: usize,
        gelu: GeluKind,
        max_frames: usize,
        feats: usize,
        text_dim: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        if rc.stride == 0 {
            candle_core::bail!("the retrieval stride must be at least 1");
        }
        // rand's random_bool panics outside [0, 1]; a config must fail at load, not in training.
        if !(0.0..=1.0).contains(&rc.drop) {
            candle_core::bail!("the retrieval dropout {} is not in [0, 1]", rc.drop);
        }
        let blocks = (0..rc.layers)
            .map(|i| {
                let (sa, ffn) = (
                    vb.pp(format!("blocks.{i}.sa")),
                    vb.pp(format!("blocks.{i}.ffn")),
                );
                Ok(Block {
                    norm: layer_norm(latent, 1e-5, sa.pp("norm"))?,
                    query: linear(latent, latent, sa.pp("query"))?,
                    key: linear(latent, latent, sa.pp("key"))?,
                    value: linear(latent, latent, sa.pp("value"))?,
                    l1: linear(latent, ff, ffn.pp("linear1"))?,
                    l2: zero_linear(ff, latent, ffn.pp("linear2"))?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(RetrievalEncoder {
            motion_proj: linear(feats, latent, vb.pp("motion_proj"))?,
            // Its own table, not the decoder's (`motion_pos_embedding`, randn init).
            pos: vb.get_with_hints(
                (max_frames, latent),
                "motion_pos_embedding",
                candle_nn::Init::Randn {
                    mean: 0.0,
                    stdev: 1.0,
                },
            )?,
            blocks,
            text_proj: linear(text_dim, latent, vb.pp("text_proj"))?,
            stride: rc.stride,
            heads,
            gelu,
            feats,
            text_dim,
        })
    }

    /// Encodes a batch of `b` rows' retrieval (shapes checked: bad input is an error).
    pub fn forward(&self, r: &Retrieved, b: usize) -> Result<RetrInputs> {
        let (rb, n, f, feats) = r.motions.dims4()?;
        let (tb, l, dt) = r.text.dims3()?;
        let (mb, ml) = r.text_mask.dims2()?;
        let gb = r.mask.dims1()?;
        if [rb, tb, mb, gb].iter().any(|&x| x != b) || ml != l {
            candle_core::bail!(
                "retrieval of {rb} motions, {tb} texts ({mb} x {ml} mask) and {gb} masks for a batch of {b} ({l} tokens)"
            );
        }
        if feats != self.feats || dt != self.text_dim {
            candle_core::bail!(
                "retrieved motions of {feats} values and text of width {dt}; the network takes {} and {}",
                self.feats,
                self.text_dim
            );
        }
        let max = self.pos.dim(0)?;
        if n == 0 || f == 0 || f > max {
            candle_core::bail!("{n} retrieved motions of {f} frames (at most {max} frames)");
        }
        let c = self.pos.dim(1)?;
        let m = r.motions.reshape((b * n, f, feats))?;
        let mut h = self
            .motion_proj
            .forward(&m)?
            .broadcast_add(&self.pos.narrow(0, 0, f)?.unsqueeze(0)?)?;
        // Every frame is present (one F for every sequence), so no padding mask.
        let ones = Tensor::ones((b * n, f, 1), DType::F32, m.device())?;
        for blk in &self.blocks {
            let hn = blk.norm.forward(&h)?;
            let y = linear_attention(
                blk.query.forward(&hn)?,
                blk.key.forward(&hn)?,
                blk.value.forward(&hn)?,
                &ones,
                self.heads,
            )?;
            h = (h + y)?;
            h = (&h + blk.l2.forward(&self.gelu.apply(&blk.l1.forward(&h)?)?)?)?;
        }
        // Strided after the encoder, as the official code (L233-238), so every frame informs it.
        let keep: Vec<u32> = (0..f).step_by(self.stride).map(|i| i as u32).collect();
        let tokens = n * keep.len();
        let keep = Tensor::new(keep.as_slice(), m.device())?;
        let re_motion = h.index_select(&keep, 1)?.reshape((b, tokens, c))?;
        let tm = r.text_mask.unsqueeze(D::Minus1)?;
        let pooled = r
            .text
            .broadcast_mul(&tm)?
            .sum(1)?
            .broadcast_div(&tm.sum(1)?.clamp(1.0, f64::MAX)?)?;
        let re_text = self
            .text_proj
            .forward(&pooled)?
            .unsqueeze(1)?
            .broadcast_as((b, tokens, c))?
            .contiguous()?;
        let kin = Tensor::cat(&[&re_motion, &re_text], 2)?;
        let rmask = r
            .mask
            .unsqueeze(1)?
            .broadcast_as((b, tokens))?
            .contiguous()?;
        Ok((kin, re_motion, rmask))
    }
}

/// A decoder layer's key and value projections of the retrieved tokens (SMA's `retr_norm1`,
/// `key_retr`, `retr_norm2`, `value_retr`; the value zero-initialised as its `zero_module`).
pub struct RetrKv {
    norm1: LayerNorm,
    key: Linear,
    norm2: LayerNorm,
    value: Linear,
}

impl RetrKv {
    /// The projections of a decoder of width `latent`.
    pub fn new(latent: usize, vb: VarBuilder) -> Result<Self> {
        Ok(RetrKv {
            norm1: layer_norm(2 * latent, 1e-5, vb.pp("norm1"))?,
            key: linear(2 * latent, latent, vb.pp("key"))?,
            norm2: layer_norm(latent, 1e-5, vb.pp("norm2"))?,
            value: zero_linear(latent, latent, vb.pp("value"))?,
        })
    }

    /// Keys `(B, M, C)` and values `(B, M, C)` of the encoder's output.
    pub fn project(&self, r: &RetrInputs) -> Result<(Tensor, Tensor)> {
        Ok((
            self.key.forward(&self.norm1.forward(&r.0)?)?,
            self.value.forward(&self.norm2.forward(&r.1)?)?,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_mix_has_the_official_weights() {
        let close = |a: [f64; 4], b: [f64; 4]| {
            assert!(
                a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-9),
                "{a:?} vs {b:?}"
            );
            assert!(
                (a.iter().sum::<f64>() - 1.0).abs() < 1e-9,
                "{a:?} sums to 1"
            );
        };
        let w = 1.0 + 6.5 * 0.999;
        close(Mix::T2M.weights(0.999, true), [w, 0.0, 1.0 - w, 0.0]);
        close(Mix::T2M.weights(0.999, false), [0.0, w, 0.0, 1.0 - w]);
        // t = 100 of 1000 is a fine step (`t > 100` picks the coarse rule).
        close(
            Mix::T2M.weights(0.1, true),
            [0.52351, -0.28419, 2.39872, -1.63804],
        );
        close(
            Mix::KIT.weights(0.05, false),
            [0.78123, 0.39284, -0.12475, -0.04932],
        );
        let kit = 1.0 + 4.0 * 0.5;
        close(Mix::KIT.weights(0.5, true), [kit, 0.0, 1.0 - kit, 0.0]);
    }

    #[test]
    fn configs_without_the_field_keep_the_raw_token_path() {
        let old = serde_json::to_value(super::super::DenoiserConfig::small()).unwrap();
        assert!(old.get("retrieval").is_none(), "None is not written");
        let back: super::super::DenoiserConfig = serde_json::from_value(old).unwrap();
        assert_eq!(back.retrieval, None);
        let rc: RetrievalConfig = serde_json::from_str("{}").unwrap();
        assert_eq!(rc, RetrievalConfig::default());
        assert_eq!(rc.mix, Some(Mix::T2M));
        let null: RetrievalConfig = serde_json::from_str(r#"{"mix": null}"#).unwrap();
        assert_eq!(null.mix, None);
        assert!(serde_json::from_str::<RetrievalConfig>(r#"{"strid": 2}"#).is_err());
    }
}
