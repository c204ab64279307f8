//! One episode's outcome as `results.jsonl` holds it, the checks that keep impossible records
//! from being scored, and the buckets a record feeds.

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

#[cfg(test)]
pub(super) mod tests {
    use super::*;

    pub(in crate::metrics) fn rec(kind: EpisodeKind, robot: Robot, s: &[bool]) -> EpisodeRecord {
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
