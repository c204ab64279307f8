//! Fused CPU f32 ops with a backward, for the differentiable forward of the language model:
//! the linear layer with its LoRA adapter, RMSNorm, SwiGLU and the rotary embedding.
//!
//! Why: candle's autograd computes the gradient of *both* operands of every product, so each
//! frozen base weight got a full-size weight gradient that was then thrown away, and every op
//! of a composition (RMSNorm is six, RoPE five) adds a node whose gradient is allocated,
//! zeroed and summed. Each op here is one node whose backward computes only the gradients
//! that training uses (the frozen weights, norms and rotary tables are held by the op, not
//! passed as tensors), on slices through `gemm` and the vectorised [`crate::kernels::exp_in_place`].
//!
//! [`enabled`] says when they apply (CPU, f32, `FANTASYVLN_FUSED` not `off`); elsewhere the
//! callers keep the composed candle ops, which the tests compare these against.

use crate::kernels::{self, exp_in_place, f32_slice, matmul, with_f32, with_f32s};
use crate::kernels::{mul_a_b, mul_a_bt, mul_at_b, SyncPtr};
use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape};
use candle_core::{Tensor, D};
use rayon::prelude::*;

/// Rows per rayon task of the row-wise ops (enough work to pay for a task).
const ROWS_PER_TASK: usize = 64;

/// Whether the fused ops serve a forward on `x` (differentiable or inference): CPU f32, not
/// switched off by `FANTASYVLN_FUSED=off` (for A/B measurements and bisecting). Elsewhere
/// (CUDA, bf16) the composed candle ops run: the fused kernels are CPU-only.
pub fn enabled(x: &Tensor) -> bool {
    static OFF: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let off = *OFF.get_or_init(|| std::env::var("FANTASYVLN_FUSED").is_ok_and(|v| v == "off"));
    !off && x.device().is_cpu() && x.dtype() == DType::F32
}

fn host_vec(t: &Tensor, what: &str) -> Result<Vec<f32>> {
    with_f32(t, what, |s| s.to_vec())
}

fn out_tensor(v: Vec<f32>, shape: &[usize], like: &Tensor) -> Result<Tensor> {
    Tensor::from_vec(v, shape, like.device())
}

// ---------------------------------------------------------------------------------------------
// Linear + LoRA

/// `y = x W^T + b + s (x A^T) B^T` for `x` `[..., in]`, with `W` `[out, in]` and `b` frozen
/// (held by the op) and the adapter factors `A` `[r, in]`, `B` `[out, r]` as arguments
/// (trainable). The backward gives `dx`, `dA`, `dB`, never a gradient of `W`.
///
/// Both passes use the merged weight `W' = W + s B A` (built per call: `out x in x r`
/// multiply-adds, against `N x in x out` for the product), so that the forward is one product
/// and `dx = g W'` another; only `dA` and `dB` need the factors. Mathematically the PEFT
/// formula; rounded differently (the tests bound the difference).
#[derive(Debug, Clone)]
struct LoraLinearOp {
    w: Tensor,
    bias: Option<Tensor>,
    scale: f32,
}

/// `y = x W^T + b` with `W` and `b` frozen: the backward gives `dx` only.
#[derive(Debug, Clone)]
struct FrozenLinearOp {
    w: Tensor,
    bias: Option<Tensor>,
}

/// `y (n x out) = x W^T + b`.
fn linear_forward(x: &[f32], w: &[f32], bias: Option<&[f32]>, n: usize, inp: usize) -> Vec<f32> {
    let out = w.len() / inp;
    let mut y = mul_a_bt(x, w, (n, out, inp), 1.0, true);
    if let Some(b) = bias {
        y.par_chunks_mut(out * ROWS_PER_TASK).for_each(|rows| {
            for row in rows.chunks_mut(out) {
                row.iter_mut().zip(b).for_each(|(v, &bb)| *v += bb);
            }
        });
    }
    y
}

/// `dx (n x in) = g (n x out) · W (out x in)`.
fn linear_input_grad(g: &[f32], w: &[f32], n: usize, inp: usize) -> Vec<f32> {
    let out = w.len() / inp;
    mul_a_b(g, w, (n, inp, out), 1.0, true)
}

