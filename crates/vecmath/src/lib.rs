//! Vectorised f32 math over slices, shared by the model's fused ops and the VAR tokenizer's
//! kernels: a branch-free `exp` (Cephes' polynomial), SiLU, sums and maxima over 16 lanes,
//! compiled for AVX-512F or AVX2 where the CPU has them, and a strided matrix product (the
//! `gemm` crate on slices). The same bits on every x86-64 CPU: the
//! order of the additions is the code's and no fused multiply-adds are formed.

use std::mem::MaybeUninit;

/// Below this, `exp` returns 0 (`e^x` underflows f32).
const EXP_LO: f32 = -87.336_55;
/// Above this, `exp` returns infinity.
const EXP_HI: f32 = 88.722_83;

/// `e^x` by range reduction to `[-ln2/2, ln2/2]` and Cephes' degree-6 polynomial (about 1 ulp,
/// as libm's `expf`), written without branches so that loops over slices vectorise. NaN stays
/// NaN, `-inf` gives 0.
#[inline(always)]
fn exp_one(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5 * 2^23: adding and subtracting it rounds to the nearest integer.
    const ROUND: f32 = 12_582_912.0;
    let xc = x.clamp(EXP_LO, EXP_HI);
    let t = xc * LOG2E + ROUND;
    let n = t - ROUND;
    // The integer n read from t's low mantissa bits (`as i32` would not vectorise).
    let ni = (t.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let r = xc - n * LN2_HI - n * LN2_LO;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 0.166_666_65)
        * r
        + 0.5;
    let p = p * (r * r) + r + 1.0;
    // 2^n in two halves, so that n = 128 (x near EXP_HI) overflows to infinity correctly.
    let h = ni >> 1;
    let s1 = f32::from_bits(((h + 127) as u32) << 23);
    let s2 = f32::from_bits((((ni - h) + 127) as u32) << 23);
    let y = p * s1 * s2;
    let y = if x < EXP_LO { 0.0 } else { y };
    let y = if x > EXP_HI { f32::INFINITY } else { y };
    if x.is_nan() {
        x
    } else {
        y
    }
}

/// Lanes of the reductions below: 16 independent partial sums (one AVX-512 register, two AVX2
/// ones). The order of the additions is fixed by the code, not by the instruction set, so every
/// x86-64 CPU gets the same bits.
const LANES: usize = 16;

/// `x <- e^(x - shift)` for every element; returns the sum of the results when `SUM`.
#[inline(always)]
fn exp_shift_body<const SUM: bool>(xs: &mut [f32], shift: f32) -> f32 {
    let mut acc = [0f32; LANES];
    let mut chunks = xs.chunks_exact_mut(LANES);
    for c in &mut chunks {
        for (a, x) in acc.iter_mut().zip(c.iter_mut()) {
            *x = exp_one(*x - shift);
            if SUM {
                *a += *x;
            }
        }
    }
    let mut tail = 0f32;
    for x in chunks.into_remainder() {
        *x = exp_one(*x - shift);
        tail += *x;
    }
    if SUM {
        fold_lanes(acc) + tail
    } else {
        0.0
    }
}

/// The sum of the 16 lanes in a fixed order.
#[inline(always)]
fn fold_lanes(acc: [f32; LANES]) -> f32 {
    let mut h = [0f32; LANES / 2];
    for i in 0..LANES / 2 {
        h[i] = acc[i] + acc[i + LANES / 2];
    }
    let q = [h[0] + h[4], h[1] + h[5], h[2] + h[6], h[3] + h[7]];
    (q[0] + q[2]) + (q[1] + q[3])
}

#[inline(always)]
fn exp_shift_only(xs: &mut [f32], shift: f32) {
    exp_shift_body::<false>(xs, shift);
}

#[inline(always)]
fn sum_body(xs: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let mut chunks = xs.chunks_exact(LANES);
    for c in &mut chunks {
        for (a, x) in acc.iter_mut().zip(c) {
            *a += *x;
        }
    }
    fold_lanes(acc) + chunks.remainder().iter().sum::<f32>()
}

