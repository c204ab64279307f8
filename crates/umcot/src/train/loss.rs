//! The losses of cross-mode aligned training, as pure functions of logits.
//!
//! Conventions: `logits` is `[B, T, V]` where position `t` predicts `targets[b, t]` (the caller
//! has already shifted by one); masks are `[B, T]` f32 with 1 where a position counts. Every op
//! has a backward (the log-softmax is a fused node with one on CPU f32), so gradients reach the
//! trainable parameters.

use anyhow::{ensure, Result};
use candle_core::{DType, Tensor, D};

/// A branch's logits: materialised `[B, T, V]`, or as the hidden rows `[T, H]` of one packed
/// sequence (batch 1) and the head's weight `[V, H]`, so that the cross-entropy can run without
/// them (the trainer's form: with the FantasyVLN rows the tiny preset's head is 73 times as wide
/// as its hidden states).
#[derive(Debug, Clone)]
pub enum Logits {
    /// `[B, T, V]`.
    Full(Tensor),
    /// `logits[0, t] = hidden[t] · weight[v]`.
    Head {
        /// `[T, H]`.
        hidden: Tensor,
        /// `[V, H]`.
        weight: Tensor,
    },
}

/// Heads up to this many elements (`V x H`) take the fused cross-entropy through the head
/// ([`qwen25vl::fused::linear_cross_entropy`]'s backward keeps a few partial weight gradients of
/// that size per thread); larger ones materialise the logits.
const FUSED_HEAD_MAX: usize = 1 << 24;

impl Logits {
    /// The logits `[B, T, V]`, materialised if need be.
    pub fn full(&self) -> Result<Tensor> {
        Ok(match self {
            Self::Full(t) => t.clone(),
            Self::Head { hidden, weight } => hidden.matmul(&weight.t()?)?.unsqueeze(0)?,
        })
    }

    /// The logits of `lm_head` on `hidden` `[T, H]` as one sequence: [`Logits::Head`] for a
    /// plain head (no bias, no unmerged adapter), materialised otherwise.
    pub fn of_head(lm_head: &qwen25vl::lora::LoraLinear, hidden: Tensor) -> Result<Self> {
        let plain = lm_head.bias.is_none() && lm_head.adapter.as_ref().is_none_or(|a| a.merged);
        Ok(if plain {
            Self::Head {
                hidden,
                weight: lm_head.weight.clone(),
            }
        } else {
            Self::Full(qwen25vl::ops::linear(lm_head, &hidden)?.unsqueeze(0)?)
        })
    }

    /// The same without a graph.
    pub fn detach(&self) -> Self {
        match self {
            Self::Full(t) => Self::Full(t.detach()),
            Self::Head { hidden, weight } => Self::Head {
                hidden: hidden.detach(),
                weight: weight.detach(),
            },
        }
    }
}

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
pub fn masked_ce(logits: &Logits, targets: &Tensor, mask: &Tensor) -> Result<MaskedCe> {
    if let Logits::Head { hidden, weight } = logits {
        if qwen25vl::fused::enabled(hidden) && weight.elem_count() <= FUSED_HEAD_MAX {
            let t = hidden.dim(0)?;
            ensure!(
                targets.dims() == [1, t] && mask.dims() == [1, t],
                "targets {:?} and mask {:?} for {t} hidden rows",
                targets.dims(),
                mask.dims()
            );
            let tgt = targets.flatten_all()?.to_dtype(DType::U32)?;
            let m = mask.flatten_all()?.to_dtype(DType::F32)?;
            return fused_ce_from(&m, &tgt, |targets, weights| {
                Ok(qwen25vl::fused::linear_cross_entropy(
                    hidden, weight, targets, weights,
                )?)
            });
        }
    }
    let logits = logits.full()?;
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
    fused_ce_from(m, tgt, |targets, weights| {
        Ok(qwen25vl::fused::cross_entropy(flat, targets, weights)?)
    })
}

