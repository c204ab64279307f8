//! Confidence intervals of the success rates over episodes: a seeded percentile bootstrap that
//! resamples whole episodes (their subtasks stay together), so that a figure such as ISR comes
//! with the spread that the number of test episodes allows.

use rand::{Rng, SeedableRng};

use crate::metrics::{EpisodeRecord, IsrMode};
use crate::EpisodeKind;

/// Resamples of [`isr_interval`] unless told otherwise.
pub const DEFAULT_RESAMPLES: usize = 2000;

/// ISR of episodes given as `(successful subtasks, subtasks)` per episode, computed as
/// [`crate::metrics::NavigationMetrics::independent_success_rate`] does.
pub fn isr_of(counts: &[(usize, usize)], mode: IsrMode) -> f64 {
    match mode {
        IsrMode::Micro => {
            let total: usize = counts.iter().map(|c| c.1).sum();
            let ok: usize = counts.iter().map(|c| c.0).sum();
            if total == 0 {
                0.0
            } else {
                ok as f64 / total as f64
            }
        }
        IsrMode::Macro => {
            if counts.is_empty() {
                return 0.0;
            }
            let sum: f64 = counts
                .iter()
                .map(|&(ok, n)| if n == 0 { 0.0 } else { ok as f64 / n as f64 })
                .sum();
            sum / counts.len() as f64
        }
    }
}

/// The `q`-quantile of sorted values with linear interpolation between order statistics
/// (numpy's default, "type 7").
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let pos = q.clamp(0.0, 1.0) * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

