//! The accumulator of one bucket, mirroring upstream's `NavigationMetrics` lists, and the
//! metrics it computes: SR, OSR, SPL, NE, ISR, CSR, CGT, TAR and the challenge score.

use serde::{Deserialize, Serialize};

use super::EpisodeRecord;

/// How ISR averages over episodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum IsrMode {
    /// As coded upstream: successful subtasks over all subtasks of the bucket.
    #[default]
    Micro,
    /// The paper's Eq. 2: mean over episodes of each episode's fraction of successful subtasks.
    Macro,
}

/// The accumulator of one bucket, mirroring `NavigationMetrics`' lists.
#[derive(Debug, Clone, Default)]
pub struct NavigationMetrics {
    successes: Vec<bool>,
    gt_steps: Vec<f64>,
    path_steps: Vec<f64>,
    oracle_successes: Vec<bool>,
    navigation_errors: Vec<f64>,
    subtask_successes: Vec<Vec<bool>>,
    subtask_path_steps: Vec<Vec<f64>>,
    gt_length: Vec<Vec<f64>>,
    error_length: Vec<Vec<f64>>,
}

/// The metrics of one bucket (rates as fractions in [0, 1], NE in metres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BucketMetrics {
    /// Success rate.
    #[serde(rename = "SR")]
    pub sr: f64,
    /// Oracle success rate (every subtask oracle-reached).
    #[serde(rename = "OSR")]
    pub osr: f64,
    /// Success weighted by path length, in steps.
    #[serde(rename = "SPL")]
    pub spl: f64,
    /// Navigation error in metres.
    #[serde(rename = "NE")]
    pub ne: f64,
    /// Independent success rate.
    #[serde(rename = "ISR")]
    pub isr: f64,
    /// Conditional success rate.
    #[serde(rename = "CSR")]
    pub csr: f64,
    /// Conditional success weighted by ground-truth steps.
    #[serde(rename = "CGT")]
    pub cgt: f64,
    /// Target approach rate.
    #[serde(rename = "TAR")]
    pub tar: f64,
    /// Challenge score 0.4 TAR + 0.2 (ISR + CSR + CGT).
    pub score: f64,
    /// Number of episodes.
    pub episodes: usize,
}

fn mean_or_zero(sum: f64, n: usize) -> f64 {
    if n > 0 {
        sum / n as f64
    } else {
        0.0
    }
}

impl NavigationMetrics {
    /// Per episode, whether each subtask succeeded (the input of ISR).
    pub fn subtask_outcomes(&self) -> &[Vec<bool>] {
        &self.subtask_successes
    }

    /// An empty bucket.
    pub fn new() -> Self {
        Self::default()
    }

    /// `add_sample` with upstream's arguments, in upstream's order.
    #[allow(clippy::too_many_arguments)]
    pub fn add_sample(
        &mut self,
        success: bool,
        gt_step: f64,
        path_step: f64,
        oracle_success: bool,
        navigation_error: f64,
        subtask_successes: Vec<bool>,
        subtask_path_step: Vec<f64>,
        gt_length: Vec<f64>,
        error_length: Vec<f64>,
    ) {
        self.successes.push(success);
        self.gt_steps.push(gt_step);
        self.path_steps.push(path_step);
        self.oracle_successes.push(oracle_success);
        self.navigation_errors.push(navigation_error);
        self.subtask_successes.push(subtask_successes);
        self.subtask_path_steps.push(subtask_path_step);
        self.gt_length.push(gt_length);
        self.error_length.push(error_length);
    }

    /// Feeds one record the way `train.py::validate_one_epoch` does.
    pub fn add_record(&mut self, r: &EpisodeRecord) {
        let ne = if r.navigation_errors.is_empty() {
            0.0
        } else {
            r.navigation_errors.iter().sum::<f64>() / r.navigation_errors.len() as f64
        };
        self.add_sample(
            r.successes.iter().all(|&s| s),
            r.gt_step.iter().sum::<i64>() as f64,
            r.navigation_steps.iter().sum::<i64>() as f64,
            r.oracle_successes.iter().all(|&s| s),
            ne,
            r.successes.clone(),
            r.gt_step.iter().map(|&x| x as f64).collect(),
            r.gt_path.clone(),
            r.navigation_errors.clone(),
        );
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.successes.len()
    }