/// `W + s B A` (`[out, in]`).
fn merged_weight(w: &[f32], a: &[f32], b: &[f32], s: f32, inp: usize) -> Vec<f32> {
    let out = w.len() / inp;
    let r = a.len() / inp;
    let mut m = w.to_vec();
    matmul(
        (out, inp, r),
        &mut m,
        inp,
        true,
        b,
        (r, 1),
        a,
        (inp, 1),
        s,
        true,
    );
    m
}

/// `(rows, in)` of an input `[..., in]`, and the output shape `[..., out]`.
fn rows_of(l: &Layout, inp: usize, out: usize) -> Result<(usize, Shape)> {
    let dims = l.dims();
    if dims.last() != Some(&inp) {
        candle_core::bail!("linear: input {dims:?} for a layer of {inp} inputs");
    }
    let mut od = dims.to_vec();
    *od.last_mut().expect("checked above") = out;
    Ok((l.shape().elem_count() / inp, Shape::from(od)))
}

fn with_weights<R>(
    w: &Tensor,
    bias: &Option<Tensor>,
    f: impl FnOnce(&[f32], Option<&[f32]>) -> R,
) -> Result<R> {
    match bias {
        Some(b) => with_f32s([w, b], "linear weight and bias", |[ws, bs]| f(ws, Some(bs))),
        None => with_f32(w, "linear weight", |ws| f(ws, None)),
    }
}

impl CustomOp1 for FrozenLinearOp {
    fn name(&self) -> &'static str {
        "fused-frozen-linear"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, "linear input")?;
        let (out, inp) = self.w.dims2()?;
        let (n, shape) = rows_of(l, inp, out)?;
        let y = with_weights(&self.w, &self.bias, |w, b| linear_forward(x, w, b, n, inp))?;
        Ok((CpuStorage::F32(y), shape))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let inp = self.w.dim(1)?;
        let n = x.elem_count() / inp;
        let dx = with_f32s([g, &self.w], "linear backward", |[g, w]| {
            linear_input_grad(g, w, n, inp)
        })?;
        Ok(Some(out_tensor(dx, x.dims(), x)?))
    }
}

impl CustomOp3 for LoraLinearOp {
    fn name(&self) -> &'static str {
        "fused-lora-linear"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "linear input")?;
        let a = f32_slice(s2, l2, "lora_A")?;
        let bm = f32_slice(s3, l3, "lora_B")?;
        let (out, inp) = self.w.dims2()?;
        let (n, shape) = rows_of(l1, inp, out)?;
        if l2.dims().get(1) != Some(&inp) || l3.dims().first() != Some(&out) {
            candle_core::bail!(
                "LoRA factors {:?}, {:?} do not fit a layer [{out}, {inp}]",
                l2.dims(),
                l3.dims()
            );
        }
        let y = with_weights(&self.w, &self.bias, |w, b| {
            let merged = merged_weight(w, a, bm, self.scale, inp);
            linear_forward(x, &merged, b, n, inp)
        })?;
        Ok((CpuStorage::F32(y), shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (out, inp) = self.w.dims2()?;
        let r = a.dim(0)?;
        let n = x.elem_count() / inp;
        let s = self.scale;
        let (dx, da, db) = with_f32s([x, a, b, g, &self.w], "LoRA backward", |[x, a, b, g, w]| {
            // dx = g (W + s B A).
            let dx = linear_input_grad(g, &merged_weight(w, a, b, s, inp), n, inp);
            // dA = s (g B)^T x  [r, in].
            let gb = mul_a_b(g, b, (n, r, out), 1.0, true);
            let da = mul_at_b(&gb, x, (r, inp, n), s, true);
            // dB = s g^T (x A^T)  [out, r].
            let low = mul_a_bt(x, a, (n, r, inp), 1.0, true);
            let db = mul_at_b(g, &low, (out, r, n), s, true);
            (dx, da, db)
        })?;
        Ok((
            Some(out_tensor(dx, x.dims(), x)?),
            Some(out_tensor(da, &[r, inp], x)?),
            Some(out_tensor(db, &[out, r], x)?),
        ))
    }
}

/// The frozen base of a linear layer on `x` `[..., in]` as one fused node (gradient w.r.t. `x`
/// only). `w` `[out, in]`, `bias` `[out]`.
pub fn frozen_linear(x: &Tensor, w: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let op = FrozenLinearOp {
        w: w.contiguous()?,
        bias: bias.map(|b| b.contiguous()).transpose()?,
    };
    x.contiguous()?.apply_op1(op)
}

