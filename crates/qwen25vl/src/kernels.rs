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

/// `silu(x Gᵀ + bg) * (x Uᵀ + bu)` for the gate and up layers of a SwiGLU MLP in inference on
/// CPU f32 (see [`linear_infer`]): both products written without a filled destination, then
/// one pass that adds the biases and computes the product into the gate's buffer, with no
/// buffer for the sigmoid. The same arithmetic per element as [`crate::fused::swiglu`] on
/// the two layers' outputs. `None` where [`linear_infer`] does not apply.
pub fn swiglu_infer(
    gate: &crate::lora::LoraLinear,
    up: &crate::lora::LoraLinear,
    x: &Tensor,
) -> Result<Option<Tensor>> {
    use rayon::prelude::*;
    let Some((mut g, shape)) = linear_vec(gate, x, None, false)? else {
        return Ok(None);
    };
    let Some((u, ushape)) = linear_vec(up, x, None, false)? else {
        return Ok(None);
    };
    if shape != ushape {
        candle_core::bail!("swiglu: gate {shape:?} and up {ushape:?} differ");
    }
    let width = *shape.last().expect("a linear output has a last dimension");
    let biases = swiglu_biases(gate, up, width)?;
    // Whole rows per task (the biases repeat per row), about 2^14 elements each.
    let rows = (1usize << 14).div_ceil(width.max(1)).max(1);
    g.par_chunks_mut(rows * width)
        .zip(u.par_chunks(rows * width))
        .for_each(|(gc, uc)| match &biases {
            Some((bg, bu)) => {
                for (gr, ur) in gc.chunks_mut(width).zip(uc.chunks(width)) {
                    vecmath::swiglu_bias_in_place(gr, ur, bg, bu);
                }
            }
            None => vecmath::swiglu_in_place(gc, uc),
        });
    Ok(Some(Tensor::from_vec(g, shape, x.device())?))
}

/// The gate's and up's biases as host rows of `width` (a missing one as zeros), or `None`
/// when neither layer has one.
fn swiglu_biases(
    gate: &crate::lora::LoraLinear,
    up: &crate::lora::LoraLinear,
    width: usize,
) -> Result<Option<(Vec<f32>, Vec<f32>)>> {
    if gate.bias.is_none() && up.bias.is_none() {
        return Ok(None);
    }
    let host = |b: &Option<Tensor>| -> Result<Vec<f32>> {
        match b {
            Some(b) if b.elem_count() == width => with_f32(b, "swiglu bias", |s| s.to_vec()),
            Some(b) => candle_core::bail!("swiglu: bias {:?} for {width} outputs", b.dims()),
            None => Ok(vec![0f32; width]),
        }
    };
    Ok(Some((host(&gate.bias)?, host(&up.bias)?)))
}

