//! The losses of cross-mode aligned training, as pure functions of logits.
//!
//! Conventions: `logits` is `[B, T, V]` where position `t` predicts `targets[b, t]` (the caller
//! has already shifted by one); masks are `[B, T]` f32 with 1 where a position counts. Every op
//! has a backward (the log-softmax is a fused node with one on CPU f32), so gradients reach the
//! trainable parameters.

use anyhow::{ensure, Result};
use candle_core::{DType, Tensor, D};

/// A scalar loss with its token accuracy.
#[derive(Debug, Clone)]
pub struct MaskedCe {
    /// Mean cross-entropy over the masked positions (a differentiable scalar).
    pub loss: Tensor,
    /// Masked positions whose argmax equals the target.
    pub correct: usize,
    /// Masked positions.
    pub count: usize,
}

impl MaskedCe {
    /// Fraction of masked positions predicted right (0 when there are none).
    pub fn accuracy(&self) -> f64 {
        if self.count == 0 {
            0.0
        } else {
            self.correct as f64 / self.count as f64
        }
    }
}

/// Differentiable log-softmax over the last dimension (max-shifted for stability): one fused
/// node on CPU f32 ([`qwen25vl::fused::log_softmax`]; the vocabulary-wide composition was the
/// largest allocation of a CoT step), candle ops elsewhere.
pub fn log_softmax(xs: &Tensor) -> Result<Tensor> {
    if qwen25vl::fused::enabled(xs) {
        return Ok(qwen25vl::fused::log_softmax(xs)?);
    }
    let max = xs.max_keepdim(D::Minus1)?.detach();
    let shifted = xs.broadcast_sub(&max)?;
    let lse = shifted.exp()?.sum_keepdim(D::Minus1)?.log()?;
    Ok(shifted.broadcast_sub(&lse)?)
}

/// Mean cross-entropy of `logits` against `targets` over `mask`; zero (with a graph) if the mask
/// is empty, so a mode without reasoning tokens contributes nothing. Mask entries above 1 weigh
/// their tokens (a weighted mean: the sum of weighted losses over the sum of weights); the
/// token count and the accuracy count every position with a non-zero entry once.
pub fn masked_ce(logits: &Tensor, targets: &Tensor, mask: &Tensor) -> Result<MaskedCe> {
    let (b, t, v) = logits.dims3()?;
    ensure!(
        targets.dims() == [b, t],
        "targets shape {:?} != [{b}, {t}]",
        targets.dims()
    );
    ensure!(
        mask.dims() == [b, t],
        "mask shape {:?} != [{b}, {t}]",
        mask.dims()
    );
    // The softmax and the sums run in f32 whatever the model's dtype (bf16 training).
    let flat = logits.reshape((b * t, v))?.to_dtype(DType::F32)?;
    let tgt = targets.reshape(b * t)?.to_dtype(DType::U32)?;
    let m = mask.reshape(b * t)?.to_dtype(flat.dtype())?;
    if qwen25vl::fused::enabled(&flat) {
        fused_masked_ce(&flat, &tgt, &m)
    } else {
        composed_masked_ce(&flat, &tgt, &m)
    }
}

/// [`masked_ce`] in candle ops on the flattened `(B*T, V)` logits (any device).
fn composed_masked_ce(flat: &Tensor, tgt: &Tensor, m: &Tensor) -> Result<MaskedCe> {
    let logp = log_softmax(flat)?;
    let picked = logp.gather(&tgt.unsqueeze(1)?, 1)?.squeeze(1)?;
    let weight = m.sum_all()?.to_dtype(DType::F32)?.to_scalar::<f32>()?;
    let on = m.gt(0.0)?.to_dtype(m.dtype())?;
    let count = on
        .sum_all()?
        .to_dtype(DType::F32)?
        .to_scalar::<f32>()?
        .round() as usize;
    let loss = (picked * m)?.sum_all()?.neg()?;
    let loss = if count > 0 {
        (loss / weight as f64)?
    } else {
        (loss * 0.0)?
    };
    let pred = flat.argmax(D::Minus1)?;
    let hits = pred.eq(tgt)?.to_dtype(m.dtype())?;
    let correct = (hits * &on)?
        .sum_all()?
        .to_dtype(DType::F32)?
        .to_scalar::<f32>()?;
    Ok(MaskedCe {
        loss,
        correct: correct.round() as usize,
        count,
    })
}

