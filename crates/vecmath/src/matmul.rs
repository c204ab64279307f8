//! Matrix products on strided slice views (the `gemm` crate): into a given buffer or a
//! new row-major matrix.

/// `dst (m x n) = [dst +] beta * lhs (m x k) · rhs (k x n)` on row-major-or-transposed views:
/// element `(i, j)` of a matrix `x` with strides `(rs, cs)` is `x[i * rs + j * cs]`. `parallel`
/// lets gemm use rayon's threads (for the large products of a layer; tile-level callers that
/// parallelise themselves pass `false`).
#[allow(clippy::too_many_arguments)]
pub fn matmul(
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
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                dst[i * dst_rs..i * dst_rs + n].fill(0.0);
            }
        }
        return;
    }
    // The view must lie inside its slice: this keeps the unchecked kernel below sound.
    assert!(view_end(dst_rs, 1, m, n) <= dst.len());
    // SAFETY: `dst` is borrowed mutably (no alias of the inputs) and holds the whole view.
    unsafe {
        gemm_into(
            (m, n, k),
            dst.as_mut_ptr(),
            dst_rs,
            accumulate,
            (lhs, (lhs_rs, lhs_cs)),
            (rhs, (rhs_rs, rhs_cs)),
            beta,
            parallel,
        )
    }
}

/// One past the last index of an `r x c` view with strides `(rs, cs)` (`r, c > 0`).
fn view_end(rs: usize, cs: usize, r: usize, c: usize) -> usize {
    (r - 1) * rs + (c - 1) * cs + 1
}

