//! The decoder's forward pass for sampling, fused: the same network as
//! [`Denoiser::forward_encoded`] (SIGHT-Fusion and ReMoDiffuse bodies, f32 on the CPU), computed
//! over the weights' own memory with one pass per stylization block (layer norm + modulation +
//! SiLU), attention without permute copies, and every matmul through `gemm` split by rows over
//! candle's worker pool (the same threads as candle's element-wise ops, so no second pool and no
//! core lost to a spinning worker while the other pool runs a matmul).
//!
//! Why: a step at F = 196 is about 170 small candle operations, each a pass over memory plus a
//! wake-up of the worker thread; their overhead, not the 300 MFLOP, was most of the step
//! (issue 18). Without autograd: the sampler's prediction is never differentiated.

use super::fastexp::exp;
use super::layers::{EfficientAttention, Ffn, Stylization, TemporalConv};
use super::{Body, Denoiser};
use crate::util::wide;
use candle_core::TensorId;
use candle_core::{CpuStorage, DType, Device, Result, Storage, Tensor, bail};
use candle_nn::{LayerNorm, Linear};
use std::collections::HashMap;
use std::ops::Range;
use std::sync::Arc;

/// Runs `f` on a contiguous f32 CPU tensor's values, in place (no copy).
fn view<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let (st, l) = t.storage_and_layout();
    let Storage::Cpu(CpuStorage::F32(v)) = &*st else {
        bail!("fused forward: f32 CPU tensors only")
    };
    let Some((a, b)) = l.contiguous_offsets() else {
        bail!("fused forward: a weight is not contiguous")
    };
    f(&v[a..b])
}

/// Values of a tensor as a contiguous f32 vector (inputs: small, copied once per step).
fn values(t: &Tensor) -> Result<Vec<f32>> {
    t.to_dtype(DType::F32)?.flatten_all()?.to_vec1()
}

/// A raw pointer the pool's threads share; each writes only its own rows.
#[derive(Clone, Copy)]
struct Shared(*mut f32);
unsafe impl Send for Shared {}
unsafe impl Sync for Shared {}

/// Work below this many multiply-adds runs on the calling thread. Handing a pass to the worker
/// costs a barrier, and on an oversubscribed machine the worker may wait a whole timeslice to be
/// scheduled: with 100,000 here a 100-step DDIM sample at F = 48 took 4.9-11 s under load
/// 15 against 0.48 s with every pass on the calling thread (`CANDLE_NUM_THREADS=1`).
const PAR_MIN: usize = 2_000_000;

/// Calls `f(rows, out_rows)` over `rows` rows of `out` (each `width` wide), split between the
/// calling thread and candle's workers when the work (`cost` per row) is large enough.
fn par_rows(
    rows: usize,
    width: usize,
    cost: usize,
    out: &mut [f32],
    f: impl Fn(Range<usize>, &mut [f32]) + Sync,
) {
    let pool = candle_core::utils::barrier_pool();
    let n = pool.n_workers() + 1;
    if n == 1 || rows < 2 || rows * cost < PAR_MIN {
        f(0..rows, out);
        return;
    }
    let ptr = Shared(out.as_mut_ptr());
    let chunk = rows.div_ceil(n);
    pool.execute(|tid| {
        // The whole wrapper, not its raw-pointer field (which is not Sync), is what the closure
        // must capture.
        #[allow(clippy::redundant_locals)]
        let ptr = ptr;
        let start = (tid * chunk).min(rows);
        let end = ((tid + 1) * chunk).min(rows);
        if start < end {
            // SAFETY: the ranges of the threads are disjoint and inside `out`.
            let part = unsafe {
                std::slice::from_raw_parts_mut(ptr.0.add(start * width), (end - start) * width)
            };
            f(start..end, part);
        }
    });
}

