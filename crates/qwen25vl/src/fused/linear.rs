//! The fused linear layer: the frozen base `x Wᵀ + b` and the base with its trainable LoRA
//! adapter, whose backwards never compute a gradient of the frozen weight.

use super::{out_tensor, ROWS_PER_TASK};
use crate::kernels::{f32_slice, matmul, mul_a_b, mul_a_bt, mul_at_b, with_f32, with_f32s};
use candle_core::{CpuStorage, CustomOp1, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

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

#[cfg(test)]
mod tests {
    use super::super::test_util::{compare, finite_differences};
    use super::*;
    use crate::test_util::uniform;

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
        let w = uniform(1.5, &[out, inp], 1);
        let bias = uniform(1.5, &[out], 2);
        let s = 2.5;
        compare(
            &[
                uniform(1.5, &[n, inp], 3),
                uniform(1.5, &[r, inp], 4),
                uniform(1.5, &[out, r], 5),
            ],
            &|t| lora_linear(&t[0], &w, Some(&bias), &t[1], &t[2], s),
            &|t| {
                let base = composed_linear(&t[0], &w, Some(&bias))?;
                base + (t[0].matmul(&t[1].t()?)?.matmul(&t[2].t()?)? * s)?
            },
            1e-4,
        );
        compare(
            &[uniform(1.5, &[n, inp], 6)],
            &|t| frozen_linear(&t[0], &w, None),
            &|t| composed_linear(&t[0], &w, None),
            1e-4,
        );
        // Leading dimensions are rows.
        compare(
            &[
                uniform(1.5, &[3, 4, inp], 7),
                uniform(1.5, &[r, inp], 8),
                uniform(1.5, &[out, r], 9),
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
    fn lora_linear_backward_matches_finite_differences() {
        let (n, inp, out, r) = (4, 3, 5, 2);
        let w = uniform(1.5, &[out, inp], 21);
        finite_differences(
            &[
                uniform(1.5, &[n, inp], 25),
                uniform(1.5, &[r, inp], 26),
                uniform(1.5, &[out, r], 27),
            ],
            &|t| lora_linear(&t[0], &w, None, &t[1], &t[2], 1.5),
            40,
        );
    }
}
