//! Fused log-softmax and per-row weighted cross-entropy, of materialised logits or of the
//! logits `x wᵀ` of the head's weight without materialising them, and the composed reference.

use super::{out_tensor, ELEMS_PER_TASK};
use crate::kernels::{self, exp_in_place, f32_slice, matmul, mul_a_bt, with_f32s};
use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;

/// `y = x - log(sum(exp(x)))` over the last dimension (the cross-entropy's first step over the
/// vocabulary: one node instead of five vocabulary-sized ones).
#[derive(Debug, Clone, Copy)]
struct LogSoftmaxOp;

impl CustomOp1 for LogSoftmaxOp {
    fn name(&self) -> &'static str {
        "fused-log-softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, "log_softmax input")?;
        let n = l.dims().last().copied().unwrap_or(1).max(1);
        let mut y = x.to_vec();
        let rows = (ELEMS_PER_TASK / n).max(1);
        y.par_chunks_mut(n * rows).for_each(|chunk| {
            let mut e = vec![0f32; n];
            for row in chunk.chunks_mut(n) {
                let m = kernels::max(row);
                if m == f32::NEG_INFINITY {
                    // Every entry -inf: as the composition, NaN.
                    row.fill(f32::NAN);
                    continue;
                }
                e.copy_from_slice(row);
                let lse = m + kernels::exp_shifted_sum(&mut e, m).ln();
                row.iter_mut().for_each(|v| *v -= lse);
            }
        });
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let n = res.dims().last().copied().unwrap_or(1).max(1);
        // dx = g - softmax(x) * sum(g), softmax(x) = exp(y).
        let dx = with_f32s([res, g], "log_softmax backward", |[y, gs]| {
            let mut dx = y.to_vec();
            let rows = (ELEMS_PER_TASK / n).max(1);
            dx.par_chunks_mut(n * rows)
                .zip(gs.par_chunks(n * rows))
                .for_each(|(dc, gc)| {
                    exp_in_place(dc);
                    for (dr, gr) in dc.chunks_mut(n).zip(gc.chunks(n)) {
                        let sum = kernels::sum(gr);
                        for (d, &gg) in dr.iter_mut().zip(gr) {
                            *d = gg - *d * sum;
                        }
                    }
                });
            dx
        })?;
        Ok(Some(out_tensor(dx, res.dims(), res)?))
    }
}

/// Log-softmax over the last dimension as one fused node (with its backward).
pub fn log_softmax(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(LogSoftmaxOp)
}

/// Per-row weighted cross-entropy of logits `(N, V)` against fixed targets: the output `(N, 3)`
/// holds, per row, the weighted loss `w (lse - x[target])`, the arg-max (as f32: exact for any
/// vocabulary below 2^24) and the log-sum-exp. Only the first column has a gradient:
/// `dx = g w (softmax(x) - onehot(target))`. The log-probabilities are never materialised,
/// which was the largest allocation (and a gather with a zero-filled backward) of a CoT step.
#[derive(Debug, Clone)]
struct CrossEntropyOp {
    targets: Vec<u32>,
    weights: Vec<f32>,
}

/// Columns of [`CrossEntropyOp`]'s output.
const CE_COLS: usize = 3;

impl CrossEntropyOp {
    fn check(&self, rows: usize, v: usize) -> Result<()> {
        if self.targets.len() != rows || self.weights.len() != rows {
            candle_core::bail!(
                "cross_entropy: {} targets and {} weights for {rows} rows",
                self.targets.len(),
                self.weights.len()
            );
        }
        if let Some((i, t)) = self
            .targets
            .iter()
            .enumerate()
            .find(|(_, &t)| t as usize >= v)
        {
            candle_core::bail!(
                "cross_entropy: target {t} of row {i} outside the vocabulary of {v}"
            );
        }
        Ok(())
    }
}

/// One row's `[w (lse - x[t]), arg-max, lse]`; the row is overwritten (with `exp(x - max)`).
fn ce_row(row: &mut [f32], target: u32, weight: f32) -> [f32; CE_COLS] {
    let m = kernels::max(row);
    let arg = row.iter().position(|&y| y == m).unwrap_or(0);
    let picked = row[target as usize];
    let lse = if m == f32::NEG_INFINITY {
        // Every entry -inf: NaN, as the log-softmax composition gives.
        f32::NAN
    } else {
        m + kernels::exp_shifted_sum(row, m).ln()
    };
    [weight * (lse - picked), arg as f32, lse]
}

