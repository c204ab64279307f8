//! Axis tick selection (1/2/5 x 10^k steps, powers of ten for log axes) and short labels.

/// Relative slack used when snapping range ends onto tick multiples.
const SNAP: f64 = 1e-9;

/// `10^e` as the double nearest to the decimal literal `1e{e}` (exact where `powi` is not).
pub(crate) fn pow10(e: i32) -> f64 {
    format!("1e{e}").parse().unwrap_or(f64::NAN)
}

/// Evenly spaced "nice" ticks covering `[lo, hi]`.
///
/// The step is 1, 2 or 5 times a power of ten; the first tick is at or below `min(lo, hi)`
/// and the last at or above `max(lo, hi)`, so the ticks' extent can serve as the axis
/// range. At most `max(max_ticks, 3)` ticks are returned (three is the fewest that covers
/// every range with such ticks: one straddling zero needs `-s, 0, s`). When `lo == hi` (or
/// the range is negligible next to the values) the range is widened around the value
/// first. Non-finite input yields an empty vector.
pub fn nice_ticks(lo: f64, hi: f64, max_ticks: usize) -> Vec<f64> {
    if !lo.is_finite() || !hi.is_finite() {
        return Vec::new();
    }
    let (mut lo, mut hi) = if lo <= hi { (lo, hi) } else { (hi, lo) };
    let max_ticks = max_ticks.max(3);
    let mag = lo.abs().max(hi.abs());
    // Half-differences cannot overflow, even for ranges spanning most of f64.
    if hi * 0.5 - lo * 0.5 <= mag * 0.5e-12 {
        let mid = lo * 0.5 + hi * 0.5;
        let pad = if mag == 0.0 { 1.0 } else { mag * 0.1 };
        lo = mid - pad;
        hi = mid + pad;
    }
    let half_span = hi * 0.5 - lo * 0.5;
    let intervals = (max_ticks - 1) as f64;
    // log10 of the raw step 2 * half_span / intervals, computed without overflowing.
    let mut k = (half_span.log10() + (2.0 / intervals).log10()).floor() as i32;
    // Each pass tries 1, 2, 5 x 10^k, starting just below the raw step; any step of at
    // least twice the raw step fits (the loose ends add at most two intervals), so two or
    // three passes suffice.
    for _ in 0..8 {
        for mant in [1.0, 2.0, 5.0] {
            let step = mant * pow10(k);
            if !step.is_finite() || step == 0.0 {
                continue;
            }
            let first = (lo / step + SNAP).floor();
            let last = (hi / step - SNAP).ceil();
            let count = last - first + 1.0;
            if count <= max_ticks as f64 {
                let ticks: Vec<f64> = (0..count.max(1.0) as usize)
                    .map(|i| tick_value(first + i as f64, mant, k))
                    .collect();
                if ticks.iter().all(|t| t.is_finite()) && ticks.len() >= 2 {
                    return ticks;
                }
                // Loose ends overflowed f64: fall back to the raw range.
                return vec![lo, hi];
            }
        }
        k += 1;
    }
    vec![lo, hi]
}

/// The tick `n * mant * 10^k`, computed so that e.g. `3 * 0.1` comes out as exactly `0.3`.
fn tick_value(n: f64, mant: f64, k: i32) -> f64 {
    let units = n * mant;
    // Dividing by an exact power of ten rounds like the decimal literal would; beyond
    // 1e300 the divisor overflows, so very small steps multiply instead.
    let v = if !(-300..0).contains(&k) {
        units * pow10(k)
    } else {
        units / pow10(-k)
    };
    // Avoid "-0" labels.
    if v == 0.0 {
        0.0
    } else {
        v
    }
}