/// [`masked_ce`] on CPU f32 through the fused cross-entropy node (no log-probability matrix,
/// the arg-max from the same pass): the same loss, counts and accuracy.
fn fused_masked_ce(flat: &Tensor, tgt: &Tensor, m: &Tensor) -> Result<MaskedCe> {
    let targets = tgt.to_vec1::<u32>()?;
    let weights = m.to_vec1::<f32>()?;
    let weight = m.sum_all()?.to_scalar::<f32>()?;
    let rows = qwen25vl::fused::cross_entropy(flat, targets.clone(), weights.clone())?;
    let arg = rows.narrow(1, 1, 1)?.squeeze(1)?.to_vec1::<f32>()?;
    let (mut count, mut correct) = (0, 0);
    for ((&w, &t), &a) in weights.iter().zip(&targets).zip(&arg) {
        if w > 0.0 {
            count += 1;
            correct += usize::from(a as u32 == t);
        }
    }
    let loss = rows.narrow(1, 0, 1)?.sum_all()?;
    let loss = if count > 0 {
        (loss / weight as f64)?
    } else {
        (loss * 0.0)?
    };
    Ok(MaskedCe {
        loss,
        correct,
        count,
    })
}

/// Log-probabilities over the action tokens only, at the given `(batch, position)` pairs:
/// `[A, n_actions]`, renormalised over the action set (the policy decodes constrained to it).
pub fn action_log_probs(
    logits: &Tensor,
    positions: &[(usize, usize)],
    action_ids: &Tensor,
) -> Result<Tensor> {
    let (_, t, v) = logits.dims3()?;
    ensure!(!positions.is_empty(), "no action positions");
    let flat_idx: Vec<u32> = positions.iter().map(|&(b, p)| (b * t + p) as u32).collect();
    let idx = Tensor::new(flat_idx.as_slice(), logits.device())?;
    let rows = logits.reshape(((), v))?.index_select(&idx, 0)?;
    let rows = rows.index_select(action_ids, 1)?.to_dtype(DType::F32)?;
    log_softmax(&rows)
}