/// A linear layer with a trainable LoRA adapter on `x` `[..., in]` as one fused node:
/// `x W^T + b + scale (x A^T) B^T`, gradients for `x`, `a` `[r, in]` and `b_factor` `[out, r]`.
pub fn lora_linear(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    a: &Tensor,
    b_factor: &Tensor,
    scale: f64,
) -> Result<Tensor> {
    let op = LoraLinearOp {
        w: w.contiguous()?,
        bias: bias.map(|b| b.contiguous()).transpose()?,
        scale: scale as f32,
    };
    x.contiguous()?
        .apply_op3(&a.contiguous()?, &b_factor.contiguous()?, op)
}

// ---------------------------------------------------------------------------------------------
// RMSNorm

/// `y = x / sqrt(mean(x^2) + eps) * w` over the last dimension, `w` frozen.
#[derive(Debug, Clone)]
struct RmsNormOp {
    w: Vec<f32>,
    eps: f32,
}

fn rstd(row: &[f32], eps: f32) -> f32 {
    let ss: f32 = row.iter().map(|v| v * v).sum();
    1.0 / (ss / row.len() as f32 + eps).sqrt()
}

impl CustomOp1 for RmsNormOp {
    fn name(&self) -> &'static str {
        "fused-rms-norm"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, "rms_norm input")?;
        let h = self.w.len();
        if l.dims().last() != Some(&h) {
            candle_core::bail!("rms_norm: input {:?} for a weight of {h}", l.dims());
        }
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(h * ROWS_PER_TASK)
            .zip(x.par_chunks(h * ROWS_PER_TASK))
            .for_each(|(yr, xr)| {
                for (yo, xi) in yr.chunks_mut(h).zip(xr.chunks(h)) {
                    let r = rstd(xi, self.eps);
                    for ((o, &v), &w) in yo.iter_mut().zip(xi).zip(&self.w) {
                        *o = v * r * w;
                    }
                }
            });
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let h = self.w.len();
        let dx = with_f32s([x, g], "rms_norm backward", |[xs, gs]| {
            let mut dx = vec![0f32; xs.len()];
            // dx = r (g w - x̂ mean(g w x̂)), x̂ = x r.
            dx.par_chunks_mut(h * ROWS_PER_TASK)
                .zip(
                    xs.par_chunks(h * ROWS_PER_TASK)
                        .zip(gs.par_chunks(h * ROWS_PER_TASK)),
                )
                .for_each(|(dr, (xr, gr))| {
                    for ((d, xi), gi) in dr.chunks_mut(h).zip(xr.chunks(h)).zip(gr.chunks(h)) {
                        let r = rstd(xi, self.eps);
                        let dot: f32 = xi
                            .iter()
                            .zip(gi)
                            .zip(&self.w)
                            .map(|((&v, &gg), &w)| v * r * gg * w)
                            .sum();
                        let m = dot / h as f32;
                        for (((o, &v), &gg), &w) in d.iter_mut().zip(xi).zip(gi).zip(&self.w) {
                            *o = r * (gg * w - v * r * m);
                        }
                    }
                });
            dx
        })?;
        Ok(Some(out_tensor(dx, x.dims(), x)?))
    }
}

/// RMSNorm over the last dimension with a frozen `weight`, one fused node (gradient w.r.t. `x`).
pub fn rms_norm(x: &Tensor, weight: &Tensor, eps: f64) -> Result<Tensor> {
    let op = RmsNormOp {
        w: host_vec(weight, "rms_norm weight")?,
        eps: eps as f32,
    };
    x.contiguous()?.apply_op1(op)
}

// ---------------------------------------------------------------------------------------------
// SwiGLU

/// `y = silu(gate) * up`.
#[derive(Debug, Clone, Copy)]
struct SwiGluOp;

/// `sigmoid(g)` of a chunk into `out`.
fn sigmoid_into(g: &[f32], out: &mut [f32]) {
    out.iter_mut().zip(g).for_each(|(o, &v)| *o = -v);
    exp_in_place(out);
    out.iter_mut().for_each(|o| *o = 1.0 / (1.0 + *o));
}

/// Elements per rayon task of the element-wise ops.
const ELEMS_PER_TASK: usize = 1 << 14;