#[inline(always)]
fn sum_squares_body(xs: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let mut chunks = xs.chunks_exact(LANES);
    for c in &mut chunks {
        for (a, x) in acc.iter_mut().zip(c) {
            *a += *x * *x;
        }
    }
    fold_lanes(acc) + chunks.remainder().iter().map(|x| x * x).sum::<f32>()
}

#[inline(always)]
fn max_body(xs: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let mut chunks = xs.chunks_exact(LANES);
    for c in &mut chunks {
        for (a, x) in acc.iter_mut().zip(c) {
            *a = a.max(*x);
        }
    }
    let m = acc.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    chunks.remainder().iter().copied().fold(m, f32::max)
}

/// Runs one of the bodies above compiled for AVX-512F, AVX2 + FMA or the baseline, whichever the
/// CPU has (the same bits on each: no fused multiply-adds are formed).
macro_rules! dispatch {
    ($body:expr, ($($arg:ident: $ty:ty),*) -> $ret:ty) => {{
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx512f")]
            unsafe fn v4($($arg: $ty),*) -> $ret {
                $body($($arg),*)
            }
            #[target_feature(enable = "avx2,fma")]
            unsafe fn v3($($arg: $ty),*) -> $ret {
                $body($($arg),*)
            }
            if std::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has the features the function is compiled for.
                return unsafe { v4($($arg),*) };
            }
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                // SAFETY: as above.
                return unsafe { v3($($arg),*) };
            }
        }
        $body($($arg),*)
    }};
}

/// `x <- e^x` for every element, vectorised (AVX-512 or AVX2 where the CPU has it). The same
/// bits on every x86-64 CPU: the polynomial has no fused multiply-adds.
pub fn exp_in_place(xs: &mut [f32]) {
    exp_shifted(xs, 0.0)
}

/// `x <- e^(x - shift)` for every element (one pass; see [`exp_in_place`]).
pub fn exp_shifted(xs: &mut [f32], shift: f32) {
    dispatch!(exp_shift_only, (xs: &mut [f32], shift: f32) -> ())
}

/// `x <- e^(x - shift)` for every element, returning the sum of the results (the softmax's
/// normaliser in one pass over the row).
pub fn exp_shifted_sum(xs: &mut [f32], shift: f32) -> f32 {
    dispatch!(exp_shift_body::<true>, (xs: &mut [f32], shift: f32) -> f32)
}

/// The sum of `xs`, vectorised over 16 lanes (a fixed order, not the left-to-right one).
pub fn sum(xs: &[f32]) -> f32 {
    dispatch!(sum_body, (xs: &[f32]) -> f32)
}

/// The sum of the squares of `xs`, vectorised over 16 lanes like [`sum`] (RMSNorm's
/// `sum(x^2)` without one long chain of dependent additions).
pub fn sum_squares(xs: &[f32]) -> f32 {
    dispatch!(sum_squares_body, (xs: &[f32]) -> f32)
}

/// The largest element of `xs` (`-inf` when empty; NaN entries are skipped, as `f32::max`
/// does).
pub fn max(xs: &[f32]) -> f32 {
    dispatch!(max_body, (xs: &[f32]) -> f32)
}

#[inline(always)]
fn silu_body(xs: &mut [f32]) {
    for x in xs.iter_mut() {
        *x /= 1.0 + exp_one(-*x);
    }
}

/// `x <- x / (1 + e^-x)` (SiLU, as candle's `silu`) for every element, vectorised like
/// [`exp_in_place`].
pub fn silu_in_place(xs: &mut [f32]) {
    dispatch!(silu_body, (xs: &mut [f32]) -> ())
}

#[inline(always)]
fn swiglu_body(g: &mut [f32], u: &[f32]) {
    for (o, &uu) in g.iter_mut().zip(u) {
        let s = 1.0 / (1.0 + exp_one(-*o));
        *o = s * (*o * uu);
    }
}

