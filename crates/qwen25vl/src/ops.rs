//! Shared numerics: RMSNorm, softmax, rotary application and linear helpers, each with a fused
//! (inference) and a differentiable (training) variant selected by [`ForwardMode`].
//!
//! candle's fused kernels (`softmax_last_dim`, `ops::rms_norm`, `rotary_emb::rope`) have no
//! backward and silently cut the gradient graph; [`ForwardMode::Differentiable`] uses only
//! compositions of ops that have one.

use crate::lora::LoraLinear;
use candle_core::{DType, Result, Tensor, D};

/// Selects fused kernels (fast, no gradients) or differentiable compositions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ForwardMode {
    /// Fused kernels where available; gradients do not flow through them.
    #[default]
    Inference,
    /// Only ops with a backward; use for training.
    Differentiable,
}

/// The dtype in which normalisation and softmax run for activations of dtype `dt`: f32 as in
/// transformers, except that f64 activations (used by finite-difference tests) stay f64.
pub fn upcast(dt: DType) -> DType {
    if dt == DType::F64 {
        DType::F64
    } else {
        DType::F32
    }
}

/// HF `Qwen2RMSNorm`: normalise in f32, cast back to the input dtype, then multiply by `weight`.
pub fn rms_norm(x: &Tensor, weight: &Tensor, eps: f64, mode: ForwardMode) -> Result<Tensor> {
    match mode {
        // The fused op in inference too: rows split over rayon's threads (candle's runs on its
        // one element-wise thread, see `runtime::tune`), and the same bits as training.
        _ if crate::fused::enabled(x) => crate::fused::rms_norm(x, weight, eps),
        ForwardMode::Inference if x.dtype() == DType::F32 && x.is_contiguous() => {
            candle_nn::ops::rms_norm(x, weight, eps as f32)
        }
        _ => {
            let dt = x.dtype();
            let x32 = x.to_dtype(upcast(dt))?;
            let ms = x32.sqr()?.mean_keepdim(D::Minus1)?;
            let normed = x32.broadcast_div(&(ms + eps)?.sqrt()?)?;
            normed.to_dtype(dt)?.broadcast_mul(weight)
        }
    }
}

/// Softmax over the last dimension.
///
/// The differentiable variant on CPU f32 is one fused op with a fused backward
/// ([`SoftmaxLastDim`]): the composition of max, sub, exp, sum and div materialises five
/// attention-sized tensors per layer and twice as many in the backward, which dominated training
/// time on the tiny model.
pub fn softmax_last(x: &Tensor, mode: ForwardMode) -> Result<Tensor> {
    match mode {
        ForwardMode::Inference => candle_nn::ops::softmax_last_dim(x),
        ForwardMode::Differentiable if x.device().is_cpu() && x.dtype() == DType::F32 => {
            x.contiguous()?.apply_op1(SoftmaxLastDim)
        }
        ForwardMode::Differentiable => candle_nn::ops::softmax(x, D::Minus1),
    }
}

/// Softmax over the last dimension of a contiguous CPU f32 tensor, with a backward.
#[derive(Debug, Clone, Copy)]
pub struct SoftmaxLastDim;

fn contiguous_f32<'a>(
    s: &'a candle_core::CpuStorage,
    l: &candle_core::Layout,
    what: &str,
) -> Result<&'a [f32]> {
    let candle_core::CpuStorage::F32(v) = s else {
        candle_core::bail!(
            "{what}: expected f32 storage, got {:?}",
            candle_core::backend::BackendStorage::dtype(s)
        );
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("{what}: expected a contiguous tensor"),
    }
}

impl candle_core::CustomOp1 for SoftmaxLastDim {
    fn name(&self) -> &'static str {
        "softmax-last-dim-differentiable"
    }

    fn cpu_fwd(
        &self,
        s: &candle_core::CpuStorage,
        l: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        let x = contiguous_f32(s, l, "softmax")?;
        let n = l.dims().last().copied().unwrap_or(1).max(1);
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(n)
            .zip(x.par_chunks(n))
            .for_each(|(yr, xr)| {
                let m = xr.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                if m == f32::NEG_INFINITY {
                    // A fully masked row: as the composed softmax, NaN.
                    yr.fill(f32::NAN);
                    return;
                }
                let mut sum = 0f32;
                for (o, &v) in yr.iter_mut().zip(xr) {
                    *o = (v - m).exp();
                    sum += *o;
                }
                let inv = 1.0 / sum;
                yr.iter_mut().for_each(|o| *o *= inv);
            });
        Ok((candle_core::CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let g = grad_res.contiguous()?;
        Ok(Some(res.apply_op2_no_bwd(&g, &SoftmaxLastDimBackward)?))
    }
}

/// `dx = y * (g - sum(g * y))` per row: the backward of [`SoftmaxLastDim`].
#[derive(Debug, Clone, Copy)]
struct SoftmaxLastDimBackward;

impl candle_core::CustomOp2 for SoftmaxLastDimBackward {
    fn name(&self) -> &'static str {
        "softmax-last-dim-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        let y = contiguous_f32(s1, l1, "softmax backward (output)")?;
        let g = contiguous_f32(s2, l2, "softmax backward (gradient)")?;
        if l1.dims() != l2.dims() {
            candle_core::bail!(
                "softmax backward: output {:?} and gradient {:?} differ in shape",
                l1.dims(),
                l2.dims()
            );
        }
        let n = l1.dims().last().copied().unwrap_or(1).max(1);
        let mut dx = vec![0f32; y.len()];
        dx.par_chunks_mut(n)
            .zip(y.par_chunks(n).zip(g.par_chunks(n)))
            .for_each(|(dr, (yr, gr))| {
                let dot: f32 = yr.iter().zip(gr).map(|(a, b)| a * b).sum();
                for ((d, &a), &b) in dr.iter_mut().zip(yr).zip(gr) {
                    *d = a * (b - dot);
                }
            });
        Ok((candle_core::CpuStorage::F32(dx), l1.shape().clone()))
    }
}

