//! The LH-VLN metrics exactly as `utils/metrics.py::NavigationMetrics` computes them and as
//! `train.py::validate_one_epoch` feeds them: SR, OSR, SPL (in steps), NE, ISR (micro-average, or
//! the paper's macro-average by switch), CSR, CGT (weights `gt_step`), TAR (D_s = 1 m) and the
//! challenge score `0.4 TAR + 0.2 (ISR + CSR + CGT)`, in the buckets `result`, `2`/`3`/`4`,
//! `spot`/`stretch` and `step`.

use std::collections::BTreeMap;

use anyhow::bail;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::episode::{EpisodeKind, Robot};

/// Largest step count a record may hold (per entry; sums of a record stay far from overflow).
pub const MAX_COUNT: i64 = 1_000_000_000;

/// One episode's outcome: one line of `results.jsonl` (spec `lhvln.md` section 3.1).
///
/// Non-finite distances (an unreachable target) are written as `null` and read back as `+inf`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Episode id.
    pub episode: String,
    /// `lh` or `step`.
    pub kind: EpisodeKind,
    /// `spot` or `stretch`.
    pub robot: Robot,
    /// Per subtask: stopped within 1 m (geodesic).
    pub successes: Vec<bool>,
    /// Per subtask: within 1 m after some action during the stage.
    pub oracle_successes: Vec<bool>,
    /// Steps used per attempted stage.
    pub navigation_steps: Vec<i64>,
    /// Geodesic distance at each stop, plus one at budget exhaustion.
    #[serde(serialize_with = "ser_dists", deserialize_with = "de_dists")]
    pub navigation_errors: Vec<f64>,
    /// Expert steps per subtask.
    pub gt_step: Vec<i64>,
    /// Geodesic distance from the start of each attempted stage to its target.
    #[serde(serialize_with = "ser_dists", deserialize_with = "de_dists")]
    pub gt_path: Vec<f64>,
    /// Extra fields (APS timing, agent notes, ...); kept, ignored by the metrics.
    #[serde(flatten)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

fn ser_dists<S: Serializer>(v: &[f64], s: S) -> Result<S::Ok, S::Error> {
    s.collect_seq(
        v.iter()
            .map(|x| if x.is_finite() { Some(*x) } else { None }),
    )
}

fn de_dists<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
    Ok(Vec::<Option<f64>>::deserialize(d)?
        .into_iter()
        .map(|x| x.unwrap_or(f64::INFINITY))
        .collect())
}

impl EpisodeRecord {
    /// Checks what a record of the evaluation loop can be, so that no impossible record is
    /// scored: at least one subtask; per-subtask lists of one length; per-stage lists no longer
    /// than the subtasks; counts within `0..=MAX_COUNT` (sums cannot overflow); distances
    /// non-negative (`null`, an unreachable target, reads as `+inf` and is kept, as upstream).
    pub fn validate(&self) -> anyhow::Result<()> {
        let n = self.successes.len();
        if n == 0 {
            bail!(
                "episode {:?}: no subtasks (successes is empty)",
                self.episode
            );
        }
        for (field, len) in [
            ("navigation_steps", self.navigation_steps.len()),
            ("navigation_errors", self.navigation_errors.len()),
            ("gt_path", self.gt_path.len()),
        ] {
            if len > n {
                bail!(
                    "episode {:?}: {field} has {len} entries for {n} subtasks",
                    self.episode
                );
            }
        }
        for (field, v) in [
            ("navigation_steps", &self.navigation_steps),
            ("gt_step", &self.gt_step),
        ] {
            if let Some((i, x)) = v
                .iter()
                .enumerate()
                .find(|(_, x)| !(0..=MAX_COUNT).contains(*x))
            {
                bail!(
                    "episode {:?}: {field}[{i}] = {x} is out of range (0..={MAX_COUNT})",
                    self.episode
                );
            }
        }
        for (field, v) in [
            ("navigation_errors", &self.navigation_errors),
            ("gt_path", &self.gt_path),
        ] {
            if let Some((i, x)) = v.iter().enumerate().find(|(_, x)| x.is_nan() || **x < 0.0) {
                bail!(
                    "episode {:?}: {field}[{i}] = {x} is not a distance (must be >= 0)",
                    self.episode
                );
            }
        }
        if self.oracle_successes.len() != n || self.gt_step.len() != n {
            bail!(
                "episode {:?}: successes, oracle_successes and gt_step have different lengths ({n}, {}, {})",
                self.episode,
                self.oracle_successes.len(),
                self.gt_step.len()
            );
        }
        if self.navigation_errors.len() < self.gt_path.len() {
            bail!(
                "episode {:?}: navigation_errors has {} entries, fewer than gt_path's {}",
                self.episode,
                self.navigation_errors.len(),
                self.gt_path.len()
            );
        }
        if n > 0 && self.gt_step.iter().sum::<i64>() == 0 {
            bail!(
                "episode {:?}: gt_step sums to 0 (CGT weights undefined)",
                self.episode
            );
        }
        Ok(())
    }

    /// The metric buckets this record feeds, as `train.py` does: LH tasks go to `result`, the
    /// subtask count and the robot; step tasks to `step`.
    pub fn buckets(&self) -> Vec<String> {
        match self.kind {
            EpisodeKind::Lh => vec![
                self.successes.len().to_string(),
                robot_name(self.robot).to_string(),
                "result".to_string(),
            ],
            EpisodeKind::Step => vec!["step".to_string()],
        }
    }
}