/// Soft cross-entropy `-(1/A) sum_a sum_k p[a,k] log q[a,k]` of predicted log-probabilities
/// against target probabilities (detached), both `[A, K]`.
pub fn soft_ce(log_q: &Tensor, p: &Tensor) -> Result<Tensor> {
    ensure!(
        log_q.dims() == p.dims(),
        "soft target shape {:?} != {:?}",
        p.dims(),
        log_q.dims()
    );
    let a = log_q.dim(0)? as f64;
    Ok(((log_q * p.detach())?.sum_all()?.neg()? / a)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn masked_ce_equals_hand_value_and_ignores_unmasked() -> Result<()> {
        let dev = Device::Cpu;
        // One sequence, two positions, vocab 3.
        let logits = Tensor::new(&[[[0.0f32, 1.0, 2.0], [5.0, 0.0, 0.0]]], &dev)?;
        let targets = Tensor::new(&[[2u32, 1]], &dev)?;
        let mask = Tensor::new(&[[1f32, 0.0]], &dev)?;
        let ce = masked_ce(&logits, &targets, &mask)?;
        let lse = (1f64 + 1f64.exp() + 2f64.exp()).ln();
        let got = ce.loss.to_scalar::<f32>()? as f64;
        assert!((got - (lse - 2.0)).abs() < 1e-5, "{got}");
        assert_eq!((ce.correct, ce.count), (1, 1));
        Ok(())
    }

    /// Weighted entries (the stop weight): the loss is the weighted mean, the counts unweighted.
    #[test]
    fn masked_ce_weights_are_a_weighted_mean() -> Result<()> {
        let dev = Device::Cpu;
        let logits = Tensor::new(
            &[[[0.0f32, 1.0, 2.0], [5.0, 0.0, 0.0], [0.0, 0.0, 0.0]]],
            &dev,
        )?;
        let targets = Tensor::new(&[[2u32, 1, 0]], &dev)?;
        let mask = Tensor::new(&[[1f32, 3.0, 0.0]], &dev)?;
        let ce = masked_ce(&logits, &targets, &mask)?;
        let l0 = (1f64 + 1f64.exp() + 2f64.exp()).ln() - 2.0;
        let l1 = (5f64.exp() + 2.0).ln();
        let want = (l0 + 3.0 * l1) / 4.0;
        let got = ce.loss.to_scalar::<f32>()? as f64;
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
        assert_eq!((ce.correct, ce.count), (1, 2));
        Ok(())
    }

    /// The fused node and the candle composition: the same loss, gradient, count and accuracy
    /// (weighted rows, unmasked rows, a row whose arg-max is its target).
    #[test]
    fn fused_masked_ce_matches_the_composition() -> Result<()> {
        let dev = Device::Cpu;
        let (n, v) = (6, 50);
        let vals: Vec<f32> = (0..n * v).map(|i| ((i * 7919) % 101) as f32 / 17.0 - 3.0).collect();
        let logits = Var::from_vec(vals, (n, v), &dev)?;
        let arg0 = logits.as_tensor().argmax(D::Minus1)?.to_vec1::<u32>()?[0];
        let tgt = Tensor::new(&[arg0, 3, 49, 0, 7, 7], &dev)?;
        let m = Tensor::new(&[1f32, 0.0, 2.0, 1.0, 0.0, 4.0], &dev)?;
        let a = fused_masked_ce(logits.as_tensor(), &tgt, &m)?;
        let b = composed_masked_ce(logits.as_tensor(), &tgt, &m)?;
        assert_eq!((a.count, a.correct), (b.count, b.correct));
        assert_eq!(a.count, 4);
        assert!(a.correct >= 1);
        let (la, lb) = (a.loss.to_scalar::<f32>()?, b.loss.to_scalar::<f32>()?);
        assert!((la - lb).abs() < 1e-5, "loss {la} vs {lb}");
        let ga = a.loss.backward()?.get(logits.as_tensor()).unwrap().clone();
        let gb = b.loss.backward()?.get(logits.as_tensor()).unwrap().clone();
        let d = (ga - gb)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(d < 1e-6, "gradients differ by {d}");
        Ok(())
    }

    #[test]
    fn soft_ce_gradient_pulls_towards_targets() -> Result<()> {
        let dev = Device::Cpu;
        let logits = Var::from_slice(&[0f32, 0.0, 0.0, 0.0, 9.0, 9.0], (1, 1, 6), &dev)?;
        let ids = Tensor::new(&[0u32, 1, 2, 3], &dev)?;
        let logq = action_log_probs(logits.as_tensor(), &[(0, 0)], &ids)?;
        let p = Tensor::new(&[[0.7f32, 0.1, 0.1, 0.1]], &dev)?;
        let loss = soft_ce(&logq, &p)?;
        let g = loss
            .backward()?
            .get(logits.as_tensor())
            .unwrap()
            .flatten_all()?
            .to_vec1::<f32>()?;
        // Descending the gradient raises action 0, lowers the others; non-action logits untouched.
        assert!(
            g[0] < 0.0 && g[1] > 0.0 && g[2] > 0.0 && g[3] > 0.0,
            "{g:?}"
        );
        assert_eq!((g[4], g[5]), (0.0, 0.0));
        // The loss at the target itself is its entropy.
        let q = Tensor::new(&[[0.7f32, 0.1, 0.1, 0.1]], &dev)?.log()?;
        let h = soft_ce(&q, &p)?.to_scalar::<f32>()?;
        let entropy = -(0.7f32 * 0.7f32.ln() + 0.3 * 0.1f32.ln());
        assert!((h - entropy).abs() < 1e-5);
        Ok(())
    }
}