/// Decade exponents `e` (ticks at `10^e`) covering the positive range `[lo, hi]`, at most
/// `max(max_ticks, 2)` of them, with a whole-decade stride when the span is wide.
pub(crate) fn log_tick_exponents(lo: f64, hi: f64, max_ticks: usize) -> Vec<i32> {
    if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && hi > 0.0) {
        return Vec::new();
    }
    let (lo, hi) = if lo <= hi { (lo, hi) } else { (hi, lo) };
    let max_ticks = max_ticks.max(2) as i64;
    let mut emin = (lo.log10() + SNAP).floor() as i64;
    let mut emax = (hi.log10() - SNAP).ceil() as i64;
    if emax <= emin {
        emax = emin + 1;
    }
    // Prefer decades at multiples of the stride (1e-6, 1e-3, 1, 1e3); a range straddling
    // 1 with very few ticks allowed cannot have those, so fall back to starting at emin.
    let span = emax - emin;
    let mut stride = 1i64;
    loop {
        let first = emin.div_euclid(stride) * stride;
        let last = -((-emax).div_euclid(stride)) * stride;
        if (last - first) / stride < max_ticks {
            emin = first;
            emax = last;
            break;
        }
        if stride >= span {
            // Just emin and emin + span.
            emax = emin + stride;
            break;
        }
        stride += 1;
    }
    (0..=(emax - emin) / stride)
        .map(|i| (emin + i * stride) as i32)
        .collect()
}

/// Powers of ten covering the positive range `[lo, hi]` (at most `max(max_ticks, 2)`),
/// for log-scaled axes. Non-positive or non-finite bounds yield an empty vector.
pub fn log_ticks(lo: f64, hi: f64, max_ticks: usize) -> Vec<f64> {
    log_tick_exponents(lo, hi, max_ticks)
        .into_iter()
        .map(pow10)
        .collect()
}

/// A short label for one value: `0`, `0.5`, `12`, `1e-3`, `2.5k`, `3M`.
///
/// Uses at most six significant digits with trailing zeros dropped; magnitudes below 0.01
/// use scientific notation, thousands to trillions use the suffixes k/M/G/T, larger ones
/// scientific notation again.
pub fn format_tick(v: f64) -> String {
    if !v.is_finite() {
        return format!("{v}");
    }
    if v == 0.0 {
        return "0".to_string();
    }
    let e = v.abs().log10().floor() as i32;
    format_at(v, e - 5)
}

/// Labels for a sorted, evenly spaced tick list, with just enough digits to show each tick
/// exactly at the list's step (so `[1000, 1002]` gives `1k`, `1.002k`).
pub fn format_ticks(ticks: &[f64]) -> Vec<String> {
    let step = ticks
        .windows(2)
        .map(|w| (w[1] - w[0]).abs())
        .filter(|d| *d > 0.0 && d.is_finite())
        .fold(f64::INFINITY, f64::min);
    if !step.is_finite() {
        return ticks.iter().map(|&v| format_tick(v)).collect();
    }
    let k = (step.log10() + SNAP).floor() as i32;
    ticks.iter().map(|&v| format_at(v, k)).collect()
}

/// Formats `v` with resolution `10^k` (digits below that are rounded away).
fn format_at(v: f64, k: i32) -> String {
    if !v.is_finite() {
        return format!("{v}");
    }
    // Round to the resolution first so the notation is chosen for the value shown
    // (9.9999999e-3 at six digits is 0.01, not 10e-3).
    let rounded = if k >= 0 {
        (v / pow10(k)).round() * pow10(k)
    } else {
        (v * pow10(-k)).round() / pow10(-k)
    };
    let v = if rounded.is_finite() { rounded } else { v };
    if v == 0.0 {
        return "0".to_string();
    }
    let a = v.abs();
    if !(0.01..1e15).contains(&a) {
        return scientific(v, k);
    }
    if a < 1000.0 {
        return fixed(v, (-k).max(0));
    }
    const SUFFIXES: [(i32, &str); 4] = [(3, "k"), (6, "M"), (9, "G"), (12, "T")];
    for (u, suffix) in SUFFIXES {
        let s = fixed(v / pow10(u), (u - k).max(0));
        let int_part = s.trim_start_matches('-').split('.').next().unwrap_or("");
        if int_part.len() <= 3 {
            return format!("{s}{suffix}");
        }
    }
    scientific(v, k)
}

/// `v` in mantissa-exponent form, e.g. `2.5e-4`, mantissa resolved to `10^k`.
fn scientific(v: f64, k: i32) -> String {
    let mut e = v.abs().log10().floor() as i32;
    let mut m = v / pow10(e);
    let mut decimals = (e - k).clamp(0, 16);
    let mut s = fixed(m, decimals);
    if s.trim_start_matches('-').starts_with("10") {
        e += 1;
        m /= 10.0;
        decimals = (decimals - 1).max(0);
        s = fixed(m, decimals);
    }
    format!("{s}e{e}")
}

