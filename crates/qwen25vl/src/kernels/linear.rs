//! The inference forward of a linear layer on CPU f32: the bias and residual as the product's
//! initial value, the LoRA adapter accumulated into it, few-row products split by columns.

use super::{matmul, mul_a_bt, with_f32, with_f32s, SyncPtr};
use candle_core::{Result, Tensor};

/// Columns per rayon task of a one-row product ([`linear_rows`] with few rows): a decode
/// step's products are matrix-vector ones, memory-bound, that gemm runs on one thread.
const GEMV_COLS_PER_TASK: usize = 2048;

/// Rows below which [`linear_rows`] splits the columns over the threads instead of letting
/// gemm split the rows.
const GEMV_ROWS: usize = 8;

/// `dst (n x out) += x (n x inp) · Wᵀ` for a row-major `w` `[out, inp]`; `dst` holds the
/// initial value (bias rows, a residual plus bias, ...) on entry, so that no separate pass
/// adds it. `parallel`: use rayon's threads (over gemm's row blocks, or over column blocks
/// for products of a few rows, which gemm would run as one-thread matrix-vector products).
pub(crate) fn linear_rows(
    x: &[f32],
    w: &[f32],
    (n, out, inp): (usize, usize, usize),
    dst: &mut [f32],
    parallel: bool,
) {
    use rayon::prelude::*;
    debug_assert_eq!(x.len(), n * inp);
    debug_assert_eq!(w.len(), out * inp);
    debug_assert_eq!(dst.len(), n * out);
    if parallel && n < GEMV_ROWS && out > GEMV_COLS_PER_TASK && rayon::current_num_threads() > 1 {
        // Column blocks: block c computes dst[:, c0..c1] from rows c0..c1 of W. Each output
        // element is still one dot product over the whole `inp`, as gemm computes it.
        let blocks = out.div_ceil(GEMV_COLS_PER_TASK);
        let dptr = SyncPtr(dst.as_mut_ptr());
        (0..blocks).into_par_iter().for_each(|c| {
            let c0 = c * GEMV_COLS_PER_TASK;
            let nc = GEMV_COLS_PER_TASK.min(out - c0);
            // SAFETY: block c writes only columns c0..c0+nc of every row (disjoint across
            // tasks); the view's last element is inside `dst`.
            let d =
                unsafe { std::slice::from_raw_parts_mut(dptr.get().add(c0), (n - 1) * out + nc) };
            matmul(
                (n, nc, inp),
                d,
                out,
                true,
                x,
                (inp, 1),
                &w[c0 * inp..(c0 + nc) * inp],
                (1, inp),
                1.0,
                false,
            );
        });
        return;
    }
    matmul(
        (n, out, inp),
        dst,
        out,
        true,
        x,
        (inp, 1),
        w,
        (1, inp),
        1.0,
        parallel,
    );
}

/// The destination of `n` rows of `out` columns filled with `residual + bias` (either
/// optional): the initial value of a [`linear_rows`] product, each element written once (no
/// zeroing pass first). On one thread, as candle's element-wise ops that it replaces
/// (`runtime::tune`): a memory-bound pass split over the threads waits for a descheduled
/// one whenever the machine has other load.
fn init_rows(n: usize, out: usize, bias: Option<&[f32]>, residual: Option<&[f32]>) -> Vec<f32> {
    match (residual, bias) {
        (Some(r), None) => r.to_vec(),
        (Some(r), Some(b)) => {
            assert!(
                r.len() == n * out && b.len() == out,
                "init_rows: shapes differ"
            );
            let mut v: Vec<f32> = Vec::with_capacity(n * out);
            for (dst, row) in v.spare_capacity_mut()[..n * out]
                .chunks_mut(out)
                .zip(r.chunks(out))
            {
                vecmath::add_row_into(row, b, dst);
            }
            // SAFETY: the loop wrote all `n` rows of `out` elements (`r` holds `n * out`).
            unsafe { v.set_len(n * out) };
            v
        }
        (None, Some(b)) => {
            let mut v = Vec::with_capacity(n * out);
            for _ in 0..n {
                v.extend_from_slice(b);
            }
            v
        }
        (None, None) => vec![0f32; n * out],
    }
}

/// The inference forward of a linear layer on CPU f32, `x` `[..., in]` to `[..., out]`,
/// optionally with `residual` (`[..., out]`) added: `residual + x Wᵀ + b (+ s (x Aᵀ) Bᵀ)`.
/// The bias and residual are the product's initial value and the adapter's low-rank
/// product accumulates into it, so no pass adds them and no zeroed buffer is written first.
/// `None` where it does not apply (not CPU f32, an adapter with dropout in training mode);
/// the caller then runs the composed ops. No gradient flows through the result.
pub fn linear_infer(
    lin: &crate::lora::LoraLinear,
    x: &Tensor,
    residual: Option<&Tensor>,
) -> Result<Option<Tensor>> {
    Ok(match linear_vec(lin, x, residual, true)? {
        Some((y, shape)) => Some(Tensor::from_vec(y, shape, x.device())?),
        None => None,
    })
}

