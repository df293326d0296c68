//! Building blocks of the ReMoDiffuse-style decoder (Zhang et al., ICCV 2023; mogen's
//! `remodiffuse` and `motiondiffuse` transformers): stylization blocks, efficient attention over
//! condition and motion tokens, the FFN, and a small pre-norm transformer encoder for text tokens.

use candle_core::{D, Module, Result, Tensor};
use candle_nn::{LayerNorm, Linear, VarBuilder, layer_norm, linear};

/// A linear layer whose weights and bias start at zero (ReMoDiffuse's `zero_module`), so each
/// residual branch starts as the identity.
pub fn zero_linear(i: usize, o: usize, vb: VarBuilder) -> Result<Linear> {
    let w = vb.get_with_hints((o, i), "weight", candle_nn::Init::Const(0.0))?;
    let b = vb.get_with_hints(o, "bias", candle_nn::Init::Const(0.0))?;
    Ok(Linear::new(w, Some(b)))
}

/// `h = LN(y) * (1 + scale) + shift` with `(scale, shift) = Linear(SiLU(emb))`, then
/// SiLU -> zero-initialised Linear.
pub struct Stylization {
    emb: Linear,
    norm: LayerNorm,
    out: Linear,
}

impl Stylization {
    /// A block for width `latent` conditioned on an embedding of width `time_dim`.
    pub fn new(latent: usize, time_dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Stylization { emb: linear(time_dim, 2 * latent, vb.pp("emb_layers"))?, norm: layer_norm(latent, 1e-5, vb.pp("norm"))?, out: zero_linear(latent, latent, vb.pp("out_layers"))? })
    }

    /// `y` `(B, T, C)`, `emb` `(B, E)` -> `(B, T, C)`.
    pub fn forward(&self, y: &Tensor, emb: &Tensor) -> Result<Tensor> {
        let e = self.emb.forward(&candle_nn::ops::silu(emb)?)?.unsqueeze(1)?; // (B, 1, 2C)
        let c = y.dim(D::Minus1)?;
        let scale = e.narrow(D::Minus1, 0, c)?;
        let shift = e.narrow(D::Minus1, c, c)?;
        let h = self.norm.forward(y)?.broadcast_mul(&(scale + 1.0)?)?.broadcast_add(&shift)?;
        self.out.forward(&candle_nn::ops::silu(&h)?)
    }
}

/// Efficient (linear) attention of motion queries over [condition tokens; motion tokens].
pub struct EfficientAttention {
    norm: LayerNorm,
    cond_norm: LayerNorm,
    query: Linear,
    key: Linear,
    value: Linear,
    heads: usize,
    style: Stylization,
}

impl EfficientAttention {
    /// A block of width `latent` with `heads` heads.
    pub fn new(latent: usize, heads: usize, time_dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(EfficientAttention {
            norm: layer_norm(latent, 1e-5, vb.pp("norm"))?,
            cond_norm: layer_norm(latent, 1e-5, vb.pp("cond_norm"))?,
            query: linear(latent, latent, vb.pp("query"))?,
            key: linear(latent, latent, vb.pp("key"))?,
            value: linear(latent, latent, vb.pp("value"))?,
            heads,
            style: Stylization::new(latent, time_dim, vb.pp("proj_out"))?,
        })
    }

    /// `x` `(B, T, C)` motion tokens with mask `x_mask` `(B, T)`; `cond` `(B, N, C)` with mask
    /// `cond_mask` `(B, N)` (0 = absent); `emb` `(B, E)`. Returns `x` plus the attention branch.
    pub fn forward(&self, x: &Tensor, x_mask: &Tensor, cond: &Tensor, cond_mask: &Tensor, emb: &Tensor) -> Result<Tensor> {
        let xn = self.norm.forward(x)?;
        let kv_in = Tensor::cat(&[self.cond_norm.forward(cond)?, xn.clone()], 1)?; // (B, N+T, C)
        let mask = Tensor::cat(&[cond_mask, x_mask], 1)?.unsqueeze(D::Minus1)?; // (B, N+T, 1)
        self.attend(x, &xn, &kv_in, &mask, emb)
    }

    /// Cross-attention only (MotionDiffuse): motion queries over the condition tokens alone.
    pub fn cross(&self, x: &Tensor, cond: &Tensor, cond_mask: &Tensor, emb: &Tensor) -> Result<Tensor> {
        let xn = self.norm.forward(x)?;
        self.attend(x, &xn, &self.cond_norm.forward(cond)?, &cond_mask.unsqueeze(D::Minus1)?, emb)
    }