/// One row's gradient in place: `row` holds the logits on entry and `c (softmax - onehot)` on
/// return (`c`: the row's weight times its output gradient; 0 gives a zero row).
fn ce_row_grad(row: &mut [f32], lse: f32, target: u32, c: f32) {
    if c == 0.0 {
        row.fill(0.0);
        return;
    }
    kernels::exp_shifted(row, lse);
    row.iter_mut().for_each(|y| *y *= c);
    row[target as usize] -= c;
}

impl CustomOp1 for CrossEntropyOp {
    fn name(&self) -> &'static str {
        "fused-cross-entropy"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, "cross_entropy logits")?;
        let (rows, v) = l.shape().dims2()?;
        self.check(rows, v)?;
        let mut out = vec![0f32; rows * CE_COLS];
        let per_task = (ELEMS_PER_TASK / v.max(1)).max(1);
        out.par_chunks_mut(per_task * CE_COLS)
            .enumerate()
            .for_each(|(task, o)| {
                let mut e = vec![0f32; v];
                for (j, o) in o.chunks_mut(CE_COLS).enumerate() {
                    let i = task * per_task + j;
                    e.copy_from_slice(&x[i * v..(i + 1) * v]);
                    o.copy_from_slice(&ce_row(&mut e, self.targets[i], self.weights[i]));
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((rows, CE_COLS))))
    }

    fn bwd(&self, x: &Tensor, res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let (rows, v) = x.dims2()?;
        let dx = with_f32s([x, res, g], "cross_entropy backward", |[x, res, g]| {
            let mut dx = vec![0f32; rows * v];
            let per_task = (ELEMS_PER_TASK / v.max(1)).max(1);
            dx.par_chunks_mut(per_task * v)
                .enumerate()
                .for_each(|(task, dc)| {
                    for (j, d) in dc.chunks_mut(v).enumerate() {
                        let i = task * per_task + j;
                        let c = g[i * CE_COLS] * self.weights[i];
                        if c != 0.0 {
                            d.copy_from_slice(&x[i * v..(i + 1) * v]);
                            ce_row_grad(d, res[i * CE_COLS + 2], self.targets[i], c);
                        }
                    }
                });
            dx
        })?;
        Ok(Some(out_tensor(dx, x.dims(), x)?))
    }
}

/// [`CrossEntropyOp`] of the logits `x wᵀ` without materialising them: the rows of `x`
/// `(N, H)` go through in blocks whose logits `(rows, V)` live only inside the block's task, in
/// the forward and again in the backward, which returns `dx = dL wᵀ'` and `dw = dLᵀ x` (`dL`
/// the logits' gradient, block by block). The output is [`CrossEntropyOp`]'s `(N, 3)`.
#[derive(Debug, Clone)]
struct LinearCrossEntropyOp(CrossEntropyOp);

/// Rows of `x` per task of [`LinearCrossEntropyOp`] (its logits block is `rows x V`).
const LCE_ROWS: usize = 32;

