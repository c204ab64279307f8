//! Elementwise and per-row kernels of the model's layers: SiLU, SwiGLU (with or without
//! biases), a rotary-embedding row and a bias row, the last two into unfilled memory.

use crate::exp::exp_one;
use std::mem::MaybeUninit;

#[inline(always)]
fn silu_body(xs: &mut [f32]) {
    for x in xs.iter_mut() {
        *x /= 1.0 + exp_one(-*x);
    }
}

/// `x <- x / (1 + e^-x)` (SiLU, as candle's `silu`) for every element, vectorised like
/// [`exp_in_place`](crate::exp_in_place).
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
/// op) for every element, vectorised like [`exp_in_place`](crate::exp_in_place), with no
/// buffer for the sigmoid.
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
/// rotate_half(x) * sin` in this order), vectorised like [`exp_in_place`](crate::exp_in_place).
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
/// like [`exp_in_place`](crate::exp_in_place).
pub fn add_row_into(x: &[f32], bias: &[f32], y: &mut [MaybeUninit<f32>]) {
    assert!(
        y.len() == x.len() && (bias.is_empty() || bias.len() == x.len()),
        "add_row_into: lengths differ"
    );
    dispatch!(add_row_body, (x: &[f32], bias: &[f32], y: &mut [MaybeUninit<f32>]) -> ())
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