#[inline(always)]
fn swiglu_bias_body(g: &mut [f32], u: &[f32], bg: &[f32], bu: &[f32]) {
    for (((o, &uu), &b1), &b2) in g.iter_mut().zip(u).zip(bg).zip(bu) {
        let (gv, uv) = (*o + b1, uu + b2);
        let s = 1.0 / (1.0 + exp_one(-gv));
        *o = s * (gv * uv);
    }
}

/// `g <- sigmoid(g) * (g * u)` (SwiGLU, `silu(g) * u`, in the order of the fused training
/// op) for every element, vectorised like [`exp_in_place`], with no buffer for the sigmoid.
pub fn swiglu_in_place(g: &mut [f32], u: &[f32]) {
    assert_eq!(g.len(), u.len(), "swiglu: gate and up lengths differ");
    dispatch!(swiglu_body, (g: &mut [f32], u: &[f32]) -> ())
}

/// [`swiglu_in_place`] of one row with the layers' biases added first: `g + bg` and `u + bu`
/// (the rounding of a product whose destination started as the bias).
pub fn swiglu_bias_in_place(g: &mut [f32], u: &[f32], bg: &[f32], bu: &[f32]) {
    assert!(
        g.len() == u.len() && g.len() == bg.len() && g.len() == bu.len(),
        "swiglu: row and bias lengths differ"
    );
    dispatch!(swiglu_bias_body, (g: &mut [f32], u: &[f32], bg: &[f32], bu: &[f32]) -> ())
}

#[inline(always)]
fn rope_row_body(x: &[f32], bias: &[f32], c: &[f32], s: &[f32], y: &mut [MaybeUninit<f32>]) {
    let h = x.len() / 2;
    // Slices of exactly `h` elements, so that the loops below carry no bounds checks.
    let (x1, x2) = (&x[..h], &x[h..2 * h]);
    let (c1, c2, s1, s2) = (&c[..h], &c[h..2 * h], &s[..h], &s[h..2 * h]);
    let (y1, y2) = y.split_at_mut(h);
    let (y1, y2) = (&mut y1[..h], &mut y2[..h]);
    if bias.is_empty() {
        for i in 0..h {
            y1[i].write(x1[i] * c1[i] - x2[i] * s1[i]);
            y2[i].write(x2[i] * c2[i] + x1[i] * s2[i]);
        }
    } else {
        let (b1, b2) = (&bias[..h], &bias[h..2 * h]);
        for i in 0..h {
            let (a, b) = (x1[i] + b1[i], x2[i] + b2[i]);
            y1[i].write(a * c1[i] - b * s1[i]);
            y2[i].write(b * c2[i] + a * s2[i]);
        }
    }
}

#[inline(always)]
fn add_row_body(x: &[f32], bias: &[f32], y: &mut [MaybeUninit<f32>]) {
    if bias.is_empty() {
        for (o, &v) in y.iter_mut().zip(x) {
            o.write(v);
        }
    } else {
        for ((o, &v), &b) in y.iter_mut().zip(x).zip(bias) {
            o.write(v + b);
        }
    }
}

/// One row of the rotary embedding into unfilled memory: with `a = x[..h] + bias[..h]`,
/// `b = x[h..] + bias[h..]` (`h` half the row; an empty `bias` adds nothing),
/// `y[..h] = a c[..h] - b s[..h]` and `y[h..] = b c[h..] + a s[h..]` (`x * cos +
/// rotate_half(x) * sin` in this order), vectorised like [`exp_in_place`].
pub fn rope_row_into(x: &[f32], bias: &[f32], c: &[f32], s: &[f32], y: &mut [MaybeUninit<f32>]) {
    let n = x.len();
    assert!(
        n.is_multiple_of(2)
            && c.len() == n
            && s.len() == n
            && y.len() == n
            && (bias.is_empty() || bias.len() == n),
        "rope_row_into: lengths differ or are odd"
    );
    dispatch!(rope_row_body, (x: &[f32], bias: &[f32], c: &[f32], s: &[f32], y: &mut [MaybeUninit<f32>]) -> ())
}