/// `out[r, j] (+)= sum_k a[r, k] w[j, k]` for `rows` rows of `a` (`k` wide), row-major, with
/// `w` either `(n, k)` row-major or, when `wt`, its transpose `(k, n)` row-major;
/// single-threaded (callers split rows).
#[allow(clippy::too_many_arguments)]
fn gemm_nt(
    a: &[f32],
    rows: usize,
    k: usize,
    w: &[f32],
    wt: bool,
    n: usize,
    out: &mut [f32],
    acc: bool,
) {
    assert!(a.len() >= rows * k && w.len() >= n * k && out.len() >= rows * n);
    let (w_cs, w_rs) = if wt { (1, n as isize) } else { (k as isize, 1) };
    // SAFETY: the strides describe the slices' own row-major layouts, checked above.
    unsafe {
        gemm::gemm(
            rows,
            n,
            k,
            out.as_mut_ptr(),
            1,
            n as isize,
            acc,
            a.as_ptr(),
            1,
            k as isize,
            w.as_ptr(),
            w_cs,
            w_rs,
            if acc { 1.0 } else { 0.0 },
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// `out (+)= x W^T + b` over `rows` rows, split between the threads (`w` as in [`gemm_nt`]).
#[allow(clippy::too_many_arguments)]
fn linear_raw(
    x: &[f32],
    rows: usize,
    k: usize,
    w: &[f32],
    wt: bool,
    n: usize,
    b: Option<&[f32]>,
    out: &mut [f32],
    acc: bool,
) {
    if rows <= MATVEC_ROWS && !wt {
        return matvec(x, rows, k, w, n, b, out, acc);
    }
    par_rows(rows, n, n * k, out, |r, o| {
        if let Some(b) = b {
            for row in o.chunks_exact_mut(n) {
                if acc {
                    row.iter_mut().zip(b).for_each(|(y, b)| *y += b);
                } else {
                    row.copy_from_slice(b);
                }
            }
        }
        gemm_nt(
            &x[r.start * k..r.end * k],
            r.len(),
            k,
            w,
            wt,
            n,
            o,
            acc || b.is_some(),
        );
    })
}

/// Products with at most this many rows (the timestep embedding, the stylization blocks'
/// modulation: one row per sample) take [`matvec`].
const MATVEC_ROWS: usize = 4;

/// `out (+)= x W^T + b` for a few rows of `x` and `w` `(n, k)` row-major, as dot products of
/// contiguous rows in eight lanes. Why: gemm sends these shapes to a horizontal kernel that
/// took 7% of a step at F = 196 for 0.6% of its multiply-adds; the product is bound by reading
/// `w` once, which this does at memory speed.
#[allow(clippy::too_many_arguments)]
fn matvec(
    x: &[f32],
    rows: usize,
    k: usize,
    w: &[f32],
    n: usize,
    b: Option<&[f32]>,
    out: &mut [f32],
    acc: bool,
) {
    wide(
        #[inline(always)]
        || {
            for (j, wj) in w.chunks_exact(k).take(n).enumerate() {
                for r in 0..rows {
                    let xr = &x[r * k..(r + 1) * k];
                    let mut lanes = [0f32; 8];
                    let (wc, xc) = (wj.chunks_exact(8), xr.chunks_exact(8));
                    let tail: f32 = wc
                        .remainder()
                        .iter()
                        .zip(xc.remainder())
                        .map(|(a, b)| a * b)
                        .sum();
                    for (a, bb) in wc.zip(xc) {
                        for ((l, a), bb) in lanes.iter_mut().zip(a).zip(bb) {
                            *l += a * bb;
                        }
                    }
                    let dot = lanes.iter().sum::<f32>() + tail + b.map_or(0.0, |b| b[j]);
                    let o = &mut out[r * n + j];
                    *o = if acc { *o + dot } else { dot };
                }
            }
        },
    )
}

/// Transposed copies `(k, n)` of the weights of the linear layers the fused pass applies to
/// every frame, by tensor id. Why: gemm computes a row-major product as its transpose, which
/// makes an `(n, k)` weight the operand it must pack on every call (9% of a step at F = 196);
/// a `(k, n)` copy it reads in place. Built on the first fused pass and dropped by
/// [`Denoiser::weights_changed`].
pub(super) struct Weights(HashMap<TensorId, Vec<f32>>);

impl Weights {
    /// The transposed weights of `d`'s decoder body and frame-wise layers.
    fn of(
        d: &Denoiser,
        attn: &[EfficientAttention],
        convs: &[TemporalConv],
        ffns: &[Ffn],
    ) -> Result<Weights> {
        let mut ls: Vec<&Linear> = vec![&d.joint_embed, &d.out];
        for a in attn {
            ls.extend([&a.query, &a.key, &a.value, &a.style.out]);
        }
        ls.extend(convs.iter().map(|c| &c.style.out));
        for f in ffns {
            ls.extend([&f.l1, &f.l2, &f.style.out]);
        }
        let mut map = HashMap::new();
        for l in ls {
            let t = l.weight().t()?.contiguous()?;
            map.insert(l.weight().id(), values(&t)?);
        }
        Ok(Weights(map))
    }
}

/// `out (+)= x W^T + b` for a candle `Linear` over `rows` rows of `x`, with its transposed
/// weight from `wt` where that holds one.
fn linear(
    l: &Linear,
    wt: &Weights,
    x: &[f32],
    rows: usize,
    out: &mut [f32],
    acc: bool,
) -> Result<()> {
    let (n, k) = l.weight().dims2()?;
    if x.len() != rows * k || out.len() != rows * n {
        bail!("fused forward: a linear layer's input does not match its weight");
    }
    let mut run = |w: &[f32], t: bool| match l.bias() {
        Some(bt) => view(bt, |bs| {
            linear_raw(x, rows, k, w, t, n, Some(bs), out, acc);
            Ok(())
        }),
        None => {
            linear_raw(x, rows, k, w, t, n, None, out, acc);
            Ok(())
        }
    };
    match wt.0.get(&l.weight().id()) {
        Some(w) => run(w, true),
        None => view(l.weight(), |w| run(w, false)),
    }
}

/// A fresh `rows x n` output of `l` applied to `x`.
fn linear_new(l: &Linear, wt: &Weights, x: &[f32], rows: usize) -> Result<Vec<f32>> {
    let n = l.weight().dim(0)?;
    let mut out = vec![0f32; rows * n];
    linear(l, wt, x, rows, &mut out, false)?;
    Ok(out)
}

#[inline(always)]
fn silu(x: f32) -> f32 {
    x / (1.0 + exp(-x))
}

/// Sum of `v` in eight lanes: an f32 iterator sum is sequential (IEEE order), so it does not
/// vectorise; eight partial sums do (the order differs from a plain sum only by rounding).
#[inline(always)]
fn lane_sum(v: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0f32; 8];
    let chunks = v.chunks_exact(8);
    let rest = chunks.remainder();
    for ch in chunks {
        for (a, x) in acc.iter_mut().zip(ch) {
            *a += f(*x);
        }
    }
    acc.iter().sum::<f32>() + rest.iter().map(|x| f(*x)).sum::<f32>()
}

/// Maximum of `v` in eight lanes (as [`lane_sum`]; a NaN-aware fold does not vectorise).
#[inline(always)]
fn lane_max(v: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; 8];
    let chunks = v.chunks_exact(8);
    let rest = chunks.remainder();
    for ch in chunks {
        for (a, x) in acc.iter_mut().zip(ch) {
            *a = if *x > *a { *x } else { *a };
        }
    }
    acc.iter()
        .chain(rest)
        .fold(f32::NEG_INFINITY, |a, &x| if x > a { x } else { a })
}

/// Layer norm of each `c`-wide row into `out`, then `post(row index, out row)`.
fn norm_rows(
    ln: &LayerNorm,
    x: &[f32],
    c: usize,
    out: &mut [f32],
    post: impl Fn(usize, &mut [f32]) + Sync,
) -> Result<()> {
    let eps = ln.eps() as f32;
    let bias = ln
        .bias()
        .ok_or_else(|| candle_core::Error::Msg("fused forward: layer norm without bias".into()))?;
    view(ln.weight(), |g| {
        view(bias, |b| {
            par_rows(x.len() / c, c, 8 * c, out, |r, o| {
                wide(
                    #[inline(always)]
                    || {
                        for (i, (xr, orow)) in x[r.start * c..r.end * c]
                            .chunks_exact(c)
                            .zip(o.chunks_exact_mut(c))
                            .enumerate()
                        {
                            let mean = lane_sum(xr, |v| v) / c as f32;
                            let var = lane_sum(xr, |v| (v - mean) * (v - mean)) / c as f32;
                            let inv = 1.0 / (var + eps).sqrt();
                            // Zipped, not indexed: bounds checks would keep the loop scalar.
                            for (((o, x), g), b) in orow.iter_mut().zip(xr).zip(g).zip(b) {
                                *o = (x - mean) * inv * g + b;
                            }
                            post(r.start + i, orow);
                        }
                    },
                )
            });
            Ok(())
        })
    })
}

/// What every block of one step shares: sizes and `SiLU(emb)` per sample.
struct Step<'a> {
    wt: &'a Weights,
    b: usize,
    f: usize,
    c: usize,
    silu_emb: Vec<f32>,
}