/// [`linear_infer`]'s result as its elements and shape; `with_bias: false` leaves the bias
/// out (the caller adds it).
fn linear_vec(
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

/// The vision attention's input split, inference only: `qkv` `(seq, 3 * heads * d)` (rows
/// `[q | k | v]`) into `q`, `k` with the rotary embedding of `cos`, `sin` `(seq, d)` applied
/// and `v`, each `(1, heads, seq, d)` contiguous. The same arithmetic per element as
/// [`crate::fused::rope_heads`] and [`crate::fused::split_heads`] on the narrowed parts, in
/// one pass over `qkv` with no copy of the parts or the tables.
pub fn qkv_heads(qkv: &Tensor, heads: usize, cos: &Tensor, sin: &Tensor) -> Result<[Tensor; 3]> {
    qkv_heads_biased(qkv, None, heads, cos, sin)
}

/// [`qkv_heads`] of `qkv + bias` (`bias` `(3 * heads * d)`, added to each row before the
/// rotation, as a product whose destination started as the bias rounds it): the product of
/// [`linear_infer_unbiased`] and its layer's bias in one pass.
pub fn qkv_heads_biased(
    qkv: &Tensor,
    bias: Option<&Tensor>,
    heads: usize,
    cos: &Tensor,
    sin: &Tensor,
) -> Result<[Tensor; 3]> {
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
    let bias = host_bias(bias, w, "qkv_heads")?;
    let hid = heads * d;
    let parts = with_f32s([qkv, cos, sin], "qkv_heads", |[x, c, s]| {
        let part = |i: usize, rot: Option<(&[f32], &[f32])>| {
            let b = bias.as_deref().map(|b| &b[i * hid..(i + 1) * hid]);
            let src = HeadRows {
                rows: x,
                width: w,
                col: i * hid,
            };
            heads_from_rows(&src, b, (1, seq, heads, d), rot)
        };
        [part(0, Some((c, s))), part(1, Some((c, s))), part(2, None)]
    })?;
    let dev = qkv.device();
    let [q, k, v] = parts;
    Ok([
        Tensor::from_vec(q, (1, heads, seq, d), dev)?,
        Tensor::from_vec(k, (1, heads, seq, d), dev)?,
        Tensor::from_vec(v, (1, heads, seq, d), dev)?,
    ])
}

/// The heads `(B, heads, L, D)` of a projection's rows `x + bias` (`x` `(B, L, heads * D)`),
/// rotated by full-width tables `cos`, `sin` `(B, L, D)` when given, inference only: the
/// same arithmetic per element as [`crate::fused::rope_heads`] (or
/// [`crate::fused::split_heads`] without tables) on the biased rows, in one pass with no
/// zeroed output and no copy of the tables.
pub fn heads_infer(
    x: &Tensor,
    bias: Option<&Tensor>,
    heads: usize,
    rot: Option<(&Tensor, &Tensor)>,
) -> Result<Tensor> {
    let (b, l, w) = x.dims3()?;
    if heads == 0 || !w.is_multiple_of(heads) {
        candle_core::bail!("heads_infer: {w} columns do not split into {heads} heads");
    }
    let d = w / heads;
    if let Some((c, s)) = rot {
        if !d.is_multiple_of(2) || c.elem_count() != b * l * d || s.elem_count() != b * l * d {
            candle_core::bail!(
                "heads_infer: tables {:?} / {:?} for {b} x {l} rows of head width {d}",
                c.dims(),
                s.dims()
            );
        }
    }
    let bias = host_bias(bias, w, "heads_infer")?;
    let y = with_f32(x, "heads_infer", |xs| -> Result<Vec<f32>> {
        let src = HeadRows {
            rows: xs,
            width: w,
            col: 0,
        };
        Ok(match rot {
            Some((c, s)) => with_f32s([c, s], "heads_infer tables", |[c, s]| {
                heads_from_rows(&src, bias.as_deref(), (b, l, heads, d), Some((c, s)))
            })?,
            None => heads_from_rows(&src, bias.as_deref(), (b, l, heads, d), None),
        })
    })??;
    Tensor::from_vec(y, (b, heads, l, d), x.device())
}

/// A bias of `width` elements on the host, or an error naming `what`.
fn host_bias(bias: Option<&Tensor>, width: usize, what: &str) -> Result<Option<Vec<f32>>> {
    match bias {
        Some(b) if b.elem_count() == width => Ok(Some(with_f32(b, what, |s| s.to_vec())?)),
        Some(b) => candle_core::bail!("{what}: bias {:?} for {width} columns", b.dims()),
        None => Ok(None),
    }
}

/// Rows of `width` elements whose columns `col..` hold the heads that [`heads_from_rows`]
/// reads.
struct HeadRows<'a> {
    rows: &'a [f32],
    width: usize,
    col: usize,
}

/// The heads `(B, heads, L, D)` of `src` plus `bias` (`heads * D`), rotated by `rot` (`cos`,
/// `sin` `(B, L, D)`) when given: one task per (item, head) block, each written in full
/// straight into unfilled memory.
fn heads_from_rows(
    src: &HeadRows,
    bias: Option<&[f32]>,
    (b, l, heads, d): (usize, usize, usize, usize),
    rot: Option<(&[f32], &[f32])>,
) -> Vec<f32> {
    use rayon::prelude::*;
    let len = b * heads * l * d;
    let mut out: Vec<f32> = Vec::with_capacity(len);
    out.spare_capacity_mut()[..len]
        .par_chunks_mut(l * d)
        .enumerate()
        .for_each(|(bh, blk)| {
            let (bi, h) = (bh / heads, bh % heads);
            let col = src.col + h * d;
            let bias = bias.map_or(&[][..], |v| &v[h * d..(h + 1) * d]);
            for (t, y) in blk.chunks_mut(d).enumerate() {
                let at = (bi * l + t) * src.width + col;
                let xr = &src.rows[at..at + d];
                match rot {
                    Some((c, s)) => {
                        let p = (bi * l + t) * d;
                        vecmath::rope_row_into(xr, bias, &c[p..p + d], &s[p..p + d], y);
                    }
                    None => vecmath::add_row_into(xr, bias, y),
                }
            }
        });
    // SAFETY: the blocks above cover all `len` elements, each block (`l` rows of `d`) written
    // in full by its task.
    unsafe { out.set_len(len) };
    out
}
