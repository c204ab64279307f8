//! The numeric ranges of a training config (`[model]` and `[train]`): finite, positive where a
//! zero would divide or stall, and bounded where a value sizes an allocation. Errors name the
//! field and the value.

use anyhow::{bail, Result};

use super::config::TrainConfig;

/// Largest `train.batch_size * train.grad_accum` (samples per iteration).
pub const MAX_SAMPLES_PER_ITERATION: usize = 1 << 16;

/// Largest `train.steps`.
pub const MAX_STEPS: usize = 100_000_000;

/// Checks every number of `cfg` (called by [`TrainConfig::validate`]).
pub fn check(cfg: &TrainConfig) -> Result<()> {
    cfg.model.validate()?;
    let t = &cfg.train;
    if !(t.lr.is_finite() && t.lr > 0.0 && t.lr <= 10.0) {
        bail!("train.lr = {} must be a finite number in (0, 10]", t.lr);
    }
    finite_in("train.weight_decay", t.weight_decay, 0.0, 1e3)?;
    finite_in("train.max_grad_norm", t.max_grad_norm, 0.0, f64::MAX)?;
    if t.steps > MAX_STEPS {
        bail!(
            "train.steps = {} is out of range (1..={MAX_STEPS})",
            t.steps
        );
    }
    let per_iter = t.batch_size.saturating_mul(t.grad_accum);
    if per_iter > MAX_SAMPLES_PER_ITERATION {
        bail!(
            "train.batch_size * train.grad_accum = {} * {} is more than {MAX_SAMPLES_PER_ITERATION} samples per iteration",
            t.batch_size,
            t.grad_accum
        );
    }
    Ok(())
}

/// `value` must be finite and in `lo..=hi`.
pub fn finite_in(field: &str, value: f64, lo: f64, hi: f64) -> Result<()> {
    if !(value.is_finite() && (lo..=hi).contains(&value)) {
        bail!("{field} = {value} must be a finite number in [{lo}, {hi}]");
    }
    Ok(())
}