impl CustomOp2 for LinearCrossEntropyOp {
    fn name(&self) -> &'static str {
        "fused-linear-cross-entropy"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "linear_cross_entropy x")?;
        let w = f32_slice(s2, l2, "linear_cross_entropy weight")?;
        let ((n, h), (v, wh)) = (l1.shape().dims2()?, l2.shape().dims2()?);
        if wh != h {
            candle_core::bail!(
                "linear_cross_entropy: x {:?} against weight {:?}",
                l1.dims(),
                l2.dims()
            );
        }
        self.0.check(n, v)?;
        let mut out = vec![0f32; n * CE_COLS];
        out.par_chunks_mut(LCE_ROWS * CE_COLS)
            .enumerate()
            .for_each(|(task, o)| {
                let (r0, rows) = (task * LCE_ROWS, o.len() / CE_COLS);
                let xs = &x[r0 * h..(r0 + rows) * h];
                let mut lg = mul_a_bt(xs, w, (rows, v, h), 1.0, false);
                for (j, (row, o)) in lg.chunks_mut(v).zip(o.chunks_mut(CE_COLS)).enumerate() {
                    let i = r0 + j;
                    o.copy_from_slice(&ce_row(row, self.0.targets[i], self.0.weights[i]));
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((n, CE_COLS))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let ((n, h), (v, _)) = (x.dims2()?, w.dims2()?);
        let (targets, weights) = (&self.0.targets, &self.0.weights);
        let (dx, dw) = with_f32s(
            [x, w, res, g],
            "linear_cross_entropy backward",
            |[x, w, res, g]| {
                let mut dx = vec![0f32; n * h];
                // Each task adds its block's dL^T x into its own dw; the partial sums are added
                // at the end (a handful: one per rayon split, not one per block).
                let dw = dx
                    .par_chunks_mut(LCE_ROWS * h)
                    .enumerate()
                    .fold(
                        || vec![0f32; v * h],
                        |mut dw, (task, dxs)| {
                            let (r0, rows) = (task * LCE_ROWS, dxs.len() / h);
                            let cs: Vec<f32> = (r0..r0 + rows)
                                .map(|i| g[i * CE_COLS] * weights[i])
                                .collect();
                            if cs.iter().all(|&c| c == 0.0) {
                                return dw; // no row of the block counts: no gradient
                            }
                            let xs = &x[r0 * h..(r0 + rows) * h];
                            let mut dl = mul_a_bt(xs, w, (rows, v, h), 1.0, false);
                            for (j, row) in dl.chunks_mut(v).enumerate() {
                                let i = r0 + j;
                                ce_row_grad(row, res[i * CE_COLS + 2], targets[i], cs[j]);
                            }
                            // dx_block = dL w; dw += dL^T x_block.
                            matmul(
                                (rows, h, v),
                                dxs,
                                h,
                                false,
                                &dl,
                                (v, 1),
                                w,
                                (h, 1),
                                1.0,
                                false,
                            );
                            matmul(
                                (v, h, rows),
                                &mut dw,
                                h,
                                true,
                                &dl,
                                (1, v),
                                xs,
                                (h, 1),
                                1.0,
                                false,
                            );
                            dw
                        },
                    )
                    .reduce(
                        || vec![0f32; v * h],
                        |mut a, b| {
                            a.iter_mut().zip(&b).for_each(|(a, b)| *a += b);
                            a
                        },
                    );
                (dx, dw)
            },
        )?;
        Ok((
            Some(out_tensor(dx, x.dims(), x)?),
            Some(out_tensor(dw, w.dims(), w)?),
        ))
    }
}

/// Per-row weighted cross-entropy of the logits `x wᵀ` (`x` `(N, H)`, `w` `(V, H)`, CPU f32)
/// without materialising them, as one fused node with gradients for `x` and `w`: the same
/// `(N, 3)` as [`cross_entropy`] of `x.matmul(wᵀ)`. Scratch: a `32 x V` logits block per task,
/// and in the backward a `V x H` partial weight gradient per rayon split (a few per thread,
/// summed at the end).
pub fn linear_cross_entropy(
    x: &Tensor,
    w: &Tensor,
    targets: Vec<u32>,
    weights: Vec<f32>,
) -> Result<Tensor> {
    x.contiguous()?.apply_op2(
        &w.contiguous()?,
        LinearCrossEntropyOp(CrossEntropyOp { targets, weights }),
    )
}

/// Per-row weighted cross-entropy of `logits` `(N, V)` (CPU f32) against `targets` with
/// `weights`, as one fused node: `(N, 3)` with the weighted loss (differentiable), the arg-max
/// and the log-sum-exp of each row (see [`cross_entropy_composed`] for the same in candle ops).
pub fn cross_entropy(logits: &Tensor, targets: Vec<u32>, weights: Vec<f32>) -> Result<Tensor> {
    logits
        .contiguous()?
        .apply_op1(CrossEntropyOp { targets, weights })
}

/// The composed reference of [`cross_entropy`]'s loss column: `w (lse - x[target])` `(N,)`.
pub fn cross_entropy_composed(logits: &Tensor, targets: &[u32], weights: &[f32]) -> Result<Tensor> {
    let n = targets.len();
    let tgt = Tensor::from_slice(targets, n, logits.device())?;
    let w = Tensor::from_slice(weights, n, logits.device())?;
    let max = logits.max_keepdim(D::Minus1)?.detach();
    let shifted = logits.broadcast_sub(&max)?;
    let logp = shifted.broadcast_sub(&shifted.exp()?.sum_keepdim(D::Minus1)?.log()?)?;
    let picked = logp.gather(&tgt.unsqueeze(1)?, 1)?.squeeze(1)?;
    picked.neg()? * w
}

#[cfg(test)]
mod tests {
    use super::super::test_util::{compare, finite_differences, max_diff};
    use super::*;
    use crate::test_util::uniform;
    use candle_core::Device;

    #[test]
    fn log_softmax_matches_the_composition() {
        // Log-softmax rows wider than one task, with an entry whose exp underflows.
        let mut x: Vec<f32> = uniform(1.5, &[5, 4001], 16)
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        x[7] = -1e30;
        compare(
            &[(Tensor::from_vec(x, (5, 4001), &Device::Cpu).unwrap() * 3.0).unwrap()],
            &|t| log_softmax(&t[0]),
            &|t| {
                let m = t[0].max_keepdim(D::Minus1)?.detach();
                let sh = t[0].broadcast_sub(&m)?;
                sh.broadcast_sub(&sh.exp()?.sum_keepdim(D::Minus1)?.log()?)
            },
            1e-4,
        );
    }

    #[test]
    fn cross_entropies_match_the_composition() {
        // Cross-entropy rows wider than one task (and more rows than one task holds), zero and
        // non-unit weights, an entry whose exp underflows.
        let (rows, v) = (9, 2500);
        let mut x: Vec<f32> = uniform(1.5, &[rows, v], 17)
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        x[3] = -1e30;
        let targets: Vec<u32> = (0..rows as u32).map(|i| (i * 977) % v as u32).collect();
        let weights: Vec<f32> = (0..rows).map(|i| [1.0, 0.0, 2.5][i % 3]).collect();
        let logits = (Tensor::from_vec(x, (rows, v), &Device::Cpu).unwrap() * 3.0).unwrap();
        compare(
            std::slice::from_ref(&logits),
            &|t| {
                cross_entropy(&t[0], targets.clone(), weights.clone())?
                    .narrow(1, 0, 1)?
                    .squeeze(1)
            },
            &|t| cross_entropy_composed(&t[0], &targets, &weights),
            1e-4,
        );
        // The other two columns: the arg-max and the log-sum-exp of each row.
        let out = cross_entropy(&logits, targets.clone(), weights.clone()).unwrap();
        let cols: Vec<Vec<f32>> = out.to_vec2().unwrap();
        let want_arg: Vec<u32> = logits.argmax(D::Minus1).unwrap().to_vec1().unwrap();
        let want_lse: Vec<f32> = logits
            .exp()
            .unwrap()
            .sum_keepdim(D::Minus1)
            .unwrap()
            .log()
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        for (i, c) in cols.iter().enumerate() {
            assert_eq!(c[1] as u32, want_arg[i], "row {i}: arg-max");
            assert!(
                (c[2] - want_lse[i]).abs() < 1e-4,
                "row {i}: lse {} vs {}",
                c[2],
                want_lse[i]
            );
        }
        assert!(cross_entropy(&logits, vec![v as u32; rows], weights.clone()).is_err());
        // The same through the head's weight without the logits: more rows than one block
        // (and a partial last block), a block whose rows all have weight 0.
        let (rows, v, hid) = (75, 301, 12);
        let targets: Vec<u32> = (0..rows as u32).map(|i| (i * 131) % v as u32).collect();
        let weights: Vec<f32> = (0..rows)
            .map(|i| {
                if (32..64).contains(&i) {
                    0.0
                } else {
                    [1.0, 0.5, 3.0][i % 3]
                }
            })
            .collect();
        compare(
            &[uniform(1.5, &[rows, hid], 18), uniform(1.5, &[v, hid], 19)],
            &|t| {
                linear_cross_entropy(&t[0], &t[1], targets.clone(), weights.clone())?
                    .narrow(1, 0, 1)?
                    .squeeze(1)
            },
            &|t| cross_entropy_composed(&t[0].matmul(&t[1].t()?)?, &targets, &weights),
            1e-4,
        );
        let x = uniform(1.5, &[rows, hid], 18);
        let w = uniform(1.5, &[v, hid], 19);
        let via_head = linear_cross_entropy(&x, &w, targets.clone(), weights.clone()).unwrap();
        let logits = x.matmul(&w.t().unwrap()).unwrap();
        let via_logits = cross_entropy(&logits, targets.clone(), weights.clone()).unwrap();
        assert!(
            max_diff(&via_head, &via_logits) < 1e-4,
            "linear vs materialised cross-entropy"
        );
        assert!(linear_cross_entropy(&x, &w.narrow(1, 0, 5).unwrap(), targets, weights).is_err());
    }

    #[test]
    fn cross_entropy_backwards_match_finite_differences() {
        let n = 4;
        finite_differences(
            &[uniform(1.5, &[n, 3], 33), uniform(1.5, &[6, 3], 34)],
            &|t| {
                linear_cross_entropy(&t[0], &t[1], vec![5, 0, 2, 2], vec![1.0, 2.0, 0.0, 0.5])?
                    .narrow(1, 0, 1)
            },
            44,
        );
        finite_differences(
            &[uniform(1.5, &[n, 7], 32)],
            &|t| cross_entropy(&t[0], vec![0, 6, 3, 3], vec![1.0, 0.5, 0.0, 2.0])?.narrow(1, 0, 1),
            45,
        );
    }
}
