//! The collective a trainer sums gradients with, the group of one, and the reductions built on
//! it: the mean of host values, of an iteration's figures, a barrier, a same-value check.

use anyhow::{ensure, Context, Result};
use candle_core::{DType, Device, Tensor};

/// A group of processes that can sum a tensor across ranks.
pub trait Collective: Send {
    /// This process's rank.
    fn rank(&self) -> usize;
    /// Processes in the group.
    fn world_size(&self) -> usize;
    /// The element-wise sum of `t` over all ranks (every rank passes the same shape), as an f32
    /// tensor of `t`'s shape on `t`'s device. Every rank gets the same values.
    fn all_reduce_sum(&mut self, t: &Tensor) -> Result<Tensor>;
    /// True for [`Single`], whose reductions are skipped (a one-rank NCCL group still runs them,
    /// which is how one GPU checks that path).
    fn is_single(&self) -> bool {
        false
    }
}

/// The group of one: the sum is the tensor itself.
#[derive(Debug, Default, Clone, Copy)]
pub struct Single;

impl Collective for Single {
    fn rank(&self) -> usize {
        0
    }
    fn world_size(&self) -> usize {
        1
    }
    fn all_reduce_sum(&mut self, t: &Tensor) -> Result<Tensor> {
        Ok(t.to_dtype(DType::F32)?)
    }
    fn is_single(&self) -> bool {
        true
    }
}

/// The mean over ranks of each value of `xs` (host numbers: losses, accuracies).
pub fn mean_values(c: &mut dyn Collective, xs: &mut [f64], device: &Device) -> Result<()> {
    if c.is_single() || xs.is_empty() {
        return Ok(());
    }
    let t = Tensor::from_vec(
        xs.iter().map(|&x| x as f32).collect::<Vec<f32>>(),
        xs.len(),
        device,
    )?;
    let sum = c.all_reduce_sum(&t)?.to_vec1::<f32>()?;
    let w = c.world_size() as f64;
    for (x, s) in xs.iter_mut().zip(sum) {
        *x = s as f64 / w;
    }
    Ok(())
}

/// Replaces the figures of one iteration by the job's: losses, accuracies and alignment terms
/// averaged over the ranks (every rank's share of the iteration is the same size), `stop`
/// targets summed and the stop recall recomputed from the summed hits. Every rank then holds
/// the same figures, so the non-finite guard stops all of them at the same iteration. The
/// gradient norms are already the job's (taken after the all-reduce).
pub fn mean_stats(
    c: &mut dyn Collective,
    stats: &mut crate::train::IterationStats,
    device: &Device,
) -> Result<()> {
    if c.is_single() {
        return Ok(());
    }
    let w = c.world_size() as f64;
    let mut xs = vec![
        stats.loss,
        stats.align.unwrap_or(0.0),
        stats.align_kl.unwrap_or(0.0),
    ];
    for m in stats.modes.values() {
        let hits = m.stop_recall.unwrap_or(0.0) * m.stop_targets as f64;
        xs.extend([
            m.loss,
            m.token_acc,
            m.action_acc,
            m.align.unwrap_or(0.0),
            m.align_kl.unwrap_or(0.0),
            m.stop_targets as f64,
            hits,
        ]);
    }
    mean_values(c, &mut xs, device)?;
    let mut it = xs.into_iter();
    let mut next = || it.next().unwrap_or(0.0);
    stats.loss = next();
    let (align, align_kl) = (next(), next());
    stats.align = stats.align.map(|_| align);
    stats.align_kl = stats.align_kl.map(|_| align_kl);
    for m in stats.modes.values_mut() {
        m.loss = next();
        m.token_acc = next();
        m.action_acc = next();
        let (al, kl) = (next(), next());
        m.align = m.align.map(|_| al);
        m.align_kl = m.align_kl.map(|_| kl);
        let targets = (next() * w).round();
        let hits = (next() * w).round();
        m.stop_targets = targets as usize;
        m.stop_recall = (targets > 0.0).then(|| hits / targets);
    }
    Ok(())
}

/// Returns once every rank of the group has called it (a one-value all-reduce; a no-op alone).
pub fn barrier(c: &mut dyn Collective, device: &Device) -> Result<()> {
    if c.is_single() {
        return Ok(());
    }
    c.all_reduce_sum(&Tensor::zeros(1, DType::F32, device)?)
        .with_context(|| format!("rank {}: waiting for the other ranks", c.rank()))?;
    Ok(())
}

/// Fails unless every rank passes the same `values` (the step and cursor a run starts from, so
/// that no rank resumed from another checkpoint than rank 0).
pub fn ensure_same(
    c: &mut dyn Collective,
    values: &[usize],
    what: &str,
    device: &Device,
) -> Result<()> {
    if c.is_single() {
        return Ok(());
    }
    // Each value against its square: equal on every rank iff sum(x)^2 == W * sum(x^2).
    let mut xs: Vec<f64> = values.iter().map(|&v| v as f64).collect();
    xs.extend(values.iter().map(|&v| (v as f64) * (v as f64)));
    let own = xs.clone();
    mean_values(c, &mut xs, device)?;
    let n = values.len();
    for i in 0..n {
        let (mean, mean_sq) = (xs[i], xs[n + i]);
        let spread = (mean_sq - mean * mean).max(0.0);
        ensure!(
            spread <= 1e-6 * mean_sq.max(1.0) && (own[i] - mean).abs() <= 1e-3 * mean.max(1.0),
            "rank {}: {what} differs between ranks (this rank has {}, the mean is {mean})",
            c.rank(),
            values[i]
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::dist::DistEnv;

    #[test]
    fn world_size_one_is_the_identity() -> Result<()> {
        let mut c = DistEnv::single().connect(&Device::Cpu)?;
        let t = Tensor::new(&[1.5f32, -2.0], &Device::Cpu)?;
        assert_eq!(c.all_reduce_sum(&t)?.to_vec1::<f32>()?, vec![1.5f32, -2.0]);
        let mut xs = [3.0];
        mean_values(c.as_mut(), &mut xs, &Device::Cpu)?;
        assert_eq!(xs, [3.0]);
        Ok(())
    }
}
