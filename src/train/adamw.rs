//! AdamW (Loshchilov & Hutter 2019) whose moments can be saved, so a resumed run continues exactly.

use anyhow::{Result, anyhow};
use candle_core::{Tensor, Var, backprop::GradStore};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// The `format` of an optimiser state file.
pub const OPTIMIZER_FORMAT: &str = "sight-optimizer";

/// AdamW over named variables.
pub struct AdamW {
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    /// Steps taken.
    pub step: usize,
    /// Learning rate used by the next step.
    pub lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    weight_decay: f64,
}

impl AdamW {
    /// An optimiser over `vars` (sorted by name for a stable state layout).
    pub fn new(mut vars: Vec<(String, Var)>, lr: f64, weight_decay: f64) -> Result<AdamW> {
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let m = vars
            .iter()
            .map(|(_, v)| v.as_tensor().zeros_like())
            .collect::<candle_core::Result<_>>()?;
        let v = vars
            .iter()
            .map(|(_, v)| v.as_tensor().zeros_like())
            .collect::<candle_core::Result<_>>()?;
        Ok(AdamW {
            vars,
            m,
            v,
            step: 0,
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay,
        })
    }

    /// The global L2 norm of the gradients.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        let mut s = 0.0;
        for (_, var) in &self.vars {
            if let Some(g) = grads.get(var.as_tensor()) {
                s += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
            }
        }
        Ok(s.sqrt())
    }

    /// One update from `grads`, scaled down so their global norm is at most `clip` (None: no
    /// clipping); variables without a gradient are left alone. Returns the gradient norm.
    pub fn step_clipped(&mut self, grads: &GradStore, clip: Option<f64>) -> Result<f64> {
        let norm = self.grad_norm(grads)?;
        let scale = match clip {
            Some(c) if norm > c => c / norm,
            _ => 1.0,
        };
        self.update(grads, scale)?;
        Ok(norm)
    }

    /// One update from `grads`; variables without a gradient are left alone.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.update(grads, 1.0)
    }

    fn update(&mut self, grads: &GradStore, scale: f64) -> Result<()> {
        self.step += 1;
        let t = self.step as i32;
        let (bc1, bc2) = (1.0 - self.beta1.powi(t), 1.0 - self.beta2.powi(t));
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            // Detach everything kept across steps: a tensor remembers the ops that made it, so
            // moments built from gradients would otherwise hold every step's graph (the first
            // default training run grew to 23 GB and was killed at epoch 29).
            let g = &(g.detach() * scale)?;
            let m = ((&self.m[i] * self.beta1)? + (g * (1.0 - self.beta1))?)?.detach();
            let v = ((&self.v[i] * self.beta2)? + (g.sqr()? * (1.0 - self.beta2))?)?.detach();
            let update = ((&m / bc1)? / ((&v / bc2)?.sqrt()? + self.eps)?)?;
            let decayed = (var.as_tensor() * (1.0 - self.lr * self.weight_decay))?;
            var.set(&(decayed - (update * self.lr)?)?.detach())?;
            self.m[i] = m;
            self.v[i] = v;
        }
        Ok(())
    }

    /// Writes the moments and step count atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        self.save_with(path, BTreeMap::new())
    }

    /// [`AdamW::save`] with extra string metadata stored beside the step (what else belongs to
    /// the checkpoint, e.g. the epoch's log row).
    pub fn save_with(&self, path: &Path, extra: BTreeMap<String, String>) -> Result<()> {
        let mut t = HashMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            t.insert(format!("m.{name}"), self.m[i].clone());
            t.insert(format!("v.{name}"), self.v[i].clone());
        }
        let mut meta = extra;
        meta.insert("format".to_string(), OPTIMIZER_FORMAT.to_string());
        meta.insert("step".to_string(), self.step.to_string());
        crate::util::save_tensors(path, &t, meta)
    }

    /// Restores moments and step count written by [`AdamW::save`] for the same variables.
    pub fn load(&mut self, path: &Path) -> Result<()> {
        self.load_with(path).map(|_| ())
    }

    /// [`AdamW::load`], returning the file's metadata (with the extra keys of
    /// [`AdamW::save_with`]).
    pub fn load_with(&mut self, path: &Path) -> Result<BTreeMap<String, String>> {
        let (t, meta) = crate::util::load_tensors(path, OPTIMIZER_FORMAT)?;
        let step: usize = meta
            .get("step")
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| anyhow!("{}: no step count", path.display()))?;
        for (i, (name, var)) in self.vars.iter().enumerate() {
            for (slot, store) in [("m", &mut self.m), ("v", &mut self.v)] {
                let x = t
                    .get(&format!("{slot}.{name}"))
                    .ok_or_else(|| anyhow!("{}: missing moment '{slot}.{name}'", path.display()))?;
                if x.dims() != var.dims() {
                    return Err(anyhow!(
                        "{}: moment '{slot}.{name}' has shape {:?}, expected {:?}",
                        path.display(),
                        x.dims(),
                        var.dims()
                    ));
                }
                store[i] = x.clone();
            }
        }
        self.step = step;
        Ok(meta)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn minimises_a_quadratic_and_resumes_exactly() {
        let path =
            std::env::temp_dir().join(format!("sight-adamw-{}.safetensors", std::process::id()));
        let steps = |x: &Var, opt: &mut AdamW, n: usize| {
            for _ in 0..n {
                let loss = x.as_tensor().sqr().unwrap().sum_all().unwrap();
                opt.step(&loss.backward().unwrap()).unwrap();
            }
        };
        let value = |x: &Var| x.as_tensor().to_vec1::<f32>().unwrap();
        let x = Var::new(&[3f32, -2.0], &Device::Cpu).unwrap();
        let mut opt = AdamW::new(vec![("x".into(), x.clone())], 0.1, 0.0).unwrap();
        steps(&x, &mut opt, 200);
        assert!(
            value(&x).iter().all(|v| v.abs() < 0.05),
            "converges: {:?}",
            value(&x)
        );
        // 50 steps straight vs 20 steps, save, restore into a fresh variable and optimiser, 30 more.
        let a = Var::new(&[3f32, -2.0], &Device::Cpu).unwrap();
        let mut oa = AdamW::new(vec![("x".into(), a.clone())], 0.1, 0.0).unwrap();
        steps(&a, &mut oa, 50);
        let b = Var::new(&[3f32, -2.0], &Device::Cpu).unwrap();
        let mut ob = AdamW::new(vec![("x".into(), b.clone())], 0.1, 0.0).unwrap();
        steps(&b, &mut ob, 20);
        ob.save(&path).unwrap();
        let c = Var::new(value(&b).as_slice(), &Device::Cpu).unwrap();
        let mut oc = AdamW::new(vec![("x".into(), c.clone())], 0.1, 0.0).unwrap();
        oc.load(&path).unwrap();
        assert_eq!(oc.step, 20);
        steps(&c, &mut oc, 30);
        assert_eq!(
            value(&a),
            value(&c),
            "a save and restore mid-run changes nothing"
        );
        std::fs::remove_file(&path).unwrap();
    }
}
