//! The ablation's statistics: a metric over training seeds (mean, sample standard deviation,
//! Student-t 95% interval of the mean), the pooled bootstrap of ISR over every seed's episodes,
//! and the verdict of an ordering between two rows from their intervals.

use lhvln::interval::{bootstrap_isr, isr_of, DEFAULT_RESAMPLES};
use lhvln::metrics::IsrMode;
use serde::Serialize;

/// The two-sided 97.5% quantile of Student's t with `df` degrees of freedom (df 1..=30 from the
/// table; above, an interpolation towards the normal 1.96 that is within 0.002 of the exact
/// value).
pub fn t975(df: usize) -> f64 {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    match df {
        0 => f64::NAN,
        1..=30 => T[df - 1],
        _ => 1.96 + 2.46 / df as f64,
    }
}

/// One metric over the seeds of a row.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SeedStats {
    /// The per-seed values, in seed order.
    pub values: Vec<f64>,
    /// Their mean.
    pub mean: f64,
    /// Sample standard deviation (n - 1 in the denominator); `None` with one seed.
    pub std: Option<f64>,
    /// `mean ± t(0.975, n - 1) · std / sqrt(n)`; `None` with one seed.
    pub t95: Option<[f64; 2]>,
}

impl SeedStats {
    /// The statistics of `values` (at least one).
    pub fn of(values: &[f64]) -> SeedStats {
        let n = values.len();
        let mean = values.iter().sum::<f64>() / n as f64;
        let (std, t95) = if n >= 2 {
            let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
            let std = var.sqrt();
            let half = t975(n - 1) * std / (n as f64).sqrt();
            (Some(std), Some([mean - half, mean + half]))
        } else {
            (None, None)
        };
        SeedStats {
            values: values.to_vec(),
            mean,
            std,
            t95,
        }
    }
}

/// ISR of every seed's episodes pooled, and its 95% percentile bootstrap over those episodes
/// (seeded): the spread the test episodes allow, not the spread of training seeds.
pub fn pooled_isr(counts: &[(usize, usize)], seed: u64) -> (f64, [f64; 2]) {
    (
        isr_of(counts, IsrMode::Micro),
        bootstrap_isr(counts, IsrMode::Micro, 0.95, DEFAULT_RESAMPLES, seed),
    )
}

/// How two rows compare on their intervals.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Order {
    /// The first row's interval lies wholly above the second's.
    Above,
    /// The first row's interval lies wholly below the second's.
    Below,
    /// The intervals overlap.
    Overlap,
}

/// Compares two `[low, high]` intervals.
pub fn order(a: [f64; 2], b: [f64; 2]) -> Order {
    if a[0] > b[1] {
        Order::Above
    } else if a[1] < b[0] {
        Order::Below
    } else {
        Order::Overlap
    }
}

/// The verdict line of "`a` > `b`" (`strict`) or "`a` >= `b`": holds when `a`'s interval
/// lies above `b`'s; with overlapping intervals "not distinguishable" for `>`, and "holds (not
/// distinguishable)" for `>=`; "reversed" when `a`'s lies below.
pub fn verdict(
    claim: &str,
    (a_name, a_mean, a_ci): (&str, f64, [f64; 2]),
    (b_name, b_mean, b_ci): (&str, f64, [f64; 2]),
    strict: bool,
) -> String {
    let nums = format!(
        "{a_name} {:.1} [{:.1}, {:.1}] vs {b_name} {:.1} [{:.1}, {:.1}]",
        100.0 * a_mean,
        100.0 * a_ci[0],
        100.0 * a_ci[1],
        100.0 * b_mean,
        100.0 * b_ci[0],
        100.0 * b_ci[1]
    );
    let word = match (order(a_ci, b_ci), strict) {
        (Order::Above, _) => "holds",
        (Order::Below, _) => "reversed",
        (Order::Overlap, true) => "not distinguishable (intervals overlap)",
        (Order::Overlap, false) => {
            "holds in the sense of not worse (intervals overlap: not distinguishable)"
        }
    };
    format!("{claim}: {word}; {nums}")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// By hand: values 0.1, 0.2, 0.6 -> mean 0.3; squared deviations 0.04 + 0.01 + 0.09 = 0.14,
    /// / 2 = 0.07, std = 0.264575; half width 4.303 * 0.264575 / sqrt 3 = 0.657294 (0.152753 * 4.303).
    #[test]
    fn seed_stats_match_a_hand_calculation() {
        let s = SeedStats::of(&[0.1, 0.2, 0.6]);
        assert!((s.mean - 0.3).abs() < 1e-12);
        let std = s.std.unwrap();
        assert!((std - 0.07f64.sqrt()).abs() < 1e-12);
        let [lo, hi] = s.t95.unwrap();
        assert!((lo - (0.3 - 0.657294)).abs() < 1e-6, "{lo}");
        assert!((hi - (0.3 + 0.657294)).abs() < 1e-6, "{hi}");
        let one = SeedStats::of(&[0.25]);
        assert_eq!((one.mean, one.std, one.t95), (0.25, None, None));
        assert!((t975(40) - 2.021).abs() < 0.002);
        assert!((t975(120) - 1.980).abs() < 0.002);
    }

    #[test]
    fn verdicts_follow_the_intervals() {
        assert_eq!(order([0.5, 0.6], [0.1, 0.4]), Order::Above);
        assert_eq!(order([0.1, 0.4], [0.5, 0.6]), Order::Below);
        assert_eq!(order([0.1, 0.5], [0.4, 0.6]), Order::Overlap);
        let v = verdict(
            "x > y",
            ("x", 0.5, [0.4, 0.6]),
            ("y", 0.2, [0.1, 0.3]),
            true,
        );
        assert!(v.starts_with("x > y: holds;"), "{v}");
        let v = verdict(
            "x > y",
            ("x", 0.5, [0.2, 0.6]),
            ("y", 0.2, [0.1, 0.3]),
            true,
        );
        assert!(v.contains("not distinguishable"), "{v}");
        let v = verdict(
            "x >= y",
            ("x", 0.1, [0.0, 0.15]),
            ("y", 0.5, [0.4, 0.6]),
            false,
        );
        assert!(v.contains("reversed"), "{v}");
    }

    #[test]
    fn the_pooled_bootstrap_of_identical_episodes_has_no_spread() {
        let (isr, ci) = pooled_isr(&[(1, 2), (1, 2), (1, 2)], 7);
        assert_eq!(isr, 0.5);
        assert_eq!(ci, [0.5, 0.5]);
    }
}