    /// Whether the bucket is empty.
    pub fn is_empty(&self) -> bool {
        self.successes.is_empty()
    }

    /// SR.
    pub fn success_rate(&self) -> f64 {
        mean_or_zero(
            self.successes.iter().filter(|&&s| s).count() as f64,
            self.len(),
        )
    }

    /// OSR.
    pub fn oracle_success_rate(&self) -> f64 {
        mean_or_zero(
            self.oracle_successes.iter().filter(|&&s| s).count() as f64,
            self.len(),
        )
    }

    /// SPL in steps: `s * gt / max(gt, path)`, 0 when `path == 0`.
    pub fn spl(&self) -> f64 {
        let total: f64 = self
            .successes
            .iter()
            .zip(&self.gt_steps)
            .zip(&self.path_steps)
            .map(|((&s, &gp), &p)| {
                if p > 0.0 {
                    f64::from(u8::from(s)) * (gp / gp.max(p))
                } else {
                    0.0
                }
            })
            .sum();
        mean_or_zero(total, self.len())
    }

    /// NE (mean of the per-episode means).
    pub fn navigation_error(&self) -> f64 {
        mean_or_zero(
            self.navigation_errors.iter().sum(),
            self.navigation_errors.len(),
        )
    }

    /// ISR, micro (as coded) or macro (paper).
    pub fn independent_success_rate(&self, mode: IsrMode) -> f64 {
        let count = |v: &Vec<bool>| v.iter().filter(|&&s| s).count();
        match mode {
            IsrMode::Micro => {
                let total: usize = self.subtask_successes.iter().map(Vec::len).sum();
                let ok: usize = self.subtask_successes.iter().map(count).sum();
                mean_or_zero(ok as f64, total)
            }
            IsrMode::Macro => {
                let sum: f64 = self
                    .subtask_successes
                    .iter()
                    .map(|v| mean_or_zero(count(v) as f64, v.len()))
                    .sum();
                mean_or_zero(sum, self.subtask_successes.len())
            }
        }
    }

    /// CSR (Eq. 3).
    pub fn conditional_success_rate(&self) -> f64 {
        let m = self.subtask_successes.len();
        if m == 0 {
            return 0.0;
        }
        let mut csr = 0.0;
        for subs in &self.subtask_successes {
            let n = subs.len();
            if n == 0 {
                continue;
            }
            let nf = n as f64;
            let mut s = f64::from(u8::from(subs[0]));
            let mut sr = s * nf;
            if n == 1 {
                csr += sr;
                continue;
            }
            for &j in &subs[1..] {
                let j = f64::from(u8::from(j));
                sr += j * (1.0 + (nf - 1.0) * s);
                s = j;
            }
            csr += sr / (nf * nf);
        }
        csr / m as f64
    }

    /// CGT (Eq. 4, code `conditional_path_length`), weights `gt_step / sum(gt_step)`.
    pub fn conditional_path_length(&self) -> f64 {
        let m = self.subtask_successes.len();
        if m == 0 {
            return 0.0;
        }
        let mut cpl = 0.0;
        for (subs, steps) in self.subtask_successes.iter().zip(&self.subtask_path_steps) {
            let n = subs.len();
            if n == 0 {
                continue;
            }
            let nf = n as f64;
            let total: f64 = steps.iter().sum();
            let w: Vec<f64> = steps.iter().map(|l| l / total).collect();
            let mut s = f64::from(u8::from(subs[0]));
            let mut sr = s * nf * w[0];
            if n == 1 {
                cpl += sr;
                continue;
            }
            for (&j, &wj) in subs[1..].iter().zip(&w[1..]) {
                let j = f64::from(u8::from(j));
                sr += j * (1.0 + (nf - 1.0) * s) * wj;
                s = j;
            }
            cpl += sr / nf;
        }
        cpl / m as f64
    }

    /// TAR over every attempted stage (micro-average), D_s = 1 m.
    pub fn target_approach_rate(&self) -> f64 {
        let mut sum = 0.0;
        let mut count = 0usize;
        for (gts, errs) in self.gt_length.iter().zip(&self.error_length) {
            for (j, &gt) in gts.iter().enumerate() {
                sum += tar_term(errs[j], gt);
                count += 1;
            }
        }
        mean_or_zero(sum, count)
    }

