//! Building blocks of the ReMoDiffuse-style decoder (Zhang et al., ICCV 2023; mogen's
//! `remodiffuse` and `motiondiffuse` transformers): stylization blocks, efficient attention over
//! condition and motion tokens, the FFN, and a small pre-norm transformer encoder for text tokens.

use super::gelu::GeluKind;
use super::retrieval::{RetrInputs, RetrKv};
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
    pub(super) emb: Linear,
    pub(super) norm: LayerNorm,
    pub(super) out: Linear,
}

impl Stylization {
    /// A block for width `latent` conditioned on an embedding of width `time_dim`.
    pub fn new(latent: usize, time_dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Stylization {
            emb: linear(time_dim, 2 * latent, vb.pp("emb_layers"))?,
            norm: layer_norm(latent, 1e-5, vb.pp("norm"))?,
            out: zero_linear(latent, latent, vb.pp("out_layers"))?,
        })
    }

    /// `y` `(B, T, C)`, `emb` `(B, E)` -> `(B, T, C)`.
    pub fn forward(&self, y: &Tensor, emb: &Tensor) -> Result<Tensor> {
        let e = self
            .emb
            .forward(&candle_nn::ops::silu(emb)?)?
            .unsqueeze(1)?; // (B, 1, 2C)
        let c = y.dim(D::Minus1)?;
        let scale = e.narrow(D::Minus1, 0, c)?;
        let shift = e.narrow(D::Minus1, c, c)?;
        let h = self
            .norm
            .forward(y)?
            .broadcast_mul(&(scale + 1.0)?)?
            .broadcast_add(&shift)?;
        self.out.forward(&candle_nn::ops::silu(&h)?)
    }
}

/// Efficient (linear) attention of motion queries over [condition tokens; motion tokens].
pub struct EfficientAttention {
    pub(super) norm: LayerNorm,
    pub(super) cond_norm: LayerNorm,
    pub(super) query: Linear,
    pub(super) key: Linear,
    pub(super) value: Linear,
    /// Key and value projections of the condition tokens of their own (ReMoDiffuse's
    /// `key_text` / `value_text`); None: `key` and `value` serve condition and motion tokens.
    pub(super) cond_kv: Option<(Linear, Linear)>,
    /// Key and value projections of the retrieved motions' tokens (ReMoDiffuse's retrieval
    /// path); None: no such tokens.
    pub(super) retr: Option<RetrKv>,
    pub(super) heads: usize,
    pub(super) style: Stylization,
}

impl EfficientAttention {
    /// A block of width `latent` with `heads` heads; `split_kv` gives the condition tokens key
    /// and value projections of their own, `retr` the retrieved motions' tokens theirs.
    pub fn new(
        latent: usize,
        heads: usize,
        time_dim: usize,
        split_kv: bool,
        retr: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(EfficientAttention {
            norm: layer_norm(latent, 1e-5, vb.pp("norm"))?,
            cond_norm: layer_norm(latent, 1e-5, vb.pp("cond_norm"))?,
            query: linear(latent, latent, vb.pp("query"))?,
            key: linear(latent, latent, vb.pp("key"))?,
            value: linear(latent, latent, vb.pp("value"))?,
            cond_kv: if split_kv {
                Some((
                    linear(latent, latent, vb.pp("cond_key"))?,
                    linear(latent, latent, vb.pp("cond_value"))?,
                ))
            } else {
                None
            },
            retr: if retr {
                Some(RetrKv::new(latent, vb.pp("retr"))?)
            } else {
                None
            },
            heads,
            style: Stylization::new(latent, time_dim, vb.pp("proj_out"))?,
        })
    }

