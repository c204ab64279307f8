//! The metric buckets of a set of records (`result`, `2`/`3`/`4`, `spot`/`stretch`, `step`),
//! their display order and their plain-text table.

use std::collections::BTreeMap;

use super::{BucketMetrics, EpisodeRecord, IsrMode, NavigationMetrics};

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
    use crate::episode::{EpisodeKind, Robot};
    use crate::metrics::navigation::tests::close;
    use crate::metrics::record::tests::rec;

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
}