/// `y = x + bias` (or a copy of `x` when `bias` is empty) into unfilled memory, vectorised
/// like [`exp_in_place`].
pub fn add_row_into(x: &[f32], bias: &[f32], y: &mut [MaybeUninit<f32>]) {
    assert!(
        y.len() == x.len() && (bias.is_empty() || bias.len() == x.len()),
        "add_row_into: lengths differ"
    );
    dispatch!(add_row_body, (x: &[f32], bias: &[f32], y: &mut [MaybeUninit<f32>]) -> ())
}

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

    /// Against f64's exp over the whole useful range: relative error within 2 ulp; the edges
    /// (underflow, overflow, -inf, NaN) as libm.
    #[test]
    fn exp_is_accurate_and_handles_the_edges() {
        let mut worst = 0f64;
        let mut xs: Vec<f32> = (0..200_001)
            .map(|i| -87.0 + 175.0 * i as f32 / 200_000.0)
            .collect();
        let want: Vec<f64> = xs.iter().map(|&x| (x as f64).exp()).collect();
        exp_in_place(&mut xs);
        for (&got, &w) in xs.iter().zip(&want) {
            if w < f32::MAX as f64 {
                worst = worst.max(((got as f64) - w).abs() / w);
            }
        }
        assert!(worst < 2.5e-7, "worst relative error {worst}");
        let mut edge = [f32::NEG_INFINITY, -100.0, 0.0, 100.0, f32::NAN, 88.0];
        exp_in_place(&mut edge);
        assert_eq!(edge[0], 0.0);
        assert_eq!(edge[1], 0.0);
        assert_eq!(edge[2], 1.0);
        assert_eq!(edge[3], f32::INFINITY);
        assert!(edge[4].is_nan());
        assert!((edge[5] as f64 / 88f64.exp() - 1.0).abs() < 1e-6);
    }

    /// The vectorised reductions against plain loops, on lengths around the 16 lanes.
    #[test]
    fn reductions_match_plain_loops() {
        for n in [0usize, 1, 15, 16, 17, 33, 100] {
            let xs: Vec<f32> = (0..n)
                .map(|i| ((i * 37 % 23) as f32 - 11.0) * 0.37)
                .collect();
            let want_sum: f64 = xs.iter().map(|&x| x as f64).sum();
            assert!((sum(&xs) as f64 - want_sum).abs() < 1e-4, "sum of {n}");
            let want_sq: f64 = xs.iter().map(|&x| x as f64 * x as f64).sum();
            assert!(
                (sum_squares(&xs) as f64 - want_sq).abs() < 1e-4 * want_sq.max(1.0),
                "sum of squares of {n}"
            );
            let want_max = xs.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            assert_eq!(max(&xs), want_max, "max of {n}");
            let mut e = xs.clone();
            let s = exp_shifted_sum(&mut e, 1.5);
            let mut want_total = 0f64;
            for (got, &x) in e.iter().zip(&xs) {
                let w = ((x - 1.5) as f64).exp();
                want_total += w;
                assert!((*got as f64 - w).abs() <= 3e-7 * w, "exp of {x} - 1.5");
            }
            assert!((s as f64 - want_total).abs() < 1e-5 * want_total.max(1.0));
            let mut e2 = xs.clone();
            exp_shifted(&mut e2, 1.5);
            assert_eq!(e, e2, "exp_shifted and exp_shifted_sum agree");
        }
        assert_eq!(max(&[1.0, f32::NAN, 3.0]), 3.0);
    }

    /// SiLU against f64's `x / (1 + e^-x)`, lengths around the lanes, the tails included.
    #[test]
    fn silu_matches_f64() {
        for n in [1usize, 16, 37] {
            let xs: Vec<f32> = (0..n).map(|i| (i as f32 - 18.0) * 0.9).collect();
            let mut got = xs.clone();
            silu_in_place(&mut got);
            for (&g, &x) in got.iter().zip(&xs) {
                let w = x as f64 / (1.0 + (-(x as f64)).exp());
                assert!(
                    (g as f64 - w).abs() <= 1e-6 * w.abs().max(1.0),
                    "silu({x}) = {g}, want {w}"
                );
            }
        }
    }

    /// The in-place SwiGLU against f64's `silu(g) * u`, lengths around the lanes, with and
    /// without biases; the bias form equals adding the biases first.
    #[test]
    fn swiglu_matches_f64_and_the_bias_form() {
        for n in [1usize, 16, 37] {
            let g: Vec<f32> = (0..n).map(|i| (i as f32 - 18.0) * 0.9).collect();
            let u: Vec<f32> = (0..n).map(|i| ((i * 7 % 5) as f32 - 2.0) * 0.6).collect();
            let bg: Vec<f32> = (0..n).map(|i| (i % 3) as f32 * 0.3 - 0.2).collect();
            let bu: Vec<f32> = (0..n).map(|i| (i % 4) as f32 * 0.1).collect();
            let mut got = g.clone();
            swiglu_in_place(&mut got, &u);
            for ((&y, &x), &v) in got.iter().zip(&g).zip(&u) {
                let w = x as f64 / (1.0 + (-(x as f64)).exp()) * v as f64;
                assert!(
                    (y as f64 - w).abs() <= 1e-6 * w.abs().max(1.0),
                    "swiglu({x}, {v})"
                );
            }
            let mut biased = g.clone();
            swiglu_bias_in_place(&mut biased, &u, &bg, &bu);
            let mut want: Vec<f32> = g.iter().zip(&bg).map(|(a, b)| a + b).collect();
            let ub: Vec<f32> = u.iter().zip(&bu).map(|(a, b)| a + b).collect();
            swiglu_in_place(&mut want, &ub);
            assert_eq!(biased, want, "bias form of {n}");
        }
    }

    /// The rotary row and the bias row against plain loops, with and without a bias.
    #[test]
    fn rope_and_add_rows_match_plain_loops() {
        for n in [2usize, 10, 64, 70] {
            let v = |k: usize| -> Vec<f32> {
                (0..n)
                    .map(|i| ((i * 13 + k) % 17) as f32 * 0.11 - 0.9)
                    .collect()
            };
            let (x, b, c, s) = (v(1), v(2), v(3), v(4));
            let h = n / 2;
            for bias in [&[][..], &b[..]] {
                let xb: Vec<f32> = if bias.is_empty() {
                    x.clone()
                } else {
                    x.iter().zip(bias).map(|(a, b)| a + b).collect()
                };
                let mut y = vec![MaybeUninit::uninit(); n];
                rope_row_into(&x, bias, &c, &s, &mut y);
                for j in 0..h {
                    // SAFETY: every element was written above.
                    let (y1, y2) = unsafe { (y[j].assume_init(), y[j + h].assume_init()) };
                    assert_eq!(y1, xb[j] * c[j] - xb[j + h] * s[j]);
                    assert_eq!(y2, xb[j + h] * c[j + h] + xb[j] * s[j + h]);
                }
                let mut z = vec![MaybeUninit::uninit(); n];
                add_row_into(&x, bias, &mut z);
                for (j, zz) in z.iter().enumerate() {
                    // SAFETY: as above.
                    assert_eq!(unsafe { zz.assume_init() }, xb[j]);
                }
            }
        }
    }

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

/// A raw pointer that rayon tasks may share, for kernels whose tasks each write elements no
/// other task touches (disjoint rows, column blocks or output segments of one buffer). The
/// caller's `unsafe` blocks carry the proof of disjointness.
#[derive(Clone, Copy)]
pub struct SyncPtr(pub *mut f32);
// SAFETY: used only for disjoint writes inside one parallel loop (see the type's doc).
unsafe impl Send for SyncPtr {}
// SAFETY: as above.
unsafe impl Sync for SyncPtr {}
impl SyncPtr {
    /// The pointer (a method, so that closures capture the whole `Sync` wrapper).
    pub fn get(self) -> *mut f32 {
        self.0
    }
}