/// The central `level` (e.g. 0.95) percentile-bootstrap interval `[low, high]` of ISR over the
/// episodes `counts`, from `resamples` resamples drawn with `seed`. Empty input gives `[0, 0]`.
pub fn bootstrap_isr(
    counts: &[(usize, usize)],
    mode: IsrMode,
    level: f64,
    resamples: usize,
    seed: u64,
) -> [f64; 2] {
    let n = counts.len();
    if n == 0 || resamples == 0 {
        return [0.0, 0.0];
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut draw = Vec::with_capacity(n);
    let mut stats: Vec<f64> = (0..resamples)
        .map(|_| {
            draw.clear();
            draw.extend((0..n).map(|_| counts[rng.random_range(0..n)]));
            isr_of(&draw, mode)
        })
        .collect();
    stats.sort_by(f64::total_cmp);
    let tail = (1.0 - level.clamp(0.0, 1.0)) / 2.0;
    [quantile(&stats, tail), quantile(&stats, 1.0 - tail)]
}

/// Per-episode `(successful subtasks, subtasks)` of the records' `result` bucket (every
/// long-horizon episode), in episode-id order: a parallel evaluation writes its records in
/// completion order, and the bootstrap, which draws episodes by index, must not depend on it.
/// Records sharing an id are draws of one episode (a seeded agent run several times): their
/// counts add up, so that a resample takes an episode with all its draws.
pub fn subtask_counts(records: &[EpisodeRecord]) -> Vec<(usize, usize)> {
    let mut lh: Vec<&EpisodeRecord> = records
        .iter()
        .filter(|r| r.kind == EpisodeKind::Lh)
        .collect();
    lh.sort_by(|a, b| a.episode.cmp(&b.episode));
    let mut out: Vec<(usize, usize)> = Vec::with_capacity(lh.len());
    for (i, r) in lh.iter().enumerate() {
        let ok = r.successes.iter().filter(|&&s| s).count();
        let n = r.successes.len();
        match out.last_mut() {
            Some(last) if i > 0 && lh[i - 1].episode == r.episode => {
                last.0 += ok;
                last.1 += n;
            }
            _ => out.push((ok, n)),
        }
    }
    out
}

/// The 95% bootstrap interval of the records' ISR (`result` bucket), [`DEFAULT_RESAMPLES`]
/// resamples drawn with `seed`.
pub fn isr_interval(records: &[EpisodeRecord], mode: IsrMode, seed: u64) -> [f64; 2] {
    bootstrap_isr(
        &subtask_counts(records),
        mode,
        0.95,
        DEFAULT_RESAMPLES,
        seed,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against the exact bootstrap distribution of three episodes (all 27 equally likely
    /// resamples enumerated): its 2.5% and 97.5% quantiles are its extreme atoms (each has
    /// probability 1/27 > 2.5%), which the seeded Monte Carlo bootstrap must hit exactly.
    #[test]
    fn bootstrap_matches_the_exact_distribution_of_three_episodes() {
        let eps = [(0, 2), (1, 2), (3, 4)];
        let mut exact = Vec::new();
        for a in 0..3 {
            for b in 0..3 {
                for c in 0..3 {
                    exact.push(isr_of(&[eps[a], eps[b], eps[c]], IsrMode::Micro));
                }
            }
        }
        exact.sort_by(f64::total_cmp);
        let [lo, hi] = bootstrap_isr(&eps, IsrMode::Micro, 0.95, 20_000, 1);
        assert_eq!(lo, exact[0]);
        assert_eq!(hi, exact[26]);
        // The point estimate lies inside, and another seed gives the same extremes.
        let p = isr_of(&eps, IsrMode::Micro);
        assert!(lo <= p && p <= hi);
        assert_eq!(
            bootstrap_isr(&eps, IsrMode::Micro, 0.95, 20_000, 9),
            [lo, hi]
        );
    }

    /// Many episodes of one subtask each: the interval approaches the normal approximation
    /// `p ± 1.96 sqrt(p (1 - p) / n)`.
    #[test]
    fn bootstrap_approaches_the_normal_interval() {
        let n = 400;
        let eps: Vec<(usize, usize)> = (0..n).map(|i| (usize::from(i % 5 == 0), 1)).collect();
        let p = 0.2;
        let half = 1.96 * (p * (1.0 - p) / n as f64).sqrt();
        let [lo, hi] = bootstrap_isr(&eps, IsrMode::Micro, 0.95, 4000, 3);
        assert!((lo - (p - half)).abs() < 0.01, "{lo} vs {}", p - half);
        assert!((hi - (p + half)).abs() < 0.01, "{hi} vs {}", p + half);
    }

    /// A long-horizon record of episode `ep-<i>` with these subtask outcomes.
    fn lh_record(i: usize, successes: Vec<bool>) -> EpisodeRecord {
        let n = successes.len();
        EpisodeRecord {
            episode: format!("ep-{i:03}"),
            kind: EpisodeKind::Lh,
            robot: crate::Robot::Spot,
            successes,
            oracle_successes: vec![true; n],
            navigation_steps: vec![20; n],
            navigation_errors: vec![0.5; n],
            gt_step: vec![10; n],
            gt_path: vec![4.0; n],
            extra: Default::default(),
        }
    }

    /// The interval is a function of the episodes, not of the order a parallel evaluation
    /// wrote them in.
    #[test]
    fn the_interval_does_not_depend_on_the_record_order() {
        let record = |i: usize| lh_record(i, vec![i.is_multiple_of(3), i.is_multiple_of(5)]);
        let in_order: Vec<EpisodeRecord> = (0..40).map(record).collect();
        let mut shuffled = in_order.clone();
        shuffled.reverse();
        shuffled.swap(3, 17);
        assert_ne!(shuffled, in_order);
        assert_eq!(subtask_counts(&shuffled), subtask_counts(&in_order));
        let want = isr_interval(&in_order, IsrMode::Micro, 4);
        assert_eq!(isr_interval(&shuffled, IsrMode::Micro, 4), want);
        // Drawn by index, the unsorted counts would give another interval.
        let raw: Vec<(usize, usize)> = shuffled
            .iter()
            .map(|r| (r.successes.iter().filter(|&&s| s).count(), 2))
            .collect();
        assert_ne!(
            bootstrap_isr(&raw, IsrMode::Micro, 0.95, DEFAULT_RESAMPLES, 4),
            want
        );
    }

    /// Records of one id are draws of one episode: a resample keeps them together, so a
    /// second, identical draw of every episode leaves the interval as it was.
    #[test]
    fn draws_of_one_episode_are_resampled_together() {
        let record = |i: usize, draw: usize| {
            lh_record(i, vec![(i + draw).is_multiple_of(3), i.is_multiple_of(4)])
        };
        let one: Vec<EpisodeRecord> = (0..30).map(|i| record(i, 0)).collect();
        let twice: Vec<EpisodeRecord> = one.iter().chain(&one).cloned().collect();
        assert_eq!(subtask_counts(&twice).len(), 30);
        assert_eq!(subtask_counts(&twice)[4], (2, 4));
        assert_eq!(
            isr_interval(&twice, IsrMode::Micro, 2),
            isr_interval(&one, IsrMode::Micro, 2)
        );
        // Two different draws: each episode pools its four subtasks.
        let two: Vec<EpisodeRecord> = (0..30).flat_map(|i| [record(i, 0), record(i, 1)]).collect();
        let counts = subtask_counts(&two);
        assert_eq!(counts.len(), 30);
        assert_eq!(counts[0], (3, 4));
        assert_eq!(counts[1], (0, 4));
        assert_eq!(counts[2], (1, 4));
    }

    #[test]
    fn quantiles_interpolate_like_numpy() {
        let v = [1.0, 2.0, 4.0, 8.0];
        assert_eq!(quantile(&v, 0.0), 1.0);
        assert_eq!(quantile(&v, 1.0), 8.0);
        // numpy.quantile([1, 2, 4, 8], 0.5) = 3.0, 0.25 -> 1.75.
        assert_eq!(quantile(&v, 0.5), 3.0);
        assert_eq!(quantile(&v, 0.25), 1.75);
        assert_eq!(bootstrap_isr(&[], IsrMode::Micro, 0.95, 10, 0), [0.0, 0.0]);
        assert_eq!(isr_of(&[(1, 2), (0, 0)], IsrMode::Macro), 0.25);
    }
}
