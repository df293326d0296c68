//! GELU (tanh approximation, as `Tensor::gelu`) as a custom op with a vectorisable rational tanh:
//! candle's CPU GELU calls libm's `tanhf` per element, which was a fifth of a denoiser step at
//! F = 196 in `perf`. Same function to ~1e-7 absolute; with its gradient for training.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor, bail};

const SQRT_2_OVER_PI: f32 = 0.797_884_6;
const COEF: f32 = 0.044_715;

/// tanh as Eigen's rational approximation (a 13/6 polynomial ratio, exact to a few ulp in f32,
/// clamped where tanh is 1 in f32); branch-free so that loops over slices vectorise.
#[inline(always)]
fn tanh(x: f32) -> f32 {
    let x = x.clamp(-7.905_311, 7.905_311);
    let x2 = x * x;
    let p = x2 * -2.760_768_5e-16 + 2.000_188e-13;
    let p = x2 * p + -8.604_672e-11;
    let p = x2 * p + 5.122_297e-8;
    let p = x2 * p + 1.485_722_4e-5;
    let p = x2 * p + 6.372_619_3e-4;
    let p = x2 * p + 4.893_524_6e-3;
    let p = x * p;
    let q = x2 * 1.198_258_4e-6 + 1.185_347e-4;
    let q = x2 * q + 2.268_434_6e-3;
    let q = x2 * q + 4.893_525e-3;
    p / q
}

/// GELU (tanh approximation) of one value.
#[inline(always)]
pub(crate) fn gelu(x: f32) -> f32 {
    0.5 * x * (1.0 + tanh(SQRT_2_OVER_PI * (x + COEF * x * x * x)))
}

#[inline(always)]
fn gelu_grad(x: f32) -> f32 {
    let t = tanh(SQRT_2_OVER_PI * (x + COEF * x * x * x));
    0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * SQRT_2_OVER_PI * (1.0 + 3.0 * COEF * x * x)
}

/// Applies `f` to a contiguous f32 tensor's values (generic, so `f` inlines and the loop vectorises).
fn map(
    storage: &CpuStorage,
    layout: &Layout,
    f: impl Fn(f32) -> f32,
    name: &str,
) -> Result<(CpuStorage, Shape)> {
    let CpuStorage::F32(v) = storage else {
        bail!("{name}: only f32 is supported")
    };
    let Some((start, end)) = layout.contiguous_offsets() else {
        bail!("{name}: the input must be contiguous")
    };
    let out: Vec<f32> = v[start..end].iter().map(|&x| f(x)).collect();
    Ok((CpuStorage::F32(out), layout.shape().clone()))
}

struct Gelu;
struct GeluGrad;

impl CustomOp1 for GeluGrad {
    fn name(&self) -> &'static str {
        "fast-gelu-grad"
    }
    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        map(storage, layout, gelu_grad, self.name())
    }
}

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "fast-gelu"
    }
    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        map(storage, layout, gelu, self.name())
    }
    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(
            (grad_res * arg.contiguous()?.apply_op1_no_bwd(&GeluGrad)?)?,
        ))
    }
}

/// Which GELU a network applies.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GeluKind {
    /// The tanh approximation, vectorised ([`gelu_tanh`]).
    #[default]
    Tanh,
    /// The exact form `x Phi(x)` (PyTorch's `F.gelu` default, which the cited code uses).
    Erf,
}

impl GeluKind {
    /// Applies this GELU to `x`.
    pub fn apply(self, x: &Tensor) -> Result<Tensor> {
        match self {
            GeluKind::Tanh => gelu_tanh(x),
            GeluKind::Erf => x.gelu_erf(),
        }
    }
}

/// GELU with the tanh approximation; f32 CPU tensors take the fast path, others `Tensor::gelu`.
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    if x.dtype() != DType::F32 || !x.device().is_cpu() {
        return x.gelu();
    }
    x.contiguous()?.apply_op1(Gelu)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn matches_candles_gelu_and_its_gradient() {
        let x =
            Var::from_tensor(&(Tensor::randn(0f32, 3.0, (64, 50), &Device::Cpu).unwrap())).unwrap();
        let edges =
            Tensor::new(&[-20f32, -8.0, -1e-3, 0.0, 1e-3, 8.0, 20.0], &Device::Cpu).unwrap();
        let worst = |a: &Tensor, b: &Tensor| {
            (a - b)
                .unwrap()
                .abs()
                .unwrap()
                .flatten_all()
                .unwrap()
                .max(0)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        assert!(worst(&gelu_tanh(&edges).unwrap(), &edges.gelu().unwrap()) < 1e-6);
        let (ours, theirs) = (
            gelu_tanh(x.as_tensor()).unwrap(),
            x.as_tensor().gelu().unwrap(),
        );
        assert!(
            worst(&ours, &theirs) < 1e-5,
            "forward differs by {}",
            worst(&ours, &theirs)
        );
        let g1 = ours.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = theirs.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let (a, b) = (
            g1.get(x.as_tensor()).unwrap(),
            g2.get(x.as_tensor()).unwrap(),
        );
        assert!(worst(a, b) < 1e-4, "gradient differs by {}", worst(a, b));
    }
}
