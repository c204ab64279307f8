//! The branch-free `exp` and its slice forms: in place, shifted, and shifted with the sum
//! of the results (the softmax's numerator and normaliser in one pass).

use crate::reduce::{fold_lanes, LANES};

/// Below this, `exp` returns 0 (`e^x` underflows f32).
const EXP_LO: f32 = -87.336_55;
/// Above this, `exp` returns infinity.
const EXP_HI: f32 = 88.722_83;

/// `e^x` by range reduction to `[-ln2/2, ln2/2]` and Cephes' degree-6 polynomial (about 1 ulp,
/// as libm's `expf`), written without branches so that loops over slices vectorise. NaN stays
/// NaN, `-inf` gives 0.
#[inline(always)]
pub(crate) fn exp_one(x: f32) -> f32 {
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

#[inline(always)]
fn exp_shift_only(xs: &mut [f32], shift: f32) {
    exp_shift_body::<false>(xs, shift);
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
}