    /// `x` `(B, T, C)` motion tokens with mask `x_mask` `(B, T)`; `cond` `(B, N, C)` with mask
    /// `cond_mask` `(B, N)` (0 = absent); the retrieved tokens `retr` from
    /// [`super::retrieval::RetrievalEncoder`] when the block has their projections; `emb`
    /// `(B, E)`. Returns `x` plus the attention branch.
    pub fn forward(
        &self,
        x: &Tensor,
        x_mask: &Tensor,
        cond: &Tensor,
        cond_mask: &Tensor,
        retr: Option<&RetrInputs>,
        emb: &Tensor,
    ) -> Result<Tensor> {
        let xn = self.norm.forward(x)?;
        let cn = self.cond_norm.forward(cond)?;
        let (k, v) = match &self.cond_kv {
            Some((kc, vc)) => (
                Tensor::cat(&[kc.forward(&cn)?, self.key.forward(&xn)?], 1)?,
                Tensor::cat(&[vc.forward(&cn)?, self.value.forward(&xn)?], 1)?,
            ),
            None => {
                let kv_in = Tensor::cat(&[cn, xn.clone()], 1)?; // (B, N+T, C)
                (self.key.forward(&kv_in)?, self.value.forward(&kv_in)?)
            }
        };
        let (k, v, mask) = match (&self.retr, retr) {
            (None, None) => (k, v, Tensor::cat(&[cond_mask, x_mask], 1)?),
            // SMA's token order [text; retrieved; motion]: a masked retrieved token gets key
            // -1e6 and value 0 in `attend`, as `retr_cond` and `re_mask` do there (L66, L75).
            (Some(p), Some(r)) => {
                let (n, t) = (cond.dim(1)?, x.dim(1)?);
                let (kr, vr) = p.project(r)?;
                (
                    Tensor::cat(&[&k.narrow(1, 0, n)?, &kr, &k.narrow(1, n, t)?], 1)?,
                    Tensor::cat(&[&v.narrow(1, 0, n)?, &vr, &v.narrow(1, n, t)?], 1)?,
                    Tensor::cat(&[cond_mask, &r.2, x_mask], 1)?,
                )
            }
            (Some(_), None) => candle_core::bail!("this network needs the retrieved motions"),
            (None, Some(_)) => {
                candle_core::bail!("retrieved tokens for a block without their projections")
            }
        };
        self.attend(x, &xn, k, v, &mask.unsqueeze(D::Minus1)?, emb) // mask (B, N+M+T, 1)
    }

    /// Cross-attention only (MotionDiffuse): motion queries over the condition tokens alone.
    pub fn cross(
        &self,
        x: &Tensor,
        cond: &Tensor,
        cond_mask: &Tensor,
        emb: &Tensor,
    ) -> Result<Tensor> {
        let xn = self.norm.forward(x)?;
        let cn = self.cond_norm.forward(cond)?;
        let (k, v) = match &self.cond_kv {
            Some((kc, vc)) => (kc.forward(&cn)?, vc.forward(&cn)?),
            None => (self.key.forward(&cn)?, self.value.forward(&cn)?),
        };
        self.attend(x, &xn, k, v, &cond_mask.unsqueeze(D::Minus1)?, emb)
    }

    /// The attention of `xn`'s queries over keys `k` and values `v` `(B, N, C)` with `mask`
    /// `(B, N, 1)`, added to `x` through the stylization block.
    fn attend(
        &self,
        x: &Tensor,
        xn: &Tensor,
        k: Tensor,
        v: Tensor,
        mask: &Tensor,
        emb: &Tensor,
    ) -> Result<Tensor> {
        let y = linear_attention(self.query.forward(xn)?, k, v, mask, self.heads)?;
        x + self.style.forward(&y, emb)?
    }
}