impl CustomOp2 for SwiGluOp {
    fn name(&self) -> &'static str {
        "fused-swiglu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = f32_slice(s1, l1, "swiglu gate")?;
        let u = f32_slice(s2, l2, "swiglu up")?;
        if l1.dims() != l2.dims() {
            candle_core::bail!("swiglu: gate {:?} and up {:?} differ", l1.dims(), l2.dims());
        }
        let mut y = vec![0f32; g.len()];
        y.par_chunks_mut(ELEMS_PER_TASK)
            .zip(
                g.par_chunks(ELEMS_PER_TASK)
                    .zip(u.par_chunks(ELEMS_PER_TASK)),
            )
            .for_each(|(yc, (gc, uc))| {
                sigmoid_into(gc, yc);
                for ((o, &gg), &uu) in yc.iter_mut().zip(gc).zip(uc) {
                    *o *= gg * uu;
                }
            });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        gate: &Tensor,
        up: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dg, du) = with_f32s([gate, up, grad], "swiglu backward", |[gs, us, ds]| {
            let mut dg = vec![0f32; gs.len()];
            let mut du = vec![0f32; gs.len()];
            dg.par_chunks_mut(ELEMS_PER_TASK)
                .zip(du.par_chunks_mut(ELEMS_PER_TASK))
                .zip(gs.par_chunks(ELEMS_PER_TASK))
                .zip(
                    us.par_chunks(ELEMS_PER_TASK)
                        .zip(ds.par_chunks(ELEMS_PER_TASK)),
                )
                .for_each(|(((dgc, duc), gc), (uc, dc))| {
                    // dgc holds sigmoid(g) first.
                    sigmoid_into(gc, dgc);
                    for ((((dgo, duo), &gg), &uu), &dd) in
                        dgc.iter_mut().zip(duc.iter_mut()).zip(gc).zip(uc).zip(dc)
                    {
                        let sg = *dgo;
                        *duo = dd * gg * sg;
                        *dgo = dd * uu * sg * (1.0 + gg * (1.0 - sg));
                    }
                });
            (dg, du)
        })?;
        Ok((
            Some(out_tensor(dg, gate.dims(), gate)?),
            Some(out_tensor(du, gate.dims(), gate)?),
        ))
    }
}

/// `silu(gate) * up` as one fused node (gradients for both).
pub fn swiglu(gate: &Tensor, up: &Tensor) -> Result<Tensor> {
    gate.contiguous()?.apply_op2(&up.contiguous()?, SwiGluOp)
}

// ---------------------------------------------------------------------------------------------
// Log-softmax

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

// ---------------------------------------------------------------------------------------------
// Cross-entropy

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

// ---------------------------------------------------------------------------------------------
// Heads: split (with the rotary embedding) and merge

/// Splits `x` `(B, L, H * D)` (a projection's output) into heads `(B, H, L, D)`, rotating each
/// row by `x * cos + rotate_half(x) * sin` when tables `(B, L, D)` are held.
#[derive(Debug, Clone)]
struct SplitHeadsOp {
    heads: usize,
    rot: Option<(Vec<f32>, Vec<f32>)>,
}

/// Merges heads `(B, H, L, W)` into `(B, L, H * D)`, keeping the first `D <= W` columns of each
/// row (the fused attention's output carries a log-sum-exp column after them).
#[derive(Debug, Clone, Copy)]
struct MergeHeadsOp {
    d: usize,
}

/// One row: `y[..h] = x[..h] c[..h] - x[h..] s[..h]`, `y[h..] = x[h..] c[h..] + x[..h] s[h..]`
/// (forward), or its transpose (backward).
fn rope_row(x: &[f32], c: &[f32], s: &[f32], y: &mut [f32], backward: bool) {
    let h = x.len() / 2;
    for j in 0..h {
        let (x1, x2) = (x[j], x[j + h]);
        if backward {
            // dx1 = g1 c1 + g2 s2 ; dx2 = g2 c2 - g1 s1.
            y[j] = x1 * c[j] + x2 * s[j + h];
            y[j + h] = x2 * c[j + h] - x1 * s[j];
        } else {
            y[j] = x1 * c[j] - x2 * s[j];
            y[j + h] = x2 * c[j + h] + x1 * s[j + h];
        }
    }
}