fn robot_name(r: Robot) -> &'static str {
    match r {
        Robot::Spot => "spot",
        Robot::Stretch => "stretch",
    }
}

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

/// The bucket accumulators over a set of records (buckets with no episode are absent).
pub fn accumulate<'a>(
    records: impl IntoIterator<Item = &'a EpisodeRecord>,
) -> BTreeMap<String, NavigationMetrics> {
    let mut out: BTreeMap<String, NavigationMetrics> = BTreeMap::new();
    for r in records {
        for b in r.buckets() {
            out.entry(b).or_default().add_record(r);
        }
    }
    out
}

/// Computes every non-empty bucket (`result`, `2`, `3`, `4`, `spot`, `stretch`, `step`).
pub fn compute_buckets(
    records: &[EpisodeRecord],
    mode: IsrMode,
) -> BTreeMap<String, BucketMetrics> {
    accumulate(records)
        .into_iter()
        .map(|(k, m)| (k, m.compute(mode)))
        .collect()
}

/// Display order of buckets: `result`, subtask counts ascending, `spot`, `stretch`, `step`, rest
/// (sort by this key).
pub fn bucket_rank(name: &str) -> (u32, u64, String) {
    match name {
        "result" => (0, 0, String::new()),
        "spot" => (2, 0, String::new()),
        "stretch" => (3, 0, String::new()),
        "step" => (4, 0, String::new()),
        n => match n.parse::<u64>() {
            Ok(k) => (1, k, String::new()),
            Err(_) => (5, 0, n.to_string()),
        },
    }
}

/// A plain-text table: rates in percent, NE in metres, one row per bucket.
pub fn format_table(buckets: &BTreeMap<String, BucketMetrics>) -> String {
    let mut names: Vec<&String> = buckets.keys().collect();
    names.sort_by_key(|n| bucket_rank(n));
    let mut s = format!(
        "{:<8} {:>8} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7}\n",
        "bucket",
        "episodes",
        "SR%",
        "OSR%",
        "SPL%",
        "NE(m)",
        "ISR%",
        "CSR%",
        "CGT%",
        "TAR%",
        "score%"
    );
    for n in names {
        let m = &buckets[n];
        s.push_str(&format!(
            "{:<8} {:>8} {:>7.2} {:>7.2} {:>7.2} {:>7.2} {:>7.2} {:>7.2} {:>7.2} {:>7.2} {:>7.2}\n",
            n,
            m.episodes,
            100.0 * m.sr,
            100.0 * m.osr,
            100.0 * m.spl,
            m.ne,
            100.0 * m.isr,
            100.0 * m.csr,
            100.0 * m.cgt,
            100.0 * m.tar,
            100.0 * m.score
        ));
    }
    s
}

#[cfg(test)]
mod tests {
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

    fn close(a: f64, b: f64) {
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

    fn rec(kind: EpisodeKind, robot: Robot, s: &[bool]) -> EpisodeRecord {
        EpisodeRecord {
            episode: "e".into(),
            kind,
            robot,
            successes: s.to_vec(),
            oracle_successes: vec![true; s.len()],
            navigation_steps: vec![20; s.len()],
            navigation_errors: vec![0.5; s.len()],
            gt_step: vec![10; s.len()],
            gt_path: vec![4.0; s.len()],
            extra: Default::default(),
        }
    }

    #[test]
    fn buckets_spl_ne_score() {
        let recs = vec![
            rec(EpisodeKind::Lh, Robot::Spot, &[true, true]),
            rec(EpisodeKind::Lh, Robot::Stretch, &[true, false, true]),
            rec(EpisodeKind::Step, Robot::Spot, &[true]),
        ];
        let b = compute_buckets(&recs, IsrMode::Micro);
        let keys: Vec<&str> = b.keys().map(String::as_str).collect();
        assert_eq!(keys, ["2", "3", "result", "spot", "step", "stretch"]);
        assert_eq!(b["result"].episodes, 2);
        close(b["result"].sr, 0.5);
        close(b["result"].osr, 1.0);
        // SPL: success 1 * 20 / max(20, 40) for the first, 0 for the second.
        close(b["result"].spl, 0.25);
        close(b["result"].ne, 0.5);
        close(b["step"].tar, 1.0);
        let r = b["result"];
        close(r.score, 0.4 * r.tar + 0.2 * (r.isr + r.csr + r.cgt));
        let t = format_table(&b);
        let first_rows: Vec<&str> = t
            .lines()
            .skip(1)
            .map(|l| l.split_whitespace().next().unwrap())
            .collect();
        assert_eq!(first_rows, ["result", "2", "3", "spot", "stretch", "step"]);
    }

    #[test]
    fn record_json_round_trip_with_infinity_and_extras() {
        let mut r = rec(EpisodeKind::Lh, Robot::Spot, &[false, false]);
        r.navigation_errors = vec![f64::INFINITY, 2.0];
        r.extra.insert("aps".into(), serde_json::json!(3.5));
        let line = serde_json::to_string(&r).unwrap();
        assert!(line.contains("\"navigation_errors\":[null,2.0]"), "{line}");
        let back: EpisodeRecord = serde_json::from_str(&line).unwrap();
        assert_eq!(back, r);
        let bad: Result<EpisodeRecord, _> =
            serde_json::from_str(&line.replace("\"lh\"", "\"long\""));
        assert!(bad.is_err());
        let mut short = r.clone();
        short.gt_step.pop();
        assert!(short.validate().is_err());
    }
}