/// Efficient attention `(B, T, C)` of queries `q` `(B, T, C)` (before their softmax) over keys
/// `k` and values `v` `(B, N, C)` with `mask` `(B, N, 1)`, in `heads` heads: shared by the
/// decoder and the retrieved-motion encoder ([`super::retrieval`]).
pub(super) fn linear_attention(
    q: Tensor,
    k: Tensor,
    v: Tensor,
    mask: &Tensor,
    heads: usize,
) -> Result<Tensor> {
    let (b, t, c) = q.dims3()?;
    let h = heads;
    let dh = c / h;
    let n = k.dim(1)?;
    let q = q.reshape((b, t, h, dh))?;
    // Absent tokens: key += -1e6 before the softmax over the sequence, value *= 0.
    let k = k
        .broadcast_add(&((mask.clone() - 1.0)? * 1e6)?)?
        .reshape((b, n, h, dh))?;
    let v = v.broadcast_mul(mask)?.reshape((b, n, h, dh))?;
    let q = candle_nn::ops::softmax_last_dim(&q)?; // over the head's features
    let k = candle_nn::ops::softmax(&k, 1)?; // over the sequence
    // attention = k^T v per head: (B, H, dh, dh); y = q attention: (B, H, T, dh).
    let k = k.permute((0, 2, 3, 1))?.contiguous()?; // (B, H, dh, N)
    let v = v.permute((0, 2, 1, 3))?.contiguous()?; // (B, H, N, dh)
    let attn = k.matmul(&v)?;
    let q = q.permute((0, 2, 1, 3))?.contiguous()?; // (B, H, T, dh)
    q.matmul(&attn)?
        .permute((0, 2, 1, 3))?
        .contiguous()?
        .reshape((b, t, c))
}

/// A depthwise convolution over frames (zero-padded, `kernel` taps per channel), then a
/// stylization block, added residually. Not in ReMoDiffuse: its efficient attention mixes frames
/// only through one global summary per head, so a frame cannot see its neighbours, and a smooth
/// wrist path cannot be read off a noisy input by averaging over nearby frames.
pub struct TemporalConv {
    pub(super) weight: Tensor,
    pub(super) bias: Tensor,
    pub(super) kernel: usize,
    pub(super) style: Stylization,
}

impl TemporalConv {
    /// A block of width `latent` with an odd `kernel`.
    pub fn new(latent: usize, kernel: usize, time_dim: usize, vb: VarBuilder) -> Result<Self> {
        if kernel.is_multiple_of(2) {
            candle_core::bail!("the temporal kernel must be odd, got {kernel}");
        }
        let bound = 1.0 / (kernel as f64).sqrt();
        let weight = vb.get_with_hints(
            (kernel, latent),
            "weight",
            candle_nn::Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        let bias = vb.get_with_hints(latent, "bias", candle_nn::Init::Const(0.0))?;
        Ok(TemporalConv {
            weight,
            bias,
            kernel,
            style: Stylization::new(latent, time_dim, vb.pp("proj_out"))?,
        })
    }

    /// `x` `(B, T, C)` with frame mask `x_mask` `(B, T)` (absent frames contribute nothing).
    pub fn forward(&self, x: &Tensor, x_mask: &Tensor, emb: &Tensor) -> Result<Tensor> {
        let (b, t, c) = x.dims3()?;
        let pad = self.kernel / 2;
        let xm = x.broadcast_mul(&x_mask.unsqueeze(D::Minus1)?)?;
        let zeros = Tensor::zeros((b, pad, c), x.dtype(), x.device())?;
        let padded = Tensor::cat(&[&zeros, &xm, &zeros], 1)?;
        // The taps side by side, (B, T, K, C), then one multiply and one sum: a few large
        // operations instead of two small ones per tap, since per-operation cost dominates here.
        let taps: Vec<Tensor> = (0..self.kernel)
            .map(|k| padded.narrow(1, k, t))
            .collect::<Result<_>>()?;
        let y = Tensor::stack(&taps, 2)?
            .broadcast_mul(&self.weight.reshape((1, 1, self.kernel, c))?)?
            .sum(2)?
            .broadcast_add(&self.bias.reshape((1, 1, c))?)?;
        x + self.style.forward(&y, emb)?
    }
}

/// Linear -> GELU -> zero-initialised Linear, then a stylization block, added residually.
pub struct Ffn {
    pub(super) l1: Linear,
    pub(super) l2: Linear,
    pub(super) gelu: GeluKind,
    pub(super) style: Stylization,
}

impl Ffn {
    /// An FFN of width `latent` with hidden width `ff` and activation `gelu`.
    pub fn new(
        latent: usize,
        ff: usize,
        time_dim: usize,
        gelu: GeluKind,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(Ffn {
            l1: linear(latent, ff, vb.pp("linear1"))?,
            l2: zero_linear(ff, latent, vb.pp("linear2"))?,
            gelu,
            style: Stylization::new(latent, time_dim, vb.pp("proj_out"))?,
        })
    }