    fn attend(&self, x: &Tensor, xn: &Tensor, kv_in: &Tensor, mask: &Tensor, emb: &Tensor) -> Result<Tensor> {
        let (b, t, c) = x.dims3()?;
        let h = self.heads;
        let dh = c / h;
        let n = kv_in.dim(1)?;
        let q = self.query.forward(xn)?.reshape((b, t, h, dh))?;
        // Absent tokens: key += -1e6 before the softmax over the sequence, value *= 0.
        let k = self.key.forward(kv_in)?.broadcast_add(&((mask.clone() - 1.0)? * 1e6)?)?.reshape((b, n, h, dh))?;
        let v = self.value.forward(kv_in)?.broadcast_mul(mask)?.reshape((b, n, h, dh))?;
        let q = candle_nn::ops::softmax_last_dim(&q)?; // over the head's features
        let k = candle_nn::ops::softmax(&k, 1)?; // over the sequence
        // attention = k^T v per head: (B, H, dh, dh); y = q attention: (B, H, T, dh).
        let k = k.permute((0, 2, 3, 1))?.contiguous()?; // (B, H, dh, N)
        let v = v.permute((0, 2, 1, 3))?.contiguous()?; // (B, H, N, dh)
        let attn = k.matmul(&v)?;
        let q = q.permute((0, 2, 1, 3))?.contiguous()?; // (B, H, T, dh)
        let y = q.matmul(&attn)?.permute((0, 2, 1, 3))?.contiguous()?.reshape((b, t, c))?;
        x + self.style.forward(&y, emb)?
    }
}

/// Linear -> GELU -> zero-initialised Linear, then a stylization block, added residually.
pub struct Ffn {
    l1: Linear,
    l2: Linear,
    style: Stylization,
}

impl Ffn {
    /// An FFN of width `latent` with hidden width `ff`.
    pub fn new(latent: usize, ff: usize, time_dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Ffn { l1: linear(latent, ff, vb.pp("linear1"))?, l2: zero_linear(ff, latent, vb.pp("linear2"))?, style: Stylization::new(latent, time_dim, vb.pp("proj_out"))? })
    }

    /// `x` `(B, T, C)` -> `x` plus the FFN branch.
    pub fn forward(&self, x: &Tensor, emb: &Tensor) -> Result<Tensor> {
        let y = self.l2.forward(&super::gelu::gelu_tanh(&self.l1.forward(x)?)?)?;
        x + self.style.forward(&y, emb)?
    }
}

/// A pre-norm transformer encoder layer (softmax attention + GELU FFN) for text tokens.
pub struct EncoderLayer {
    norm1: LayerNorm,
    qkv: Linear,
    out: Linear,
    norm2: LayerNorm,
    ff1: Linear,
    ff2: Linear,
    heads: usize,
}

impl EncoderLayer {
    /// A layer of width `dim`, `heads` heads, FFN width `ff`.
    pub fn new(dim: usize, heads: usize, ff: usize, vb: VarBuilder) -> Result<Self> {
        Ok(EncoderLayer {
            norm1: layer_norm(dim, 1e-5, vb.pp("norm1"))?,
            qkv: linear(dim, 3 * dim, vb.pp("qkv"))?,
            out: linear(dim, dim, vb.pp("out"))?,
            norm2: layer_norm(dim, 1e-5, vb.pp("norm2"))?,
            ff1: linear(dim, ff, vb.pp("ff1"))?,
            ff2: linear(ff, dim, vb.pp("ff2"))?,
            heads,
        })
    }

    /// `x` `(B, L, C)`, `mask` `(B, L)` -> `(B, L, C)`; masked tokens are not attended to.
    pub fn forward(&self, x: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let (b, l, c) = x.dims3()?;
        let (h, dh) = (self.heads, c / self.heads);
        let qkv = self.qkv.forward(&self.norm1.forward(x)?)?.reshape((b, l, 3, h, dh))?.permute((2, 0, 3, 1, 4))?; // (3, B, H, L, dh)
        let (q, k, v) = (qkv.get(0)?.contiguous()?, qkv.get(1)?.contiguous()?, qkv.get(2)?.contiguous()?);
        let scores = (q.matmul(&k.transpose(2, 3)?.contiguous()?)? / (dh as f64).sqrt())?;
        let bias = ((mask.clone() - 1.0)? * 1e9)?.reshape((b, 1, 1, l))?;
        let att = candle_nn::ops::softmax_last_dim(&scores.broadcast_add(&bias)?)?;
        let y = att.matmul(&v)?.permute((0, 2, 1, 3))?.contiguous()?.reshape((b, l, c))?;
        let x = (x + self.out.forward(&y)?)?;
        let y = self.ff2.forward(&super::gelu::gelu_tanh(&self.ff1.forward(&self.norm2.forward(&x)?)?)?)?;
        x + y
    }
}
