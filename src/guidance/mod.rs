//! Penetration guidance: the loss and its sampler hook ([`penetration`]), the signed-distance
//! grid fast path ([`sdf`]), autograd-free hand posing ([`fast`]) and the loss's analytic gradient
//! ([`analytic`]).

pub mod analytic;
mod cluster;
pub mod fast;
pub mod penetration;
pub mod sdf;

use crate::diffusion::sampler::Guidance;
use candle_core::{Result, Tensor};
use std::cell::RefCell;

/// A guidance hook wrapped to record the time of each call and the predictions it was given
/// (for benchmarks: the cost per step inside a real request, and inputs to replay).
pub struct Timed<'a> {
    inner: &'a dyn Guidance,
    /// Of each call: the step, milliseconds, and whether it returned a gradient.
    pub calls: RefCell<Vec<(usize, f64, bool)>>,
    /// The `x0_hat` of every call that returned a gradient.
    pub inputs: RefCell<Vec<Tensor>>,
}

impl<'a> Timed<'a> {
    /// Wraps `inner`.
    pub fn new(inner: &'a dyn Guidance) -> Self {
        Timed {
            inner,
            calls: RefCell::new(Vec::new()),
            inputs: RefCell::new(Vec::new()),
        }
    }
}

impl Guidance for Timed<'_> {
    fn gradient(
        &self,
        x0_hat: &Tensor,
        step: usize,
        total: usize,
        t: usize,
    ) -> Result<Option<Tensor>> {
        let start = std::time::Instant::now();
        let g = self.inner.gradient(x0_hat, step, total, t)?;
        self.calls
            .borrow_mut()
            .push((step, start.elapsed().as_secs_f64() * 1e3, g.is_some()));
        if g.is_some() {
            self.inputs.borrow_mut().push(x0_hat.clone());
        }
        Ok(g)
    }
}