    /// `x` `(B, T, C)` -> `x` plus the FFN branch.
    pub fn forward(&self, x: &Tensor, emb: &Tensor) -> Result<Tensor> {
        let y = self.l2.forward(&self.gelu.apply(&self.l1.forward(x)?)?)?;
        x + self.style.forward(&y, emb)?
    }
}

/// How a transformer encoder layer is arranged. The default is this project's pre-norm layer;
/// PyTorch's `nn.TransformerEncoderLayer`, which the cited code uses, is post-norm with an exact
/// GELU and dropout.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EncoderStyle {
    /// `x = LN(x + f(x))` (PyTorch's default) instead of `x = x + f(LN(x))`.
    pub post_norm: bool,
    /// The FFN's activation.
    pub gelu: GeluKind,
    /// Dropout on the attention weights, the attention output, the FFN's hidden layer and its
    /// output, in training only.
    pub dropout: f32,
}

/// A transformer encoder layer (softmax attention + GELU FFN), pre- or post-norm
/// ([`EncoderStyle`]).
pub struct EncoderLayer {
    norm1: LayerNorm,
    qkv: Linear,
    out: Linear,
    norm2: LayerNorm,
    ff1: Linear,
    ff2: Linear,
    heads: usize,
    style: EncoderStyle,
}

/// Dropout with probability `p` in training, the identity otherwise.
pub fn dropout(x: &Tensor, p: f32, train: bool) -> Result<Tensor> {
    if train && p > 0.0 {
        candle_nn::ops::dropout(x, p)
    } else {
        Ok(x.clone())
    }
}

impl EncoderLayer {
    /// A layer of width `dim`, `heads` heads, FFN width `ff`, arranged as `style`.
    pub fn new(
        dim: usize,
        heads: usize,
        ff: usize,
        style: EncoderStyle,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(EncoderLayer {
            norm1: layer_norm(dim, 1e-5, vb.pp("norm1"))?,
            qkv: linear(dim, 3 * dim, vb.pp("qkv"))?,
            out: linear(dim, dim, vb.pp("out"))?,
            norm2: layer_norm(dim, 1e-5, vb.pp("norm2"))?,
            ff1: linear(dim, ff, vb.pp("ff1"))?,
            ff2: linear(ff, dim, vb.pp("ff2"))?,
            heads,
            style,
        })
    }

    /// `x` `(B, L, C)`, `mask` `(B, L)` -> `(B, L, C)`; masked tokens are not attended to;
    /// `train` turns dropout on.
    pub fn forward(&self, x: &Tensor, mask: &Tensor, train: bool) -> Result<Tensor> {
        let p = self.style.dropout;
        if self.style.post_norm {
            let x = self
                .norm1
                .forward(&(x + dropout(&self.attention(x, mask, train)?, p, train)?)?)?;
            let y = dropout(&self.ffn(&x, train)?, p, train)?;
            self.norm2.forward(&(x + y)?)
        } else {
            let x = (x + dropout(
                &self.attention(&self.norm1.forward(x)?, mask, train)?,
                p,
                train,
            )?)?;
            let y = dropout(&self.ffn(&self.norm2.forward(&x)?, train)?, p, train)?;
            x + y
        }
    }