/// `rotate_half(x) = cat(-x[..., d/2:], x[..., :d/2])`.
pub fn rotate_half(x: &Tensor) -> Result<Tensor> {
    let d = x.dim(D::Minus1)?;
    let x1 = x.narrow(D::Minus1, 0, d / 2)?;
    let x2 = x.narrow(D::Minus1, d / 2, d - d / 2)?;
    Tensor::cat(&[&x2.neg()?, &x1], D::Minus1)
}

/// `x * cos + rotate_half(x) * sin` with `cos`/`sin` broadcastable to `x` (full head width).
pub fn apply_rotary(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    x.broadcast_mul(cos)? + rotate_half(x)?.broadcast_mul(sin)?
}

/// `silu(gate(x)) * up(x)`: in inference on CPU f32 as [`crate::kernels::swiglu_infer`], the
/// fused op or the composed ones on `project(gate)`, `project(up)` elsewhere (`E`: the
/// caller's error type, so that its projection needs no conversion).
pub fn swiglu<E: From<candle_core::Error>>(
    gate: &LoraLinear,
    up: &LoraLinear,
    x: &Tensor,
    mode: ForwardMode,
    project: impl Fn(&LoraLinear) -> std::result::Result<Tensor, E>,
) -> std::result::Result<Tensor, E> {
    if mode == ForwardMode::Inference && crate::fused::enabled(x) {
        if let Some(y) = crate::kernels::swiglu_infer(gate, up, x)? {
            return Ok(y);
        }
    }
    let (g, u) = (project(gate)?, project(up)?);
    Ok(if crate::fused::enabled(&g) {
        crate::fused::swiglu(&g, &u)?
    } else {
        (g.silu()? * u)?
    })
}

/// Applies a linear layer to `x` of shape `[..., in]` by flattening the leading dimensions into
/// one matrix (one gemm instead of a batched broadcast).
pub fn linear(lin: &LoraLinear, x: &Tensor) -> Result<Tensor> {
    flat_rows(x, |x2| lin.forward(x2))
}

/// [`linear`] in `mode`: a differentiable forward on CPU f32 runs the fused node
/// ([`LoraLinear::forward_fused`]). Not for layers whose weight is trainable (`lm_head` with
/// the FantasyVLN rows): the fused node gives the weight no gradient unless it carries a graph.
pub fn linear_in(lin: &LoraLinear, x: &Tensor, mode: ForwardMode) -> Result<Tensor> {
    if mode == ForwardMode::Differentiable && crate::fused::enabled(x) {
        // The fused node takes any leading dimensions: no reshape nodes around it.
        lin.forward_fused(x)
    } else {
        linear(lin, x)
    }
}

/// `f` on `x` with its leading dimensions flattened into rows, reshaped back after.
fn flat_rows(x: &Tensor, f: impl Fn(&Tensor) -> Result<Tensor>) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    if dims.len() <= 2 {
        return f(x);
    }
    let inner = *dims.last().unwrap();
    let rows: usize = dims[..dims.len() - 1].iter().product();
    let y = f(&x.reshape((rows, inner))?)?;
    let out = y.dim(1)?;
    let mut new_dims = dims[..dims.len() - 1].to_vec();
    new_dims.push(out);
    y.reshape(new_dims)
}

/// A float tensor that is `0` where `allowed` and `-inf` elsewhere, shape `[rows, cols]`, for the
/// causal mask of `rows` new queries after `past` cached positions.
pub fn causal_mask(
    rows: usize,
    past: usize,
    dtype: DType,
    device: &candle_core::Device,
) -> Result<Tensor> {
    let cols = past + rows;
    let mut m = vec![0f32; rows * cols];
    for i in 0..rows {
        for j in (past + i + 1)..cols {
            m[i * cols + j] = f32::NEG_INFINITY;
        }
    }
    Tensor::from_vec(m, (rows, cols), device)?.to_dtype(dtype)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::normal;
    use candle_core::{Device, Var};

    /// The fused differentiable softmax equals candle's composition in value and gradient,
    /// masked (-inf) entries included.
    #[test]
    fn fused_softmax_matches_the_composition_and_its_gradient() -> Result<()> {
        let dev = Device::Cpu;
        let x = normal(3.0, (2, 3, 5, 7), 1);
        let mask = causal_mask(5, 2, DType::F32, &dev)?.reshape((1, 1, 5, 7))?;
        let x = Var::from_tensor(&x.broadcast_add(&mask)?)?;
        // A fixed upstream gradient: d/dx sum(w * softmax(x)).
        let w = normal(1.0, (2, 3, 5, 7), 2);
        let grad_of = |y: Tensor| -> Result<Tensor> {
            let loss = (y * &w)?.sum_all()?;
            Ok(loss
                .backward()?
                .get(x.as_tensor())
                .cloned()
                .expect("gradient"))
        };
        let fused = softmax_last(x.as_tensor(), ForwardMode::Differentiable)?;
        let composed = candle_nn::ops::softmax(x.as_tensor(), D::Minus1)?;
        let diff = (&fused - &composed)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(diff < 1e-6, "values differ by {diff}");
        let (gf, gc) = (grad_of(fused)?, grad_of(composed)?);
        let gdiff = (&gf - &gc)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(gdiff < 1e-6, "gradients differ by {gdiff}");
        // Not trivially zero: the gradient carries signal.
        assert!(gc.abs()?.max_all()?.to_scalar::<f32>()? > 1e-3);
        Ok(())
    }
}
