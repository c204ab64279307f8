//! CPU f32 building blocks of the fused ops ([`crate::attention`], [`crate::fused`]) and of the
//! inference forward ([`linear_infer`], [`qkv_heads`]): a strided
//! matrix product over slices, the vectorised `exp` and reductions (from the `vecmath` crate),
//! and access to a tensor's f32 storage without a copy.

use candle_core::{CpuStorage, Layout, Result, Storage, Tensor};

pub(crate) use vecmath::{matmul, mul_a_b, mul_a_bt, mul_at_b};

/// The contiguous f32 slice of a CPU storage seen through `layout`, or an error naming `what`.
pub(crate) fn f32_slice<'a>(s: &'a CpuStorage, layout: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!(
            "{what}: expected f32, got {:?}",
            candle_core::backend::BackendStorage::dtype(s)
        );
    };
    match layout.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("{what}: expected a contiguous tensor"),
    }
}

/// Runs `f` on the f32 elements of a CPU tensor (made contiguous first if it is not), without
/// copying a contiguous one.
pub(crate) fn with_f32<R>(t: &Tensor, what: &str, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    let Storage::Cpu(cpu) = &*storage else {
        candle_core::bail!("{what}: expected a CPU tensor");
    };
    Ok(f(f32_slice(cpu, layout, what)?))
}

/// Runs `f` on the f32 elements of several CPU tensors at once (see [`with_f32`]).
pub(crate) fn with_f32s<const N: usize, R>(
    ts: [&Tensor; N],
    what: &str,
    f: impl FnOnce([&[f32]; N]) -> R,
) -> Result<R> {
    let cont = ts
        .iter()
        .map(|t| t.contiguous())
        .collect::<Result<Vec<_>>>()?;
    let guards: Vec<_> = cont.iter().map(|t| t.storage_and_layout()).collect();
    let mut slices: [&[f32]; N] = [&[]; N];
    for (slot, (storage, layout)) in slices.iter_mut().zip(&guards) {
        let Storage::Cpu(cpu) = &**storage else {
            candle_core::bail!("{what}: expected CPU tensors");
        };
        *slot = f32_slice(cpu, layout, what)?;
    }
    Ok(f(slices))
}

pub(crate) use vecmath::{exp_in_place, exp_shifted, exp_shifted_sum, max, sum};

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

pub(crate) use vecmath::SyncPtr;