/// [`MaskedCe`] from a fused node `ce(targets, weights)` that returns the per-row `(loss,
/// arg-max, lse)` columns.
fn fused_ce_from(
    m: &Tensor,
    tgt: &Tensor,
    ce: impl FnOnce(Vec<u32>, Vec<f32>) -> Result<Tensor>,
) -> Result<MaskedCe> {
    let targets = tgt.to_vec1::<u32>()?;
    let weights = m.to_vec1::<f32>()?;
    let weight = m.sum_all()?.to_scalar::<f32>()?;
    let rows = ce(targets.clone(), weights.clone())?;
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
    logits: &Logits,
    positions: &[(usize, usize)],
    action_ids: &Tensor,
) -> Result<Tensor> {
    ensure!(!positions.is_empty(), "no action positions");
    let logits = match logits {
        Logits::Full(t) => t,
        Logits::Head { hidden, weight } => {
            // Only the action columns at the action rows: a product of `A x 4`.
            ensure!(
                positions.iter().all(|&(b, _)| b == 0),
                "a head's logits hold one sequence"
            );
            let rows: Vec<u32> = positions.iter().map(|&(_, p)| p as u32).collect();
            let idx = Tensor::new(rows.as_slice(), hidden.device())?;
            let x = hidden.index_select(&idx, 0)?;
            let w = weight.index_select(action_ids, 0)?;
            return log_softmax(&x.matmul(&w.t()?)?.to_dtype(DType::F32)?);
        }
    };
    let (_, t, v) = logits.dims3()?;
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
        let ce = masked_ce(&Logits::Full(logits), &targets, &mask)?;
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
        let ce = masked_ce(&Logits::Full(logits), &targets, &mask)?;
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
        let vals: Vec<f32> = (0..n * v)
            .map(|i| ((i * 7919) % 101) as f32 / 17.0 - 3.0)
            .collect();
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

    /// The head form (the fused cross-entropy through the head's weight, the action columns
    /// from their rows alone) against the materialised logits: loss, counts, action
    /// log-probabilities and both gradients.
    #[test]
    fn head_logits_match_the_materialised_ones() -> Result<()> {
        let dev = Device::Cpu;
        let (t, h, v) = (40, 6, 23);
        let val = |n: usize, k: usize| -> Vec<f32> {
            (0..n).map(|i| ((i * k) % 97) as f32 / 31.0 - 1.5).collect()
        };
        let hidden = Var::from_vec(val(t * h, 7919), (t, h), &dev)?;
        let weight = Var::from_vec(val(v * h, 104_729), (v, h), &dev)?;
        let tg: Vec<u32> = (0..t as u32).map(|i| (i * 5) % v as u32).collect();
        let mk: Vec<f32> = (0..t).map(|i| [1.0, 0.0, 2.0, 1.0][i % 4]).collect();
        let targets = Tensor::from_vec(tg, (1, t), &dev)?;
        let mask = Tensor::from_vec(mk, (1, t), &dev)?;
        let head = Logits::Head {
            hidden: hidden.as_tensor().clone(),
            weight: weight.as_tensor().clone(),
        };
        let full = Logits::Full(head.full()?);
        let actions = Tensor::new(&[3u32, 0, 9, 22], &dev)?;
        let positions: Vec<(usize, usize)> = vec![(0, 1), (0, 17), (0, 39)];
        let mut out = Vec::new();
        for l in [&head, &full] {
            let ce = masked_ce(l, &targets, &mask)?;
            let lp = action_log_probs(l, &positions, &actions)?;
            let total = (&ce.loss + lp.sum_all()?)?;
            let g = total.backward()?;
            out.push((
                ce.loss.to_scalar::<f32>()?,
                (ce.count, ce.correct),
                lp,
                g.get(hidden.as_tensor()).unwrap().clone(),
                g.get(weight.as_tensor()).unwrap().clone(),
            ));
        }
        let diff = |a: &Tensor, b: &Tensor| -> Result<f32> {
            Ok((a - b)?.abs()?.max_all()?.to_scalar::<f32>()?)
        };
        let (a, b) = (&out[0], &out[1]);
        assert!((a.0 - b.0).abs() < 1e-5, "loss {} vs {}", a.0, b.0);
        assert_eq!(a.1, b.1);
        assert!(diff(&a.2, &b.2)? < 1e-5, "action log-probabilities");
        assert!(diff(&a.3, &b.3)? < 1e-5, "hidden gradient");
        assert!(diff(&a.4, &b.4)? < 1e-5, "weight gradient");
        Ok(())
    }

    #[test]
    fn soft_ce_gradient_pulls_towards_targets() -> Result<()> {
        let dev = Device::Cpu;
        let logits = Var::from_slice(&[0f32, 0.0, 0.0, 0.0, 9.0, 9.0], (1, 1, 6), &dev)?;
        let ids = Tensor::new(&[0u32, 1, 2, 3], &dev)?;
        let logq = action_log_probs(&Logits::Full(logits.as_tensor().clone()), &[(0, 0)], &ids)?;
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