    /// The attention branch on (normed or raw) `x`.
    fn attention(&self, x: &Tensor, mask: &Tensor, train: bool) -> Result<Tensor> {
        let (b, l, c) = x.dims3()?;
        let (h, dh) = (self.heads, c / self.heads);
        let qkv = self
            .qkv
            .forward(x)?
            .reshape((b, l, 3, h, dh))?
            .permute((2, 0, 3, 1, 4))?; // (3, B, H, L, dh)
        let (q, k, v) = (
            qkv.get(0)?.contiguous()?,
            qkv.get(1)?.contiguous()?,
            qkv.get(2)?.contiguous()?,
        );
        let scores = (q.matmul(&k.transpose(2, 3)?.contiguous()?)? / (dh as f64).sqrt())?;
        let bias = ((mask.clone() - 1.0)? * 1e9)?.reshape((b, 1, 1, l))?;
        let att = candle_nn::ops::softmax_last_dim(&scores.broadcast_add(&bias)?)?;
        let att = dropout(&att, self.style.dropout, train)?;
        let y = att
            .matmul(&v)?
            .permute((0, 2, 1, 3))?
            .contiguous()?
            .reshape((b, l, c))?;
        self.out.forward(&y)
    }

    /// The FFN branch on (normed or raw) `x`.
    fn ffn(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let hid = self.style.gelu.apply(&self.ff1.forward(x)?)?;
        self.ff2.forward(&dropout(&hid, self.style.dropout, train)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    /// Max absolute difference per frame between two `(1, T, C)` tensors.
    fn frame_diff(a: &Tensor, b: &Tensor) -> Vec<f32> {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max(D::Minus1)
            .unwrap()
            .squeeze(0)
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    #[test]
    fn the_temporal_convolution_sees_only_its_neighbours_and_unmasked_frames() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let conv =
            TemporalConv::new(8, 5, 4, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
        let (x, emb) = (
            Tensor::randn(0f32, 1.0, (1, 20, 8), &dev).unwrap(),
            Tensor::randn(0f32, 1.0, (1, 4), &dev).unwrap(),
        );
        let mask = Tensor::ones((1, 20), DType::F32, &dev).unwrap();
        // Fresh, the branch is zero (its output layer is zero-initialised): the block is the identity.
        assert!(
            frame_diff(&conv.forward(&x, &mask, &emb).unwrap(), &x)
                .iter()
                .all(|d| *d == 0.0)
        );
        for var in vm.all_vars() {
            var.set(&Tensor::randn(0f32, 0.5, var.shape(), &dev).unwrap())
                .unwrap();
        }
        let base = conv.forward(&x, &mask, &emb).unwrap();
        let bump = Tensor::zeros((1, 20, 8), DType::F32, &dev)
            .unwrap()
            .slice_assign(
                &[0..1, 10..11, 0..8],
                &Tensor::ones((1, 1, 8), DType::F32, &dev).unwrap(),
            )
            .unwrap();
        let moved = frame_diff(
            &conv.forward(&(&x + &bump).unwrap(), &mask, &emb).unwrap(),
            &base,
        );
        for (f, d) in moved.iter().enumerate() {
            assert_eq!(*d > 0.0, (8..=12).contains(&f), "frame {f} moved by {d}");
        }
        // A masked frame reaches no other frame.
        let masked = mask
            .slice_assign(
                &[0..1, 10..11],
                &Tensor::zeros((1, 1), DType::F32, &dev).unwrap(),
            )
            .unwrap();
        let base = conv.forward(&x, &masked, &emb).unwrap();
        let moved = frame_diff(
            &conv.forward(&(&x + &bump).unwrap(), &masked, &emb).unwrap(),
            &base,
        );
        for (f, d) in moved.iter().enumerate() {
            assert_eq!(*d > 0.0, f == 10, "frame {f} moved by {d}");
        }
        assert!(
            TemporalConv::new(8, 4, 4, VarBuilder::from_varmap(&vm, DType::F32, &dev)).is_err(),
            "an even kernel has no centre"
        );
    }
}
