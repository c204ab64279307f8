//! AdamW with decoupled weight decay, global-norm gradient clipping and the cosine schedule with
//! linear warmup used by FantasyVLN (ms-swift defaults: lr 1e-4, weight decay 0.1, 5% warmup).
//!
//! Written here rather than taken from `candle_nn::AdamW` because a resumable trainer must save
//! and restore the moment estimates exactly; the state is plain named tensors.
//!
//! The files: `schedule` (the cosine schedule), `fused` (the one-pass CPU update) and
//! `collective` (the gradient average over a data-parallel group); this one holds AdamW.

use std::collections::BTreeMap;

use anyhow::{bail, Context, Result};
use candle_core::{backprop::GradStore, DType, Tensor, Var};

mod collective;
mod fused;
mod schedule;

use fused::{fused_update, StepCoefs};
pub use schedule::CosineSchedule;

/// Gradients by parameter name; summed across micro-batches for accumulation.
pub type Grads = BTreeMap<String, Tensor>;

/// AdamW hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdamWConfig {
    /// Peak learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator epsilon.
    pub eps: f64,
    /// Decoupled weight decay (applied as `p -= lr * wd * p`).
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            lr: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.1,
        }
    }
}

/// One trainable parameter with its moment estimates.
struct Slot {
    var: Var,
    m: Tensor,
    v: Tensor,
}

/// AdamW over a fixed, named set of parameters.
pub struct AdamW {
    cfg: AdamWConfig,
    slots: BTreeMap<String, Slot>,
    /// Number of updates applied so far (the bias-correction step).
    t: usize,
    /// Data-parallel group whose ranks' gradients are averaged before each step (none: one
    /// process).
    collective: Option<Box<dyn super::dist::Collective>>,
}

impl AdamW {
    /// An optimizer over `params` (name -> variable), moments at zero.
    pub fn new(params: Vec<(String, Var)>, cfg: AdamWConfig) -> Result<Self> {
        let mut slots = BTreeMap::new();
        for (name, var) in params {
            let zeros = var.as_tensor().zeros_like()?.to_dtype(DType::F32)?;
            let slot = Slot {
                var,
                m: zeros.clone(),
                v: zeros,
            };
            if slots.insert(name.clone(), slot).is_some() {
                bail!("parameter {name:?} given twice to the optimizer");
            }
        }
        Ok(Self {
            cfg,
            slots,
            t: 0,
            collective: None,
        })
    }

    /// Updates applied so far.
    pub fn steps(&self) -> usize {
        self.t
    }

