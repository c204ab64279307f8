//! Sums, sums of squares and maxima of slices over 16 lanes, added in a fixed order.

/// Lanes of the reductions below: 16 independent partial sums (one AVX-512 register, two AVX2
/// ones). The order of the additions is fixed by the code, not by the instruction set, so every
/// x86-64 CPU gets the same bits.
pub(crate) const LANES: usize = 16;

/// The sum of the 16 lanes in a fixed order.
#[inline(always)]
pub(crate) fn fold_lanes(acc: [f32; LANES]) -> f32 {
    let mut h = [0f32; LANES / 2];
    for i in 0..LANES / 2 {
        h[i] = acc[i] + acc[i + LANES / 2];
    }
    let q = [h[0] + h[4], h[1] + h[5], h[2] + h[6], h[3] + h[7]];
    (q[0] + q[2]) + (q[1] + q[3])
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{exp_shifted, exp_shifted_sum};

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
}