/// `v` with `decimals` decimal places (capped), trailing zeros and point removed.
fn fixed(v: f64, decimals: i32) -> String {
    let d = decimals.clamp(0, 20) as usize;
    let mut s = format!("{v:.d$}");
    if s.contains('.') {
        while s.ends_with('0') {
            s.pop();
        }
        if s.ends_with('.') {
            s.pop();
        }
    }
    if s == "-0" {
        s = "0".to_string();
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Checks the documented contract of `nice_ticks` for one range.
    fn check_contract(lo: f64, hi: f64, max_ticks: usize) -> Vec<f64> {
        let t = nice_ticks(lo, hi, max_ticks);
        let (a, b) = (lo.min(hi), lo.max(hi));
        assert!(t.len() >= 2, "{lo}..{hi}: {t:?}");
        assert!(
            t.len() <= max_ticks.max(3),
            "{lo}..{hi} max {max_ticks}: {t:?}"
        );
        let step = t[1] - t[0];
        assert!(step > 0.0);
        let tol = step * 1e-6;
        assert!(t[0] <= a + tol, "{lo}..{hi}: first {} > {a}", t[0]);
        assert!(*t.last().unwrap() >= b - tol, "{lo}..{hi}: {t:?}");
        for w in t.windows(2) {
            assert!(((w[1] - w[0]) - step).abs() <= tol, "uneven {t:?}");
        }
        // The step is 1, 2 or 5 times a power of ten.
        let e = step.log10().floor();
        let mant = step / 10f64.powf(e);
        assert!(
            [1.0, 2.0, 5.0, 10.0]
                .iter()
                .any(|m| (mant - m).abs() < 1e-6),
            "step {step} (mantissa {mant})"
        );
        t
    }

    #[test]
    fn unit_range() {
        assert_eq!(nice_ticks(0.0, 1.0, 6), vec![0.0, 0.2, 0.4, 0.6, 0.8, 1.0]);
        assert_eq!(nice_ticks(0.0, 1.0, 11).len(), 11);
        assert_eq!(nice_ticks(0.0, 1.0, 11)[3], 0.3);
    }

    #[test]
    fn loose_ends_and_coarse_steps() {
        assert_eq!(nice_ticks(0.0, 100.0, 5), vec![0.0, 50.0, 100.0]);
        assert_eq!(nice_ticks(0.13, 0.87, 5), vec![0.0, 0.5, 1.0]);
        assert_eq!(
            nice_ticks(3.0, 97.0, 6),
            vec![0.0, 20.0, 40.0, 60.0, 80.0, 100.0]
        );
        assert_eq!(nice_ticks(3.0, 97.0, 11).len(), 11);
        check_contract(0.13, 0.87, 5);
        check_contract(1.0, 12345.0, 8);
        check_contract(-1e9, 3e10, 7);
    }

    #[test]
    fn negative_and_reversed_ranges() {
        assert_eq!(nice_ticks(-7.3, -2.1, 6), vec![-8.0, -6.0, -4.0, -2.0]);
        assert_eq!(nice_ticks(10.0, 0.0, 6), nice_ticks(0.0, 10.0, 6));
        let t = check_contract(-3.0, 2.0, 6);
        assert!(t.contains(&0.0), "{t:?}");
        assert!(t.iter().all(|v| v.to_string() != "-0"));
    }

    #[test]
    fn degenerate_ranges_are_widened() {
        for v in [5.0, 0.0, -2.5, 1e-7, 3e12] {
            let t = check_contract(v, v, 5);
            assert!(t[0] < v && v < *t.last().unwrap(), "{v}: {t:?}");
        }
        assert_eq!(nice_ticks(0.0, 0.0, 5), vec![-1.0, -0.5, 0.0, 0.5, 1.0]);
    }

    #[test]
    fn tiny_ranges() {
        let t = check_contract(1.0, 1.0 + 1e-9, 5);
        assert!(t[1] - t[0] < 1e-9);
        check_contract(1e-12, 3e-12, 6);
        check_contract(-2e-300, 2e-300, 4);
        check_contract(0.0, f64::MIN_POSITIVE, 4);
    }

    #[test]
    fn many_ranges_satisfy_contract() {
        let mut x = 0.123_f64;
        for i in 0..500 {
            // Deterministic pseudo-random ranges over many magnitudes.
            x = (x * 9301.0 + 49297.0) % 233280.0;
            let scale = 10f64.powi((i % 30) - 15);
            let lo = (x / 233280.0 - 0.5) * scale;
            let hi = lo + (x % 97.0 + 0.5) / 17.0 * scale;
            check_contract(lo, hi, 2 + (i as usize % 10));
        }
    }

    #[test]
    fn non_finite_inputs() {
        assert!(nice_ticks(f64::NAN, 1.0, 5).is_empty());
        assert!(nice_ticks(0.0, f64::INFINITY, 5).is_empty());
        // Huge but finite ranges do not overflow into infinities.
        let t = nice_ticks(-f64::MAX, f64::MAX, 5);
        assert!(t.len() >= 2 && t.iter().all(|v| v.is_finite()), "{t:?}");
    }

    #[test]
    fn log_ticks_are_powers_of_ten() {
        assert_eq!(log_ticks(1e-3, 5.0, 10), vec![1e-3, 1e-2, 0.1, 1.0, 10.0]);
        assert_eq!(log_ticks(2.0, 3.0, 10), vec![1.0, 10.0]);
        assert_eq!(log_ticks(1.0, 1.0, 10), vec![1.0, 10.0]);
        assert_eq!(log_ticks(100.0, 1000.0, 10), vec![100.0, 1000.0]);
        let wide = log_ticks(1e-30, 1e30, 5);
        assert!(wide.len() <= 5 && wide.len() >= 2, "{wide:?}");
        assert!(wide[0] <= 1e-30 && *wide.last().unwrap() >= 1e30);
        for v in &wide {
            let e = v.log10().round() as i32;
            assert_eq!(*v, pow10(e));
        }
        // Two ticks across 1 cannot both be multiples of a common stride: anchored at lo.
        assert_eq!(log_ticks(1e-12, 1e12, 2), vec![1e-12, 1e12]);
        for max in 2..12 {
            let t = log_tick_exponents(1e-7, 3e5, max);
            assert!(t.len() >= 2 && t.len() <= max, "{max}: {t:?}");
            assert!(t[0] <= -7 && *t.last().unwrap() >= 6, "{max}: {t:?}");
        }
        assert!(log_ticks(0.0, 1.0, 5).is_empty());
        assert!(log_ticks(-1.0, 1.0, 5).is_empty());
    }

    #[test]
    fn short_labels() {
        let cases = [
            (0.0, "0"),
            (-0.0, "0"),
            (0.5, "0.5"),
            (12.0, "12"),
            (100.0, "100"),
            (0.01, "0.01"),
            (0.001, "1e-3"),
            (0.00025, "2.5e-4"),
            (-0.005, "-5e-3"),
            (1e-10, "1e-10"),
            (2500.0, "2.5k"),
            (-1500.0, "-1.5k"),
            (1000.0, "1k"),
            (1e6, "1M"),
            (3.5e9, "3.5G"),
            (1e20, "1e20"),
            (0.1 + 0.2, "0.3"),
            (123.456, "123.456"),
            (9.999_999_9e-3, "0.01"),
        ];
        for (v, want) in cases {
            assert_eq!(format_tick(v), want, "format_tick({v})");
        }
    }

    #[test]
    fn tick_list_labels_are_exact_and_distinct() {
        let labels = |t: &[f64]| format_ticks(t);
        assert_eq!(labels(&[0.0, 5.0, 10.0, 15.0]), ["0", "5", "10", "15"]);
        assert_eq!(
            labels(&[1000.0, 1002.0, 1004.0]),
            ["1k", "1.002k", "1.004k"]
        );
        assert_eq!(labels(&[0.001, 0.002, 0.003]), ["1e-3", "2e-3", "3e-3"]);
        assert_eq!(labels(&[4.5, 5.0, 5.5]), ["4.5", "5", "5.5"]);
        assert_eq!(labels(&[-0.2, 0.0, 0.2]), ["-0.2", "0", "0.2"]);
        for (lo, hi) in [(1.0, 1.0 + 1e-9), (0.0, 1.0), (-5e4, 5e4), (1e5, 1.0001e5)] {
            let t = nice_ticks(lo, hi, 8);
            let l = format_ticks(&t);
            for w in l.windows(2) {
                assert_ne!(w[0], w[1], "{t:?} -> {l:?}");
            }
            assert!(l.iter().all(|s| s.len() <= 12), "{l:?}");
        }
    }
}