/// `h += Stylization(y)`: `out(SiLU(LN(y) (1 + scale) + shift))`, the modulation from `emb`.
fn style(s: &Stylization, st: &Step, y: &[f32], h: &mut [f32]) -> Result<()> {
    let (c, f) = (st.c, st.f);
    let mod_ = linear_new(&s.emb, st.wt, &st.silu_emb, st.b)?; // (B, 2C): scale, shift
    let mut z = vec![0f32; y.len()];
    norm_rows(
        &s.norm,
        y,
        c,
        &mut z,
        #[inline(always)]
        |row, z| {
            let (scale, shift) = mod_[(row / f) * 2 * c..(row / f + 1) * 2 * c].split_at(c);
            for ((z, sc), sh) in z.iter_mut().zip(scale).zip(shift) {
                *z = silu(*z * (1.0 + sc) + sh);
            }
        },
    )?;
    linear(&s.out, st.wt, &z, y.len() / c, h, true)
}

fn attention(
    a: &EfficientAttention,
    st: &Step,
    cond: &[f32],
    cmask: &[f32],
    fmask: &[f32],
    h: &mut [f32],
) -> Result<()> {
    let (b, f, c) = (st.b, st.f, st.c);
    let n = cmask.len() / b;
    let (heads, s) = (a.heads, n + f);
    let dh = c / heads;
    let mut xn = vec![0f32; b * f * c];
    norm_rows(&a.norm, h, c, &mut xn, |_, _| {})?;
    let mut cn = vec![0f32; b * n * c];
    norm_rows(&a.cond_norm, cond, c, &mut cn, |_, _| {})?;
    // [condition tokens; motion tokens] per sample, and their mask.
    let mut kv = Vec::with_capacity(b * s * c);
    let mut mask = Vec::with_capacity(b * s);
    for i in 0..b {
        kv.extend_from_slice(&cn[i * n * c..(i + 1) * n * c]);
        kv.extend_from_slice(&xn[i * f * c..(i + 1) * f * c]);
        mask.extend_from_slice(&cmask[i * n..(i + 1) * n]);
        mask.extend_from_slice(&fmask[i * f..(i + 1) * f]);
    }
    let mut q = linear_new(&a.query, st.wt, &xn, b * f)?;
    let mut k = linear_new(&a.key, st.wt, &kv, b * s)?;
    let mut v = linear_new(&a.value, st.wt, &kv, b * s)?;
    // Absent tokens: key += -1e6 (before the softmax over the sequence), value *= 0.
    for (r, &m) in mask.iter().enumerate() {
        k[r * c..(r + 1) * c]
            .iter_mut()
            .for_each(|x| *x += (m - 1.0) * 1e6);
        v[r * c..(r + 1) * c].iter_mut().for_each(|x| *x *= m);
    }
    // Queries: softmax over each head's features.
    par_rows(b * f, c, 4 * c, &mut q, |_, rows| {
        wide(
            #[inline(always)]
            || {
                for head in rows.chunks_exact_mut(dh) {
                    let mx = lane_max(head);
                    head.iter_mut().for_each(|x| *x = exp(*x - mx));
                    let inv = 1.0 / lane_sum(head, |v| v);
                    head.iter_mut().for_each(|x| *x *= inv);
                }
            },
        )
    });
    let mut y = vec![0f32; b * f * c];
    let mut attn = vec![0f32; dh * dh];
    for i in 0..b {
        // Keys: softmax over the sequence, per feature (column).
        let kb = &mut k[i * s * c..(i + 1) * s * c];
        let mut mx = vec![f32::NEG_INFINITY; c];
        for row in kb.chunks_exact(c) {
            mx.iter_mut().zip(row).for_each(|(m, x)| *m = m.max(*x));
        }
        let mut sum = vec![0f32; c];
        wide(
            #[inline(always)]
            || {
                for row in kb.chunks_exact_mut(c) {
                    for ((x, m), s) in row.iter_mut().zip(&mx).zip(sum.iter_mut()) {
                        *x = exp(*x - m);
                        *s += *x;
                    }
                }
            },
        );
        let vb = &v[i * s * c..(i + 1) * s * c];
        for hd in 0..heads {
            let o = hd * dh;
            // attention = k^T v over the sequence (dh x dh), rows scaled by 1 / column sum.
            // SAFETY: strides address head `hd`'s columns of the (s, c) row-major k and v.
            unsafe {
                gemm::gemm(
                    dh,
                    dh,
                    s,
                    attn.as_mut_ptr(),
                    1,
                    dh as isize,
                    false,
                    kb.as_ptr().add(o),
                    c as isize,
                    1,
                    vb.as_ptr().add(o),
                    1,
                    c as isize,
                    0.0,
                    1.0,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                );
            }
            for d1 in 0..dh {
                let inv = 1.0 / sum[o + d1];
                attn[d1 * dh..(d1 + 1) * dh]
                    .iter_mut()
                    .for_each(|x| *x *= inv);
            }
            // y = q attention for the head's columns of this sample's frames.
            // SAFETY: as above, for the (f, c) row-major q and y of sample i.
            unsafe {
                gemm::gemm(
                    f,
                    dh,
                    dh,
                    y.as_mut_ptr().add(i * f * c + o),
                    1,
                    c as isize,
                    false,
                    q.as_ptr().add(i * f * c + o),
                    1,
                    c as isize,
                    attn.as_ptr(),
                    1,
                    dh as isize,
                    0.0,
                    1.0,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                );
            }
        }
    }
    style(&a.style, st, &y, h)
}

