//! CPU f32 building blocks of the fused ops ([`crate::attention`], [`crate::fused`]): a strided
//! matrix product over slices, the vectorised `exp` and reductions (from the `vecmath` crate),
//! and access to a tensor's f32 storage without a copy.

use candle_core::{CpuStorage, Layout, Result, Storage, Tensor};

/// `dst (m x n) = [dst +] beta * lhs (m x k) · rhs (k x n)` on row-major-or-transposed views:
/// element `(i, j)` of a matrix `x` with strides `(rs, cs)` is `x[i * rs + j * cs]`. `parallel`
/// lets gemm use rayon's threads (for the large products of a layer; tile-level callers that
/// parallelise themselves pass `false`).
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul(
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    dst_rs: usize,
    accumulate: bool,
    lhs: &[f32],
    (lhs_rs, lhs_cs): (usize, usize),
    rhs: &[f32],
    (rhs_rs, rhs_cs): (usize, usize),
    beta: f32,
    parallel: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    let last = |rs: usize, cs: usize, r: usize, c: usize| (r - 1) * rs + (c - 1) * cs;
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                dst[i * dst_rs..i * dst_rs + n].fill(0.0);
            }
        }
        return;
    }
    // The views must lie inside their slices: this keeps the unchecked kernel below sound.
    assert!(last(dst_rs, 1, m, n) < dst.len());
    assert!(last(lhs_rs, lhs_cs, m, k) < lhs.len());
    assert!(last(rhs_rs, rhs_cs, k, n) < rhs.len());
    let threads = rayon::current_num_threads();
    // Below about 2^18 multiply-adds a product is done before the threads would have started.
    let parallelism = if parallel && threads > 1 && m * n * k >= 1 << 18 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: every index the kernel touches is inside the slices (checked above), and `dst`
    // is borrowed mutably and does not alias the inputs.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            lhs.as_ptr(),
            lhs_cs as isize,
            lhs_rs as isize,
            rhs.as_ptr(),
            rhs_cs as isize,
            rhs_rs as isize,
            1.0,
            beta,
            false,
            false,
            false,
            parallelism,
        )
    }
}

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

pub use vecmath::{exp_in_place, exp_shifted, exp_shifted_sum, max, sum};

#[cfg(test)]
mod tests {
    use super::*;

    /// The strided product against a naive triple loop, with transposed operands, `beta` and
    /// accumulation.
    #[test]
    fn matmul_matches_a_naive_product() {
        let (m, n, k) = (5, 7, 3);
        let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.71).cos()).collect();
        // lhs row-major (k, 1); rhs given transposed: element (c, j) at b[j * k + c].
        let mut dst = vec![1f32; m * n];
        matmul(
            (m, n, k),
            &mut dst,
            n,
            true,
            &a,
            (k, 1),
            &b,
            (1, k),
            0.5,
            true,
        );
        for i in 0..m {
            for j in 0..n {
                let want: f32 =
                    1.0 + 0.5 * (0..k).map(|c| a[i * k + c] * b[j * k + c]).sum::<f32>();
                assert!((dst[i * n + j] - want).abs() < 1e-5);
            }
        }
    }
}