/// [`linear_infer`] without the layer's bias, `x Wᵀ (+ s (x Aᵀ) Bᵀ)`, for a caller that adds
/// the bias in a pass of its own over the product (so the product's destination is not
/// filled with it first). `None` where [`linear_infer`] does not apply.
pub fn linear_infer_unbiased(lin: &crate::lora::LoraLinear, x: &Tensor) -> Result<Option<Tensor>> {
    Ok(match linear_vec(lin, x, None, false)? {
        Some((y, shape)) => Some(Tensor::from_vec(y, shape, x.device())?),
        None => None,
    })
}

/// [`linear_infer`]'s result as its elements and shape; `with_bias: false` leaves the bias
/// out (the caller adds it).
pub(super) fn linear_vec(
    lin: &crate::lora::LoraLinear,
    x: &Tensor,
    residual: Option<&Tensor>,
    with_bias: bool,
) -> Result<Option<(Vec<f32>, Vec<usize>)>> {
    let is_f32 = |t: &Tensor| t.device().is_cpu() && t.dtype() == candle_core::DType::F32;
    if !is_f32(x) || !is_f32(&lin.weight) || residual.is_some_and(|r| !is_f32(r)) {
        return Ok(None);
    }
    let adapter = match &lin.adapter {
        Some(ad) if !ad.merged => {
            if ad.training && ad.dropout > 0.0 {
                return Ok(None);
            }
            Some(ad)
        }
        _ => None,
    };
    let (out, inp) = lin.weight.dims2()?;
    let dims = x.dims();
    if dims.last() != Some(&inp) {
        candle_core::bail!("linear: input {dims:?} for a layer of {inp} inputs");
    }
    let n = x.elem_count() / inp.max(1);
    let mut od = dims.to_vec();
    *od.last_mut().expect("checked above") = out;
    if let Some(r) = residual {
        if r.dims() != od.as_slice() {
            candle_core::bail!("linear: residual {:?} for an output {od:?}", r.dims());
        }
    }
    let x = x.contiguous()?;
    // Inside a rayon task the product runs on the task's thread: the other threads have tasks
    // of their own.
    let parallel = rayon::current_thread_index().is_none();
    let y = with_f32(&x, "linear input", |xs| -> Result<Vec<f32>> {
        let init = |b: Option<&[f32]>| -> Result<Vec<f32>> {
            match residual {
                Some(r) => with_f32(r, "linear residual", |rs| init_rows(n, out, b, Some(rs))),
                None => Ok(init_rows(n, out, b, None)),
            }
        };
        let bias = lin.bias.as_ref().filter(|_| with_bias);
        let mut dst = match bias {
            // Nothing to start from: gemm writes the product into unfilled memory (no
            // zeroing pass), except for the few rows of the column-split path.
            None if residual.is_none() && n >= GEMV_ROWS => {
                with_f32(&lin.weight, "linear weight", |ws| {
                    mul_a_bt(xs, ws, (n, out, inp), 1.0, parallel)
                })?
            }
            Some(b) => product_onto(xs, &lin.weight, (n, out, inp), parallel, || {
                with_f32(b, "linear bias", |bs| init(Some(bs)))?
            })?,
            None => product_onto(xs, &lin.weight, (n, out, inp), parallel, || init(None))?,
        };
        if let Some(ad) = adapter {
            let (a, b) = (ad.a.as_tensor(), ad.b.as_tensor());
            let r = a.dim(0)?;
            with_f32s([a, b], "LoRA factors", |[a, b]| {
                let low = mul_a_bt(xs, a, (n, r, inp), 1.0, parallel);
                matmul(
                    (n, out, r),
                    &mut dst,
                    out,
                    true,
                    &low,
                    (r, 1),
                    b,
                    (1, r),
                    ad.scale as f32,
                    parallel,
                );
            })?;
        }
        Ok(dst)
    })??;
    Ok(Some((y, od)))
}

/// `init() + x Wᵀ`: the destination `init` builds (bias rows, a residual, zeros) with the
/// product of `x` and the row-major weight `w` accumulated into it ([`linear_rows`]).
fn product_onto(
    xs: &[f32],
    w: &Tensor,
    dims: (usize, usize, usize),
    parallel: bool,
    init: impl FnOnce() -> Result<Vec<f32>>,
) -> Result<Vec<f32>> {
    let mut dst = init()?;
    with_f32(w, "linear weight", |ws| {
        linear_rows(xs, ws, dims, &mut dst, parallel)
    })?;
    Ok(dst)
}

/// `residual + lin(x)` (or `lin(x)`): in inference on CPU f32 as [`linear_infer`], otherwise
/// `fallback` (the caller's composed or differentiable forward of `lin` on `x`) plus the
/// residual.
pub(crate) fn linear_residual(
    lin: &crate::lora::LoraLinear,
    x: &Tensor,
    residual: Option<&Tensor>,
    mode: crate::ops::ForwardMode,
    fallback: impl FnOnce() -> Result<Tensor>,
) -> Result<Tensor> {
    if mode == crate::ops::ForwardMode::Inference && crate::fused::enabled(x) {
        if let Some(y) = linear_infer(lin, x, residual)? {
            return Ok(y);
        }
    }
    let y = fallback()?;
    match residual {
        Some(r) => r + y,
        None => Ok(y),
    }
}
