//! The metric table: every bucket `fantasyvln metrics` computes (`result`, `2`/`3`/`4` subtasks,
//! `spot`/`stretch`, `step`), one row per results file within each bucket so the agents sit side
//! by side; rates in percent, NE in metres, the best value of a column in bold, APS and any
//! interval (`ISR_ci`, ...) the file's summary carries.

use std::collections::BTreeMap;
use std::fmt::Write;

use lhvln::metrics::{bucket_rank, compute_buckets, IsrMode};
use lhvln::BucketMetrics;
use serde_json::Value;

use crate::html::{esc, num, pct};
use crate::inputs::ResultsSet;

/// The columns after `episodes`: JSON key, header, whether higher is better, whether a rate.
const COLUMNS: [(&str, &str, bool, bool); 9] = [
    ("SR", "SR %", true, true),
    ("OSR", "OSR %", true, true),
    ("SPL", "SPL %", true, true),
    ("NE", "NE (m)", false, false),
    ("ISR", "ISR %", true, true),
    ("CSR", "CSR %", true, true),
    ("CGT", "CGT %", true, true),
    ("TAR", "TAR %", true, true),
    ("score", "score %", true, true),
];

fn value(m: &BucketMetrics, key: &str) -> f64 {
    match key {
        "SR" => m.sr,
        "OSR" => m.osr,
        "SPL" => m.spl,
        "NE" => m.ne,
        "ISR" => m.isr,
        "CSR" => m.csr,
        "CGT" => m.cgt,
        "TAR" => m.tar,
        "score" => m.score,
        _ => f64::NAN,
    }
}

/// The `[lo, hi]` interval of `key` in a summary: under the bucket, or at the top level for
/// `result`.
fn interval(summary: Option<&Value>, bucket: &str, key: &str) -> Option<(f64, f64)> {
    let s = summary?;
    let ci = format!("{key}_ci");
    let v = s
        .get(bucket)
        .and_then(|b| b.get(&ci))
        .or_else(|| (bucket == "result").then(|| s.get(&ci)).flatten())?;
    let a = v.as_array()?;
    Some((a.first()?.as_f64()?, a.get(1)?.as_f64()?))
}

fn show(x: f64, rate: bool) -> String {
    if rate {
        pct(x)
    } else {
        num(x, 2)
    }
}

/// The table as HTML (`<table class="metrics">`).
pub fn metric_table(sets: &[ResultsSet]) -> String {
    let computed: Vec<BTreeMap<String, BucketMetrics>> = sets
        .iter()
        .map(|s| compute_buckets(&s.records, IsrMode::Micro))
        .collect();
    let mut buckets: Vec<&String> = computed.iter().flat_map(|b| b.keys()).collect();
    buckets.sort_by_key(|b| bucket_rank(b));
    buckets.dedup();
    let mut h = String::from(
        r#"<table class="metrics" id="metrics"><thead><tr><th>bucket</th><th>results</th><th>episodes</th>"#,
    );
    for (_, head, _, _) in COLUMNS {
        let _ = write!(h, "<th>{head}</th>");
    }
    h.push_str("<th>APS</th></tr></thead><tbody>");
    for b in buckets {
        let rows: Vec<(usize, &BucketMetrics)> = computed
            .iter()
            .enumerate()
            .filter_map(|(i, c)| c.get(b.as_str()).map(|m| (i, m)))
            .collect();
        for (k, &(i, m)) in rows.iter().enumerate() {
            let first = if k == 0 {
                format!(
                    r#"<th rowspan="{}" class="bucket">{}</th>"#,
                    rows.len(),
                    esc(b)
                )
            } else {
                String::new()
            };
            let _ = write!(
                h,
                r#"<tr class="{}">{first}<td class="agent">{}</td><td>{}</td>"#,
                if k == 0 { "first" } else { "" },
                esc(&sets[i].label),
                m.episodes
            );
            let summary = sets[i].summary.as_ref();
            for (key, _, higher, rate) in COLUMNS {
                let x = value(m, key);
                let best = rows.len() > 1
                    && x.is_finite()
                    && rows.iter().all(|(_, o)| {
                        let y = value(o, key);
                        !y.is_finite() || if higher { x >= y } else { x <= y }
                    });
                let mut cell = show(x, rate);
                if best {
                    cell = format!("<b>{cell}</b>");
                }
                if let Some((lo, hi)) = interval(summary, b, key) {
                    let _ = write!(
                        cell,
                        r#" <span class="ci">[{}, {}]</span>"#,
                        show(lo, rate),
                        show(hi, rate)
                    );
                }
                let _ = write!(h, "<td>{cell}</td>");
            }
            let aps = if b == "result" {
                let from_summary = summary.and_then(|s| s.get("APS")).and_then(Value::as_f64);
                let mut cell = from_summary
                    .or(sets[i].aps())
                    .map(|a| num(a, 1))
                    .unwrap_or_else(|| "–".into());
                if let Some((lo, hi)) = interval(summary, b, "APS") {
                    let _ = write!(
                        cell,
                        r#" <span class="ci">[{}, {}]</span>"#,
                        num(lo, 1),
                        num(hi, 1)
                    );
                }
                cell
            } else {
                String::new()
            };
            let _ = write!(h, "<td>{aps}</td></tr>");
        }
    }
    h.push_str("</tbody></table>");
    h
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::record as rec;
    use lhvln::Robot;
    use serde_json::json;

    #[test]
    fn buckets_in_order_best_in_bold_and_intervals() {
        let a = ResultsSet {
            path: "a.jsonl".into(),
            label: "oracle".into(),
            records: vec![
                rec(&[true, true], Robot::Spot),
                rec(&[true; 3], Robot::Stretch),
            ],
            summary: Some(json!({"ISR_ci": [0.95, 1.0], "APS": 123.0})),
        };
        let b = ResultsSet {
            path: "b.jsonl".into(),
            label: "random <r>".into(),
            records: vec![rec(&[false, true], Robot::Spot)],
            summary: None,
        };
        let h = metric_table(&[a, b]);
        let order: Vec<usize> = [
            "\"bucket\">result",
            "\"bucket\">2",
            "\"bucket\">3",
            "\"bucket\">spot",
            "\"bucket\">stretch",
        ]
        .iter()
        .map(|k| h.find(k).unwrap_or_else(|| panic!("{k} in {h}")))
        .collect();
        assert!(order.windows(2).all(|w| w[0] < w[1]), "{order:?}");
        assert!(h.contains("random &lt;r&gt;"));
        assert!(h.contains("<b>100.0</b>"));
        assert!(
            h.contains(r#"<span class="ci">[95.0, 100.0]</span>"#),
            "{h}"
        );
        assert!(h.contains("<td>123.0</td>"));
    }
}