    /// The parameter names, sorted.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.slots.keys().map(String::as_str)
    }

    /// Adds the gradients in `store` of the optimised parameters into `acc` (by name).
    pub fn accumulate(&self, acc: &mut Grads, store: &GradStore) -> Result<()> {
        for (name, slot) in &self.slots {
            if let Some(g) = store.get(slot.var.as_tensor()) {
                let g = g.to_dtype(DType::F32)?;
                let sum = match acc.remove(name) {
                    Some(prev) => (prev + g)?,
                    None => g,
                };
                acc.insert(name.clone(), sum);
            }
        }
        Ok(())
    }

    /// The global L2 norm of `grads`.
    pub fn grad_norm(grads: &Grads) -> Result<f64> {
        let mut sq = 0f64;
        for g in grads.values() {
            sq += g
                .to_dtype(DType::F64)?
                .sqr()?
                .sum_all()?
                .to_scalar::<f64>()?;
        }
        Ok(sq.sqrt())
    }

    /// One update with learning rate `lr`; gradients are scaled by `grad_scale` first (for
    /// clipping and accumulation). Parameters without a gradient are only decayed.
    pub fn step(&mut self, grads: &Grads, lr: f64, grad_scale: f64) -> Result<()> {
        self.t += 1;
        let AdamWConfig {
            beta1,
            beta2,
            eps,
            weight_decay,
            ..
        } = self.cfg;
        let bc1 = 1.0 - beta1.powi(self.t as i32);
        let bc2 = 1.0 - beta2.powi(self.t as i32);
        let coefs = StepCoefs::new(&self.cfg, lr, grad_scale, bc1, bc2);
        for (name, slot) in self.slots.iter_mut() {
            if let Some(g) = grads.get(name) {
                if fused_update(slot, g, &coefs)
                    .with_context(|| format!("AdamW update of {name}"))?
                {
                    continue;
                }
            }
            let p = slot.var.as_tensor();
            let decayed = (p.to_dtype(DType::F32)? * (1.0 - lr * weight_decay))?;
            let Some(g) = grads.get(name) else {
                slot.var.set(&decayed.to_dtype(p.dtype())?)?;
                continue;
            };
            let g = (g.to_dtype(DType::F32)? * grad_scale)
                .with_context(|| format!("gradient of {name}"))?;
            slot.m = ((&slot.m * beta1)? + (&g * (1.0 - beta1))?)?;
            slot.v = ((&slot.v * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let m_hat = (&slot.m / bc1)?;
            let v_hat = (&slot.v / bc2)?;
            let update = (m_hat / (v_hat.sqrt()? + eps)?)?;
            let next = (decayed - (update * lr)?)?;
            slot.var.set(&next.to_dtype(p.dtype())?)?;
        }
        Ok(())
    }

    /// Averages `grads` summed over `accumulation` micro-batches (and, in a data-parallel group,
    /// over the ranks first: every rank then takes the same step), clips the global norm to
    /// `max_norm` (if positive) and steps; returns the pre-clip norm of the averaged gradient.
    /// A non-finite norm (a NaN or infinite gradient) skips the update entirely, so parameters
    /// and moments stay finite; the caller sees the norm and decides (see `train::guard`).
    pub fn clipped_step(
        &mut self,
        grads: &Grads,
        lr: f64,
        max_norm: f64,
        accumulation: usize,
    ) -> Result<f64> {
        let reduced = self.reduce_grads(grads)?;
        let grads = reduced.as_ref().unwrap_or(grads);
        let acc = 1.0 / accumulation.max(1) as f64;
        let norm = Self::grad_norm(grads)? * acc;
        if !norm.is_finite() {
            return Ok(norm);
        }
        let clip = if max_norm > 0.0 && norm > max_norm {
            max_norm / (norm + 1e-6)
        } else {
            1.0
        };
        self.step(grads, lr, acc * clip)?;
        Ok(norm)
    }

    /// The state as named tensors (`<name>.exp_avg`, `<name>.exp_avg_sq`) plus the step count.
    pub fn state(&self) -> (BTreeMap<String, Tensor>, usize) {
        let mut out = BTreeMap::new();
        for (name, slot) in &self.slots {
            out.insert(format!("{name}.exp_avg"), slot.m.clone());
            out.insert(format!("{name}.exp_avg_sq"), slot.v.clone());
        }
        (out, self.t)
    }

    /// Restores moments saved by [`AdamW::state`]; every parameter must be present with its shape.
    pub fn load_state(&mut self, tensors: &BTreeMap<String, Tensor>, t: usize) -> Result<()> {
        for (name, slot) in self.slots.iter_mut() {
            for (suffix, dst) in [("exp_avg", &mut slot.m), ("exp_avg_sq", &mut slot.v)] {
                let key = format!("{name}.{suffix}");
                let src = tensors
                    .get(&key)
                    .with_context(|| format!("optimizer state has no tensor {key:?}"))?;
                if src.dims() != dst.dims() {
                    bail!(
                        "optimizer state {key:?} has shape {:?}, expected {:?}",
                        src.dims(),
                        dst.dims()
                    );
                }
                *dst = src.to_dtype(DType::F32)?.to_device(dst.device())?;
            }
        }
        self.t = t;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn adamw_matches_a_hand_computed_first_step() -> Result<()> {
        // After one step Adam's update is lr * g/|g| (bias-corrected), plus decoupled decay.
        let dev = Device::Cpu;
        let w = Var::from_slice(&[1.0f32, -2.0], 2, &dev)?;
        let loss = (w.as_tensor() * 3.0)?.sum_all()?; // grad = 3 everywhere
        let store = loss.backward()?;
        let cfg = AdamWConfig {
            lr: 0.1,
            weight_decay: 0.5,
            ..Default::default()
        };
        let mut opt = AdamW::new(vec![("w".into(), w.clone())], cfg)?;
        let mut grads = Grads::new();
        opt.accumulate(&mut grads, &store)?;
        opt.step(&grads, cfg.lr, 1.0)?;
        let got = w.as_tensor().to_vec1::<f32>()?;
        let expect = [1.0 * (1.0 - 0.05) - 0.1, -2.0 * (1.0 - 0.05) - 0.1];
        for (g, e) in got.iter().zip(expect) {
            assert!((*g as f64 - e).abs() < 1e-6, "{got:?} vs {expect:?}");
        }
        Ok(())
    }

    #[test]
    fn state_round_trip_and_shape_errors() -> Result<()> {
        let dev = Device::Cpu;
        let w = Var::from_slice(&[1.0f32, 2.0, 3.0], 3, &dev)?;
        let store = (w.as_tensor().sqr()?.sum_all()?).backward()?;
        let mut opt = AdamW::new(vec![("w".into(), w.clone())], AdamWConfig::default())?;
        let mut grads = Grads::new();
        opt.accumulate(&mut grads, &store)?;
        opt.step(&grads, 1e-2, 1.0)?;
        let (state, t) = opt.state();
        let w2 = Var::from_slice(&[0.0f32, 0.0, 0.0], 3, &dev)?;
        let mut opt2 = AdamW::new(vec![("w".into(), w2)], AdamWConfig::default())?;
        opt2.load_state(&state, t)?;
        assert_eq!(opt2.steps(), 1);
        let mut bad = state.clone();
        bad.insert("w.exp_avg".into(), Tensor::zeros(2, DType::F32, &dev)?);
        let err = opt2.load_state(&bad, t).unwrap_err().to_string();
        assert!(err.contains("w.exp_avg"), "{err}");
        bad.remove("w.exp_avg");
        let err = opt2.load_state(&bad, t).unwrap_err().to_string();
        assert!(err.contains("no tensor \"w.exp_avg\""), "{err}");
        Ok(())
    }
}