/// The destination of `n` rows of `out` columns filled with `residual + bias` (either
/// optional): the initial value of a [`linear_rows`] product, each element written once (no
/// zeroing pass first). On one thread, as candle's element-wise ops that it replaces
/// (`runtime::tune`): a memory-bound pass split over the threads waits for a descheduled
/// one whenever the machine has other load.
fn init_rows(n: usize, out: usize, bias: Option<&[f32]>, residual: Option<&[f32]>) -> Vec<f32> {
    match (residual, bias) {
        (Some(r), None) => r.to_vec(),
        (Some(r), Some(b)) => {
            let mut v = Vec::with_capacity(n * out);
            for row in r.chunks(out) {
                v.extend(row.iter().zip(b).map(|(&rr, &bb)| rr + bb));
            }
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
    Ok(match linear_vec(lin, x, residual)? {
        Some((y, shape)) => Some(Tensor::from_vec(y, shape, x.device())?),
        None => None,
    })
}

/// `silu(x Gᵀ) * (x Uᵀ)` for the gate and up layers of a SwiGLU MLP in inference on CPU f32
/// (see [`linear_infer`]), the product computed into the gate's buffer: the same arithmetic
/// per element as [`crate::fused::swiglu`] on the two layers' outputs, without its zeroed
/// output buffer. `None` where [`linear_infer`] does not apply.
pub fn swiglu_infer(
    gate: &crate::lora::LoraLinear,
    up: &crate::lora::LoraLinear,
    x: &Tensor,
) -> Result<Option<Tensor>> {
    use rayon::prelude::*;
    let Some((mut g, shape)) = linear_vec(gate, x, None)? else {
        return Ok(None);
    };
    let Some((u, ushape)) = linear_vec(up, x, None)? else {
        return Ok(None);
    };
    if shape != ushape {
        candle_core::bail!("swiglu: gate {shape:?} and up {ushape:?} differ");
    }
    // The chunking of the fused op, so that the vectorised `exp` sees the same runs.
    const CHUNK: usize = 1 << 14;
    g.par_chunks_mut(CHUNK)
        .zip(u.par_chunks(CHUNK))
        .for_each(|(gc, uc)| {
            let mut sig: Vec<f32> = gc.iter().map(|&v| -v).collect();
            exp_in_place(&mut sig);
            for ((o, &e), &uu) in gc.iter_mut().zip(&sig).zip(uc) {
                let s = 1.0 / (1.0 + e);
                *o = s * (*o * uu);
            }
        });
    Ok(Some(Tensor::from_vec(g, shape, x.device())?))
}

/// [`linear_infer`]'s result as its elements and shape.
fn linear_vec(
    lin: &crate::lora::LoraLinear,
    x: &Tensor,
    residual: Option<&Tensor>,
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
        let mut dst = match &lin.bias {
            Some(b) => with_f32(b, "linear bias", |bs| init(Some(bs)))??,
            None => init(None)?,
        };
        with_f32(&lin.weight, "linear weight", |ws| {
            linear_rows(xs, ws, (n, out, inp), &mut dst, parallel)
        })?;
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

/// The vision attention's input split, inference only: `qkv` `(seq, 3 * heads * d)` (rows
/// `[q | k | v]`) into `q`, `k` with the rotary embedding of `cos`, `sin` `(seq, d)` applied
/// and `v`, each `(1, heads, seq, d)` contiguous. The same arithmetic per element as
/// [`crate::fused::rope_heads`] and [`crate::fused::split_heads`] on the narrowed parts, in
/// one pass over `qkv` with no copy of the parts or the tables.
pub fn qkv_heads(qkv: &Tensor, heads: usize, cos: &Tensor, sin: &Tensor) -> Result<[Tensor; 3]> {
    use rayon::prelude::*;
    let (seq, w) = qkv.dims2()?;
    if heads == 0 || !w.is_multiple_of(3 * heads) {
        candle_core::bail!("qkv_heads: {w} columns do not split into 3 x {heads} heads");
    }
    let d = w / (3 * heads);
    if !d.is_multiple_of(2) || cos.elem_count() != seq * d || sin.elem_count() != seq * d {
        candle_core::bail!(
            "qkv_heads: tables {:?} / {:?} for {seq} rows of head width {d}",
            cos.dims(),
            sin.dims()
        );
    }
    let hid = heads * d;
    let parts = with_f32s([qkv, cos, sin], "qkv_heads", |[x, c, s]| {
        let mut outs = [
            vec![0f32; seq * hid],
            vec![0f32; seq * hid],
            vec![0f32; seq * hid],
        ];
        let blocks: Vec<(usize, usize, &mut [f32])> = outs
            .iter_mut()
            .enumerate()
            .flat_map(|(part, o)| {
                o.chunks_mut(seq * d)
                    .enumerate()
                    .map(move |(h, blk)| (part, h, blk))
            })
            .collect();
        let half = d / 2;
        blocks.into_par_iter().for_each(|(part, h, blk)| {
            let col = part * hid + h * d;
            for (t, y) in blk.chunks_mut(d).enumerate() {
                let xr = &x[t * w + col..t * w + col + d];
                if part == 2 {
                    y.copy_from_slice(xr);
                    continue;
                }
                let (cr, sr) = (&c[t * d..(t + 1) * d], &s[t * d..(t + 1) * d]);
                for j in 0..half {
                    let (x1, x2) = (xr[j], xr[j + half]);
                    y[j] = x1 * cr[j] - x2 * sr[j];
                    y[j + half] = x2 * cr[j + half] + x1 * sr[j + half];
                }
            }
        });
        outs
    })?;
    let dev = qkv.device();
    let [q, k, v] = parts;
    Ok([
        Tensor::from_vec(q, (1, heads, seq, d), dev)?,
        Tensor::from_vec(k, (1, heads, seq, d), dev)?,
        Tensor::from_vec(v, (1, heads, seq, d), dev)?,
    ])
}