    /// All metrics of the bucket.
    pub fn compute(&self, mode: IsrMode) -> BucketMetrics {
        let isr = self.independent_success_rate(mode);
        let csr = self.conditional_success_rate();
        let cgt = self.conditional_path_length();
        let tar = self.target_approach_rate();
        BucketMetrics {
            sr: self.success_rate(),
            osr: self.oracle_success_rate(),
            spl: self.spl(),
            ne: self.navigation_error(),
            isr,
            csr,
            cgt,
            tar,
            score: challenge_score(tar, isr, csr, cgt),
            episodes: self.len(),
        }
    }
}

/// One TAR term for navigation error `e` and ground-truth distance `g` (D_s = 1 m).
pub fn tar_term(e: f64, g: f64) -> f64 {
    if e == 0.0 && g == 0.0 {
        1.0
    } else if g == 0.0 {
        0.0
    } else {
        let denom = e.max(g);
        if denom > 0.0 {
            1.0 - (e - 1.0).max(0.0) / denom
        } else {
            1.0
        }
    }
}

/// The MMSP-2025 challenge score: `0.4 TAR + 0.2 ISR + 0.2 CSR + 0.2 CGT`.
pub fn challenge_score(tar: f64, isr: f64, csr: f64, cgt: f64) -> f64 {
    0.4 * tar + 0.2 * isr + 0.2 * csr + 0.2 * cgt
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;

    fn bucket(eps: &[(&[bool], &[f64])]) -> NavigationMetrics {
        let mut m = NavigationMetrics::new();
        for (s, p) in eps {
            m.add_sample(
                s.iter().all(|&x| x),
                p.iter().sum(),
                10.0,
                false,
                0.0,
                s.to_vec(),
                p.to_vec(),
                vec![],
                vec![],
            );
        }
        m
    }

    pub(in crate::metrics) fn close(a: f64, b: f64) {
        assert!((a - b).abs() < 1e-4, "{a} vs {b}");
    }

    #[test]
    fn spec_vectors_csr_cgt() {
        let f = false;
        let cases: [(&[bool], &[f64], f64, f64); 5] = [
            (&[true, true, true], &[5.0, 5.0, 5.0], 1.0, 1.0),
            (&[true, f, true], &[5.0, 10.0, 5.0], 0.4444, 0.3333),
            (&[f, true], &[3.0, 7.0], 0.25, 0.35),
            (&[true, f], &[3.0, 7.0], 0.5, 0.30),
            (
                &[f, true, true, true],
                &[10.0, 20.0, 30.0, 40.0],
                0.5625,
                0.75,
            ),
        ];
        for (s, p, csr, cgt) in cases {
            let m = bucket(&[(s, p)]);
            close(m.conditional_success_rate(), csr);
            close(m.conditional_path_length(), cgt);
        }
        let m = bucket(&[
            (&[true, true, true], &[5.0; 3]),
            (&[true, f, true], &[5.0, 10.0, 5.0]),
        ]);
        close(m.conditional_success_rate(), 0.7222);
        close(m.conditional_path_length(), 0.6667);
        close(m.independent_success_rate(IsrMode::Micro), 0.8333);
        // CSR for N = 2 (contest/imgs/CSR.png).
        for (s, want) in [
            ([true, true], 1.0),
            ([true, f], 0.5),
            ([f, true], 0.25),
            ([f, f], 0.0),
        ] {
            close(
                bucket(&[(&s, &[1.0, 1.0])]).conditional_success_rate(),
                want,
            );
        }
    }

    #[test]
    fn isr_micro_vs_macro() {
        let m = bucket(&[(&[true, false], &[1.0, 1.0]), (&[true; 4], &[1.0; 4])]);
        close(m.independent_success_rate(IsrMode::Micro), 5.0 / 6.0);
        close(m.independent_success_rate(IsrMode::Macro), 0.75);
    }

    #[test]
    fn tar_vectors() {
        close(tar_term(3.0, 10.0), 0.8);
        close(tar_term(0.5, 10.0), 1.0);
        close(tar_term(12.0, 10.0), 0.0833);
        assert_eq!(tar_term(0.0, 0.0), 1.0);
        assert_eq!(tar_term(2.0, 0.0), 0.0);
        assert!(tar_term(f64::INFINITY, 5.0).is_nan());
    }
}
