//! Non-finite numbers never reach a checkpoint: the step guard of a training loop (a step whose
//! loss or gradient norm is NaN or infinite is skipped by the optimizer; more than
//! `train.max_nonfinite_steps` of them in a row stop the run with an error naming the step) and
//! the finiteness check of parameters and loaded tensors.

use anyhow::{bail, Result};
use candle_core::{DType, Tensor, Var};

/// Counts consecutive non-finite iterations and stops the run past the allowance.
#[derive(Debug, Clone, Copy)]
pub struct NonFiniteGuard {
    allowed: usize,
    run: usize,
}

impl NonFiniteGuard {
    /// A guard that tolerates `allowed` consecutive non-finite iterations (0: none).
    pub fn new(allowed: usize) -> Self {
        Self { allowed, run: 0 }
    }

    /// Checks iteration `step` (1-based) with its loss and pre-clip gradient norms. A finite
    /// iteration resets the count; a non-finite one past the allowance is an error that names
    /// the step, the values and the setting.
    pub fn check(&mut self, step: usize, loss: f64, grad_norms: &[f64]) -> Result<()> {
        if loss.is_finite() && grad_norms.iter().all(|g| g.is_finite()) {
            self.run = 0;
            return Ok(());
        }
        self.run += 1;
        if self.run > self.allowed {
            bail!(
                "training diverged at step {step}: loss {loss}, gradient norms {grad_norms:?} \
                 ({} non-finite step(s) in a row, train.max_nonfinite_steps = {}); no checkpoint \
                 was written for it: lower train.lr or resume from the last checkpoint",
                self.run,
                self.allowed
            );
        }
        tracing::warn!(
            "step {step}: non-finite loss {loss} or gradient norm {grad_norms:?}: update skipped \
             ({} of {} allowed in a row)",
            self.run,
            self.allowed
        );
        Ok(())
    }
}

/// Whether every element of `t` is finite.
pub fn is_finite(t: &Tensor) -> Result<bool> {
    let v = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    Ok(v.iter().all(|x| x.is_finite()))
}

/// Errors naming the first parameter of `params` with a NaN or infinite entry; `what` says
/// where they come from (a checkpoint file, the model before a save).
pub fn ensure_finite_params(params: &[(String, Var)], what: &str) -> Result<()> {
    for (name, var) in params {
        if !is_finite(var.as_tensor())? {
            bail!("{what}: parameter {name} holds NaN or infinite values");
        }
    }
    Ok(())
}

/// Errors naming the first tensor of `tensors` with a NaN or infinite entry.
pub fn ensure_finite_tensors<'a>(
    tensors: impl IntoIterator<Item = (&'a String, &'a Tensor)>,
    what: &str,
) -> Result<()> {
    for (name, t) in tensors {
        if t.dtype().is_float() && !is_finite(t)? {
            bail!("{what}: tensor {name} holds NaN or infinite values");
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_guard_tolerates_the_allowance_then_names_the_step() {
        let mut g = NonFiniteGuard::new(1);
        g.check(1, 1.0, &[0.5]).unwrap();
        g.check(2, f64::NAN, &[0.5]).unwrap();
        g.check(3, 1.0, &[0.5]).unwrap();
        g.check(4, 1.0, &[f64::INFINITY]).unwrap();
        let e = g.check(5, f64::NAN, &[f64::NAN]).unwrap_err().to_string();
        assert!(
            e.contains("step 5") && e.contains("max_nonfinite_steps = 1"),
            "{e}"
        );
        let mut strict = NonFiniteGuard::new(0);
        assert!(strict.check(1, f64::NAN, &[]).is_err());
    }

    #[test]
    fn non_finite_tensors_are_named() -> Result<()> {
        let dev = candle_core::Device::Cpu;
        let ok = Var::from_slice(&[1f32, 2.0], 2, &dev)?;
        let bad = Var::from_slice(&[1f32, f32::NAN], 2, &dev)?;
        ensure_finite_params(&[("a".into(), ok.clone())], "x")?;
        let e = ensure_finite_params(&[("a".into(), ok), ("b".into(), bad)], "ckpt")
            .unwrap_err()
            .to_string();
        assert!(e.contains("ckpt") && e.contains("parameter b"), "{e}");
        Ok(())
    }
}