/// Moves rows between the `(B, L, H, ·)` and `(B, H, L, ·)` orders: row `(b, l, h)` of `src`
/// (rows of `src_w`) goes to `(b, h, l)` of the result (rows of `dst_w`) when `to_heads`, and
/// back otherwise; `f(src_row, dst_row, position b * L + l)` writes each row (the rest of a
/// wider destination row stays 0).
fn permute_rows(
    src: &[f32],
    (b, l, h): (usize, usize, usize),
    (src_w, dst_w): (usize, usize),
    to_heads: bool,
    f: impl Fn(&[f32], &mut [f32], usize) + Sync,
) -> Vec<f32> {
    let mut out = vec![0f32; b * l * h * dst_w];
    let out_ptr = SyncPtr(out.as_mut_ptr());
    (0..b * l).into_par_iter().with_min_len(16).for_each(|p| {
        let (bi, li) = (p / l, p % l);
        for hi in 0..h {
            let blh = (bi * l + li) * h + hi;
            let bhl = (bi * h + hi) * l + li;
            let (from, to) = if to_heads { (blh, bhl) } else { (bhl, blh) };
            // SAFETY: each destination row is written by exactly one task (one per (b, l),
            // looping over h), and `out` outlives the parallel loop.
            let dst =
                unsafe { std::slice::from_raw_parts_mut(out_ptr.get().add(to * dst_w), dst_w) };
            f(&src[from * src_w..(from + 1) * src_w], dst, p);
        }
    });
    out
}

impl SplitHeadsOp {
    /// `src` in `(B, L, H, D)` order to `(B, H, L, D)` (forward) or back (backward, with the
    /// transposed rotation).
    fn apply(
        &self,
        src: &[f32],
        (b, l, h, d): (usize, usize, usize, usize),
        backward: bool,
    ) -> Vec<f32> {
        let dims = (b, l, h);
        match &self.rot {
            Some((cos, sin)) => permute_rows(src, dims, (d, d), !backward, |x, y, p| {
                rope_row(
                    x,
                    &cos[p * d..(p + 1) * d],
                    &sin[p * d..(p + 1) * d],
                    y,
                    backward,
                )
            }),
            None => permute_rows(src, dims, (d, d), !backward, |x, y, _| y.copy_from_slice(x)),
        }
    }
}

impl CustomOp1 for SplitHeadsOp {
    fn name(&self) -> &'static str {
        "fused-split-heads"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, "split_heads input")?;
        let [b, len, hd] = <[usize; 3]>::try_from(l.dims()).map_err(|_| {
            candle_core::Error::Msg("split_heads: input must be (B, L, H * D)".into())
        })?;
        let h = self.heads;
        if h == 0 || hd % h != 0 {
            candle_core::bail!("split_heads: {hd} columns do not split into {h} heads");
        }
        let d = hd / h;
        if let Some((cos, _)) = &self.rot {
            if cos.len() != b * len * d || !d.is_multiple_of(2) {
                candle_core::bail!(
                    "rope: tables of {} values for input {:?} in {h} heads",
                    cos.len(),
                    l.dims()
                );
            }
        }
        let y = self.apply(x, (b, len, h, d), false);
        Ok((CpuStorage::F32(y), Shape::from((b, h, len, d))))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let (b, l, hd) = x.dims3()?;
        let h = self.heads;
        let dx = with_f32(g, "split_heads gradient", |gs| {
            self.apply(gs, (b, l, h, hd / h), true)
        })?;
        Ok(Some(out_tensor(dx, x.dims(), x)?))
    }
}

impl CustomOp1 for MergeHeadsOp {
    fn name(&self) -> &'static str {
        "fused-merge-heads"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, "merge_heads input")?;
        let [b, h, len, w] = <[usize; 4]>::try_from(l.dims()).map_err(|_| {
            candle_core::Error::Msg("merge_heads: input must be (B, H, L, W)".into())
        })?;
        let d = self.d;
        if d > w {
            candle_core::bail!("merge_heads: {d} columns of rows of {w}");
        }
        let y = permute_rows(x, (b, len, h), (w, d), false, |x, y, _| {
            y.copy_from_slice(&x[..d])
        });
        Ok((CpuStorage::F32(y), Shape::from((b, len, h * d))))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let (b, h, l, w) = x.dims4()?;
        let d = self.d;
        let dx = with_f32(g, "merge_heads gradient", |gs| {
            permute_rows(gs, (b, l, h), (d, w), true, |g, dx, _| {
                dx[..d].copy_from_slice(g)
            })
        })?;
        Ok(Some(out_tensor(dx, x.dims(), x)?))
    }
}