fn conv(cv: &TemporalConv, st: &Step, fmask: &[f32], h: &mut [f32]) -> Result<()> {
    let (f, c, kn) = (st.f, st.c, cv.kernel);
    let pad = kn / 2;
    let mut y = vec![0f32; h.len()];
    let hs: &[f32] = h;
    view(&cv.weight, |w| {
        view(&cv.bias, |bias| {
            par_rows(st.b * f, c, kn * c, &mut y, |r, out| {
                wide(
                    #[inline(always)]
                    || {
                        for (row, o) in r.clone().zip(out.chunks_exact_mut(c)) {
                            let (i, t) = (row / f, row % f);
                            o.copy_from_slice(bias);
                            for k in 0..kn {
                                let Some(src) = (t + k).checked_sub(pad).filter(|&x| x < f) else {
                                    continue;
                                };
                                let m = fmask[i * f + src];
                                if m == 0.0 {
                                    continue;
                                }
                                let xr = &hs[(i * f + src) * c..(i * f + src + 1) * c];
                                let wk = &w[k * c..(k + 1) * c];
                                for ((o, w), x) in o.iter_mut().zip(wk).zip(xr) {
                                    *o += w * x * m;
                                }
                            }
                        }
                    },
                )
            });
            Ok(())
        })
    })?;
    style(&cv.style, st, &y, h)
}