/// The kernel call behind [`matmul`] and [`new_product`], for `m, n, k > 0`: checks that the
/// operand views lie inside their slices and picks the parallelism.
///
/// # Safety
/// `dst` must be valid for writes over the `m x n` view of row stride `dst_rs` and must not
/// alias the operands; with `accumulate` it must also be initialised (without it gemm only
/// writes it, so it may be uninitialised memory).
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_into(
    (m, n, k): (usize, usize, usize),
    dst: *mut f32,
    dst_rs: usize,
    accumulate: bool,
    (lhs, (lhs_rs, lhs_cs)): (&[f32], (usize, usize)),
    (rhs, (rhs_rs, rhs_cs)): (&[f32], (usize, usize)),
    beta: f32,
    parallel: bool,
) {
    assert!(view_end(lhs_rs, lhs_cs, m, k) <= lhs.len());
    assert!(view_end(rhs_rs, rhs_cs, k, n) <= rhs.len());
    let threads = rayon::current_num_threads();
    // Below about 2^18 multiply-adds a product is done before the threads would have started.
    let parallelism = if parallel && threads > 1 && m * n * k >= 1 << 18 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the operand views lie inside their slices (checked above); `dst` is the
    // caller's to vouch for.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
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

/// The `(m, n, k)` of a product: `m x k` times `k x n`.
pub type Dims = (usize, usize, usize);

/// A new row-major `m x n` matrix `beta · A Bᵀ`, for row-major `A` (`m x k`) and `B` (`n x k`):
/// the kernels' scores and projections (`Q Kᵀ`, `x Wᵀ`) without spelling out strides.
#[inline]
pub fn mul_a_bt(a: &[f32], b: &[f32], dims: Dims, beta: f32, parallel: bool) -> Vec<f32> {
    new_product(dims, (a, (dims.2, 1)), (b, (1, dims.2)), beta, parallel)
}

/// A new row-major `m x n` matrix `beta · A B`, for row-major `A` (`m x k`) and `B` (`k x n`).
#[inline]
pub fn mul_a_b(a: &[f32], b: &[f32], dims: Dims, beta: f32, parallel: bool) -> Vec<f32> {
    new_product(dims, (a, (dims.2, 1)), (b, (dims.1, 1)), beta, parallel)
}

/// A new row-major `m x n` matrix `beta · Aᵀ B`, for row-major `A` (`k x m`) and `B` (`k x n`):
/// the weight gradients (`gᵀ x`).
#[inline]
pub fn mul_at_b(a: &[f32], b: &[f32], dims: Dims, beta: f32, parallel: bool) -> Vec<f32> {
    new_product(dims, (a, (1, dims.0)), (b, (dims.1, 1)), beta, parallel)
}

/// [`matmul`] into a new row-major `m x n` matrix; operands are a slice and its
/// `(row, column)` strides. The matrix is not zero-filled first: gemm writes every element
/// without reading it (a memset pass saved on every product of a step).
#[inline]
fn new_product(
    dims: Dims,
    lhs: (&[f32], (usize, usize)),
    rhs: (&[f32], (usize, usize)),
    beta: f32,
    parallel: bool,
) -> Vec<f32> {
    let (m, n, k) = dims;
    if m == 0 || n == 0 || k == 0 {
        return vec![0f32; m * n];
    }
    let mut dst: Vec<f32> = Vec::with_capacity(m * n);
    // SAFETY: the allocation holds the whole `m x n` view; without `accumulate` gemm writes
    // every element of it and reads none, so all `m * n` are initialised after the call.
    unsafe {
        gemm_into(dims, dst.as_mut_ptr(), n, false, lhs, rhs, beta, parallel);
        dst.set_len(m * n);
    }
    dst
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The row-major helpers against a naive product of the transposed operands.
    #[test]
    fn row_major_helpers_match_a_naive_product() {
        let (m, n, k) = (3usize, 4usize, 5usize);
        let val = |i: usize| ((i * 29 % 17) as f32 - 8.0) * 0.25;
        // x (r x c) row-major; `at(x, c, i, j)` is element (i, j).
        let at = |x: &[f32], c: usize, i: usize, j: usize| x[i * c + j];
        let a: Vec<f32> = (0..m * k).map(val).collect(); // m x k
        let bt: Vec<f32> = (0..n * k).map(|i| val(i + 7)).collect(); // n x k
        let b: Vec<f32> = (0..k * n).map(|i| val(i + 3)).collect(); // k x n
        let at_: Vec<f32> = (0..k * m).map(|i| val(i + 11)).collect(); // k x m
        let naive = |f: &dyn Fn(usize, usize, usize) -> f32| -> Vec<f32> {
            (0..m * n)
                .map(|ij| 0.5 * (0..k).map(|c| f(ij / n, ij % n, c)).sum::<f32>())
                .collect()
        };
        let cases: [(&str, Vec<f32>, Vec<f32>); 3] = [
            (
                "A Bᵀ",
                mul_a_bt(&a, &bt, (m, n, k), 0.5, false),
                naive(&|i, j, c| at(&a, k, i, c) * at(&bt, k, j, c)),
            ),
            (
                "A B",
                mul_a_b(&a, &b, (m, n, k), 0.5, false),
                naive(&|i, j, c| at(&a, k, i, c) * at(&b, n, c, j)),
            ),
            (
                "Aᵀ B",
                mul_at_b(&at_, &b, (m, n, k), 0.5, false),
                naive(&|i, j, c| at(&at_, m, c, i) * at(&b, n, c, j)),
            ),
        ];
        for (name, got, want) in cases {
            assert_eq!(got.len(), m * n, "{name}: size");
            for (g, w) in got.iter().zip(&want) {
                assert!((g - w).abs() <= 1e-5, "{name}: {g} vs {w}");
            }
        }
    }

    /// The new-matrix products leave their output unfilled before gemm writes it: run them on
    /// memory that just held NaN (freed right before, so the allocator hands it back), over
    /// several k blocks and with the threads on, and compare with a naive product.
    #[test]
    fn new_products_write_every_element_of_unfilled_memory() {
        let (m, n, k) = (67usize, 130usize, 600usize);
        let val = |i: usize| ((i * 31 % 23) as f32 - 11.0) * 0.05;
        let a: Vec<f32> = (0..m * k).map(val).collect(); // m x k
        let bt: Vec<f32> = (0..n * k).map(|i| val(i + 5)).collect(); // n x k
        for parallel in [false, true] {
            drop(std::hint::black_box(vec![f32::NAN; m * n]));
            let got = mul_a_bt(&a, &bt, (m, n, k), 1.0, parallel);
            for (ij, g) in got.iter().enumerate() {
                let (i, j) = (ij / n, ij % n);
                let want: f64 = (0..k)
                    .map(|c| a[i * k + c] as f64 * bt[j * k + c] as f64)
                    .sum();
                assert!(
                    (*g as f64 - want).abs() <= 1e-3,
                    "({i}, {j}): {g} vs {want}"
                );
            }
        }
    }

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