/// The rotary embedding of the `heads` heads of `x` `(B, L, heads * D)` with full-width tables
/// `cos`, `sin` `(B, L, D)`, returned as `(B, heads, L, D)`: one fused node (gradient w.r.t.
/// `x`).
pub fn rope_heads(x: &Tensor, heads: usize, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    let op = SplitHeadsOp {
        heads,
        rot: Some((host_vec(cos, "rope cos")?, host_vec(sin, "rope sin")?)),
    };
    x.contiguous()?.apply_op1(op)
}

/// `x` `(B, L, heads * D)` as `(B, heads, L, D)`, contiguous: one fused node.
pub fn split_heads(x: &Tensor, heads: usize) -> Result<Tensor> {
    x.contiguous()?.apply_op1(SplitHeadsOp { heads, rot: None })
}

/// The first `d` columns of `x` `(B, H, L, W)` as `(B, L, H * d)`: one fused node.
pub fn merge_heads(x: &Tensor, d: usize) -> Result<Tensor> {
    x.contiguous()?.apply_op1(MergeHeadsOp { d })
}

/// The composed reference of [`rope_heads`] (candle ops).
pub fn rope_heads_composed(x: &Tensor, heads: usize, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    let (b, l, hd) = x.dims3()?;
    let xt = x
        .reshape((b, l, heads, hd / heads))?
        .transpose(1, 2)?
        .contiguous()?;
    let (cos, sin) = (cos.unsqueeze(1)?, sin.unsqueeze(1)?);
    crate::ops::apply_rotary(&xt, &cos, &sin)
}