fn ffn(ff: &Ffn, st: &Step, h: &mut [f32]) -> Result<()> {
    let rows = st.b * st.f;
    let mut a = linear_new(&ff.l1, st.wt, h, rows)?;
    let width = a.len() / rows;
    par_rows(rows, width, 16 * width, &mut a, |_, o| {
        wide(
            #[inline(always)]
            || o.iter_mut().for_each(|x| *x = super::gelu::gelu(*x)),
        )
    });
    let y = linear_new(&ff.l2, st.wt, &a, rows)?;
    style(&ff.style, st, &y, h)
}

/// [`Denoiser::forward_encoded`] fused, or None where it does not apply (another body, dtype
/// or device); the caller then runs the candle graph.
pub(super) fn forward(
    d: &Denoiser,
    x: &Tensor,
    t: &Tensor,
    cond: &super::Encoded,
    frame_mask: &Tensor,
) -> Result<Option<Tensor>> {
    let Body::Decoder {
        attn,
        conv: convs,
        ffn: ffns,
    } = &d.body
    else {
        return Ok(None);
    };
    if !matches!(x.device(), Device::Cpu) || x.dtype() != DType::F32 || d.pos.dtype() != DType::F32
    {
        return Ok(None);
    }
    // The cited code's variants (the `paper` preset) take the candle graph: the fused pass
    // implements the shipped default's shared key / value projection and tanh GELU only.
    // Nor ReMoDiffuse's retrieval path (its encoder and retrieval keys and values).
    if d.cfg.split_kv
        || d.cfg.gelu != super::gelu::GeluKind::Tanh
        || d.retrieval.is_some()
        || cond.3.is_some()
    {
        return Ok(None);
    }
    let wt = {
        let mut cache = d.fused.lock().unwrap_or_else(|e| e.into_inner());
        match &*cache {
            Some(w) => w.clone(),
            None => cache
                .insert(Arc::new(Weights::of(d, attn, convs, ffns)?))
                .clone(),
        }
    };
    let wt = &*wt;
    let (b, f, feats) = x.dims3()?;
    let c = d.cfg.latent;
    if f > d.cfg.max_frames {
        bail!("{f} frames exceed the model's {} frames", d.cfg.max_frames);
    }
    // The embedding: MLP of the sinusoidal timestep embedding, plus the conditions' part.
    let half = c / 2;
    let ts = values(t)?;
    let mut sinus = vec![0f32; b * c];
    for (i, tv) in ts.iter().enumerate() {
        for j in 0..half {
            let arg = tv * (-(10000f64.ln()) * j as f64 / half as f64).exp() as f32;
            sinus[i * c + j] = arg.cos();
            sinus[i * c + half + j] = arg.sin();
        }
    }
    let mut te = linear_new(&d.time1, wt, &sinus, b)?;
    te.iter_mut().for_each(|v| *v = silu(*v));
    let mut emb = values(&cond.2)?;
    linear(&d.time2, wt, &te, b, &mut emb, true)?;
    let st = Step {
        wt,
        b,
        f,
        c,
        silu_emb: emb.iter().map(|&v| silu(v)).collect(),
    };
    let (tokens, cmask, fmask) = (values(&cond.0)?, values(&cond.1)?, values(frame_mask)?);
    if cmask.len() * c != tokens.len() || fmask.len() != b * f {
        bail!("fused forward: condition or frame mask shapes do not match x");
    }
    // Motion tokens: the joint embedding plus the position embedding.
    let mut h = linear_new(&d.joint_embed, wt, &values(x)?, b * f)?;
    view(&d.pos, |pos| {
        for row in 0..b * f {
            let p = &pos[(row % f) * c..(row % f + 1) * c];
            h[row * c..(row + 1) * c]
                .iter_mut()
                .zip(p)
                .for_each(|(v, p)| *v += p);
        }
        Ok(())
    })?;
    for (i, (a, ff)) in attn.iter().zip(ffns).enumerate() {
        attention(a, &st, &tokens, &cmask, &fmask, &mut h)?;
        if let Some(cv) = convs.get(i) {
            conv(cv, &st, &fmask, &mut h)?;
        }
        ffn(ff, &st, &mut h)?;
    }
    let out = linear_new(&d.out, wt, &h, b * f)?;
    Ok(Some(Tensor::from_vec(out, (b, f, feats), x.device())?))
}