/// The composed reference of [`rms_norm`] (candle ops).
pub fn rms_norm_composed(x: &Tensor, weight: &Tensor, eps: f64) -> Result<Tensor> {
    let ms = x.sqr()?.mean_keepdim(D::Minus1)?;
    x.broadcast_div(&(ms + eps)?.sqrt()?)?.broadcast_mul(weight)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use rand::{Rng, SeedableRng};

    fn randn(shape: &[usize], seed: u64) -> Tensor {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.5f32..1.5)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        crate::check::max_abs_diff(a, b).unwrap() as f32
    }

    /// Values and the gradients of `sum(w * f(vars))` for each var, through `f`.
    fn run(
        vars: &[Var],
        w: &Tensor,
        f: &dyn Fn(&[Tensor]) -> Result<Tensor>,
    ) -> (Tensor, Vec<Tensor>) {
        let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let y = f(&ts).unwrap();
        let loss = (&y * w).unwrap().sum_all().unwrap();
        let g = loss.backward().unwrap();
        let grads = vars
            .iter()
            .map(|v| g.get(v.as_tensor()).expect("a gradient").clone())
            .collect();
        (y, grads)
    }

    /// Fused vs composed: values and every gradient within `tol`, and the gradients carry signal.
    fn compare(
        inputs: &[Tensor],
        fused: &dyn Fn(&[Tensor]) -> Result<Tensor>,
        composed: &dyn Fn(&[Tensor]) -> Result<Tensor>,
        tol: f32,
    ) {
        let vars: Vec<Var> = inputs
            .iter()
            .map(|t| Var::from_tensor(t).unwrap())
            .collect();
        let y = composed(
            &vars
                .iter()
                .map(|v| v.as_tensor().clone())
                .collect::<Vec<_>>(),
        )
        .unwrap();
        let w = randn(y.dims(), 99);
        let (yf, gf) = run(&vars, &w, fused);
        let (yc, gc) = run(&vars, &w, composed);
        assert_eq!(yf.dims(), yc.dims());
        let d = max_diff(&yf, &yc);
        assert!(d < tol, "values differ by {d}");
        for (i, (a, b)) in gf.iter().zip(&gc).enumerate() {
            let d = max_diff(a, b);
            assert!(d < tol, "gradient {i} differs by {d}");
            let size = b.abs().unwrap().flatten_all().unwrap().max(0).unwrap();
            assert!(
                size.to_scalar::<f32>().unwrap() > 1e-3,
                "gradient {i} is zero"
            );
        }
    }

    fn composed_linear(x: &Tensor, w: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
        let y = x.matmul(&w.t()?)?;
        match bias {
            Some(b) => y.broadcast_add(b),
            None => Ok(y),
        }
    }

    #[test]
    fn lora_linear_matches_the_composition() {
        // Odd sizes; B non-zero so that every path carries gradient.
        let (n, inp, out, r) = (37, 13, 11, 5);
        let w = randn(&[out, inp], 1);
        let bias = randn(&[out], 2);
        let s = 2.5;
        compare(
            &[
                randn(&[n, inp], 3),
                randn(&[r, inp], 4),
                randn(&[out, r], 5),
            ],
            &|t| lora_linear(&t[0], &w, Some(&bias), &t[1], &t[2], s),
            &|t| {
                let base = composed_linear(&t[0], &w, Some(&bias))?;
                base + (t[0].matmul(&t[1].t()?)?.matmul(&t[2].t()?)? * s)?
            },
            1e-4,
        );
        compare(
            &[randn(&[n, inp], 6)],
            &|t| frozen_linear(&t[0], &w, None),
            &|t| composed_linear(&t[0], &w, None),
            1e-4,
        );
        // Leading dimensions are rows.
        compare(
            &[
                randn(&[3, 4, inp], 7),
                randn(&[r, inp], 8),
                randn(&[out, r], 9),
            ],
            &|t| lora_linear(&t[0], &w, None, &t[1], &t[2], s),
            &|t| {
                let x = t[0].reshape((12, inp))?;
                let y = (composed_linear(&x, &w, None)?
                    + (x.matmul(&t[1].t()?)?.matmul(&t[2].t()?)? * s)?)?;
                y.reshape((3, 4, out))
            },
            1e-4,
        );
    }

    #[test]
    fn rms_norm_swiglu_and_rope_match_the_composition() {
        let weight = randn(&[24], 7);
        compare(
            &[randn(&[3, 7, 24], 8)],
            &|t| rms_norm(&t[0], &weight, 1e-6),
            &|t| rms_norm_composed(&t[0], &weight, 1e-6),
            1e-4,
        );
        // Large enough for several rayon tasks.
        compare(
            &[
                (randn(&[130, 257], 9) * 4.0).unwrap(),
                randn(&[130, 257], 10),
            ],
            &|t| swiglu(&t[0], &t[1]),
            &|t| t[0].silu()? * &t[1],
            1e-4,
        );
        let (b, l, h, d) = (2, 9, 3, 8);
        let cos = randn(&[b, l, d], 11);
        let sin = randn(&[b, l, d], 12);
        compare(
            &[randn(&[b, l, h * d], 13)],
            &|t| rope_heads(&t[0], h, &cos, &sin),
            &|t| rope_heads_composed(&t[0], h, &cos, &sin),
            1e-5,
        );
        // Log-softmax rows wider than one task, with an entry whose exp underflows.
        let mut x: Vec<f32> = randn(&[5, 4001], 16)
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
        compare(
            &[randn(&[b, l, h * d], 14)],
            &|t| split_heads(&t[0], h),
            &|t| t[0].reshape((b, l, h, d))?.transpose(1, 2)?.contiguous(),
            1e-6,
        );
        // Cross-entropy rows wider than one task (and more rows than one task holds), zero and
        // non-unit weights, an entry whose exp underflows.
        let (rows, v) = (9, 2500);
        let mut x: Vec<f32> = randn(&[rows, v], 17)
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
            &[randn(&[rows, hid], 18), randn(&[v, hid], 19)],
            &|t| {
                linear_cross_entropy(&t[0], &t[1], targets.clone(), weights.clone())?
                    .narrow(1, 0, 1)?
                    .squeeze(1)
            },
            &|t| cross_entropy_composed(&t[0].matmul(&t[1].t()?)?, &targets, &weights),
            1e-4,
        );
        let x = randn(&[rows, hid], 18);
        let w = randn(&[v, hid], 19);
        let via_head = linear_cross_entropy(&x, &w, targets.clone(), weights.clone()).unwrap();
        let logits = x.matmul(&w.t().unwrap()).unwrap();
        let via_logits = cross_entropy(&logits, targets.clone(), weights.clone()).unwrap();
        assert!(
            max_diff(&via_head, &via_logits) < 1e-4,
            "linear vs materialised cross-entropy"
        );
        assert!(linear_cross_entropy(&x, &w.narrow(1, 0, 5).unwrap(), targets, weights).is_err());
        // Merge drops the extra (log-sum-exp) column of each row.
        compare(
            &[randn(&[b, h, l, d + 1], 15)],
            &|t| merge_heads(&t[0], d),
            &|t| {
                t[0].narrow(3, 0, d)?
                    .transpose(1, 2)?
                    .contiguous()?
                    .reshape((b, l, h * d))
            },
            1e-6,
        );
    }

    /// The fused backwards against central finite differences in f64 of the fused forwards.
    #[test]
    fn fused_backwards_match_finite_differences() {
        let (n, inp, out, r) = (4, 3, 5, 2);
        let w = randn(&[out, inp], 21);
        let weight = randn(&[inp], 22);
        let cos = randn(&[1, n, 4], 23);
        let sin = randn(&[1, n, 4], 24);
        type F<'a> = Box<dyn Fn(&[Tensor]) -> Result<Tensor> + 'a>;
        let cases: Vec<(Vec<Tensor>, F)> = vec![
            (
                vec![
                    randn(&[n, inp], 25),
                    randn(&[r, inp], 26),
                    randn(&[out, r], 27),
                ],
                Box::new(|t: &[Tensor]| lora_linear(&t[0], &w, None, &t[1], &t[2], 1.5)),
            ),
            (
                vec![randn(&[n, inp], 28)],
                Box::new(|t: &[Tensor]| rms_norm(&t[0], &weight, 1e-5)),
            ),
            (
                vec![randn(&[n, inp], 29), randn(&[n, inp], 30)],
                Box::new(|t: &[Tensor]| swiglu(&t[0], &t[1])),
            ),
            (
                vec![randn(&[1, n, 2 * 4], 31)],
                Box::new(|t: &[Tensor]| rope_heads(&t[0], 2, &cos, &sin)),
            ),
            (
                vec![randn(&[n, 3], 33), randn(&[6, 3], 34)],
                Box::new(|t: &[Tensor]| {
                    linear_cross_entropy(&t[0], &t[1], vec![5, 0, 2, 2], vec![1.0, 2.0, 0.0, 0.5])?
                        .narrow(1, 0, 1)
                }),
            ),
            (
                vec![randn(&[n, 7], 32)],
                Box::new(|t: &[Tensor]| {
                    cross_entropy(&t[0], vec![0, 6, 3, 3], vec![1.0, 0.5, 0.0, 2.0])?
                        .narrow(1, 0, 1)
                }),
            ),
        ];
        for (ci, (inputs, f)) in cases.iter().enumerate() {
            let vars: Vec<Var> = inputs
                .iter()
                .map(|t| Var::from_tensor(t).unwrap())
                .collect();
            let y = f(&vars
                .iter()
                .map(|v| v.as_tensor().clone())
                .collect::<Vec<_>>())
            .unwrap();
            let wt = randn(y.dims(), 40 + ci as u64);
            let (_, grads) = run(&vars, &wt, &**f);
            let loss_at = |ts: &[Tensor]| -> f64 {
                (f(ts).unwrap() * &wt)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap() as f64
            };
            for (vi, v) in inputs.iter().enumerate() {
                let base: Vec<f32> = v.flatten_all().unwrap().to_vec1().unwrap();
                let got: Vec<f32> = grads[vi].flatten_all().unwrap().to_vec1().unwrap();
                for e in 0..base.len() {
                    let h = 1e-2f32;
                    let at = |delta: f32| {
                        let mut p = base.clone();
                        p[e] += delta;
                        let mut ts = inputs.clone();
                        ts[vi] = Tensor::from_vec(p, v.dims(), &Device::Cpu).unwrap();
                        loss_at(&ts)
                    };
                    let fd = (at(h) - at(-h)) / (2.0 * h as f64);
                    let g = got[e] as f64;
                    assert!(
                        (fd - g).abs() < 2e-2 * (1.0 + fd.abs()),
                        "case {ci}, input {vi}, element {e}: finite difference {fd} vs backward {g}"
                    );
                }
            }
        }
    }
}
