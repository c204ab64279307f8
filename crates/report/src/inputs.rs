//! The results files a report compares: their records, a label per file, and the optional
//! summary figures (APS, intervals such as `ISR_ci`) a quickstart or ablation JSON holds for them.

use std::path::{Path, PathBuf};

use anyhow::Context;
use lhvln::results::read_results;
use lhvln::EpisodeRecord;
use serde_json::Value;

/// One results file.
#[derive(Debug, Clone)]
pub struct ResultsSet {
    /// The file.
    pub path: PathBuf,
    /// Its name on the page (the agent, or the agent and the file when agents repeat).
    pub label: String,
    /// Its records, in file order.
    pub records: Vec<EpisodeRecord>,
    /// Summary figures for this file (`{"SR": .., "APS": .., "ISR_ci": [lo, hi], ..}` for the
    /// `result` bucket, or keyed by bucket), when a summary names it.
    pub summary: Option<Value>,
}

impl ResultsSet {
    /// Reads a results file (errors name the file and line).
    pub fn read(path: &Path) -> anyhow::Result<ResultsSet> {
        let records = read_results(path)?;
        Ok(ResultsSet {
            path: path.to_path_buf(),
            label: String::new(),
            records,
            summary: None,
        })
    }

    /// The agent named by the records (`agent` field of the first that has one).
    pub fn agent(&self) -> Option<String> {
        self.records
            .iter()
            .find_map(|r| r.extra.get("agent").and_then(Value::as_str))
            .map(str::to_string)
    }

    /// The file stem without a `results_` prefix (`results_oracle.jsonl` gives `oracle`).
    pub fn short_name(&self) -> String {
        let stem = self
            .path
            .file_stem()
            .map(|s| s.to_string_lossy().to_string())
            .unwrap_or_default();
        stem.strip_prefix("results_").unwrap_or(&stem).to_string()
    }

    /// Actions per second of agent time over the file (`actions` / `agent_seconds` of the
    /// records), when they were measured.
    pub fn aps(&self) -> Option<f64> {
        let sum = |k: &str| -> f64 {
            self.records
                .iter()
                .filter_map(|r| r.extra.get(k).and_then(Value::as_f64))
                .sum()
        };
        let secs = sum("agent_seconds");
        (secs > 0.0).then(|| sum("actions") / secs)
    }
}

/// Gives every set a label: its agent, or `agent (file)` when two sets share an agent or the
/// file's short name says more than the agent (`results_paper.jsonl` of `fantasyvln-non_cot`).
pub fn label_sets(sets: &mut [ResultsSet]) {
    let agents: Vec<String> = sets
        .iter()
        .map(|s| s.agent().unwrap_or_else(|| s.short_name()))
        .collect();
    for (i, s) in sets.iter_mut().enumerate() {
        let repeated = agents.iter().filter(|a| **a == agents[i]).count() > 1;
        s.label = if repeated || !agents[i].contains(&s.short_name()) {
            format!("{} ({})", agents[i], s.short_name())
        } else {
            agents[i].clone()
        };
    }
}

/// Attaches the entries of a summary JSON to the sets they name: `{"agents": {name: {...}}}` (the
/// quickstart's `--json`) or `{"variants": [{"variant": name, "test": {...}, "APS": ..}]}`
/// (`ablation.json`), matched on the file's short name or its agent.
pub fn attach_summary(
    sets: &mut [ResultsSet],
    summary: &Value,
    source: &Path,
) -> anyhow::Result<()> {
    let mut entries: Vec<(String, Value)> = Vec::new();
    if let Some(agents) = summary.get("agents").and_then(Value::as_object) {
        entries.extend(agents.iter().map(|(k, v)| (k.clone(), v.clone())));
    }
    if let Some(vs) = summary.get("variants").and_then(Value::as_array) {
        for v in vs {
            let name = v
                .get("variant")
                .and_then(Value::as_str)
                .with_context(|| format!("{}: a variant without \"variant\"", source.display()))?;
            let mut m = v.get("test").cloned().unwrap_or(Value::Null);
            if let (Some(obj), Some(aps)) = (m.as_object_mut(), v.get("APS")) {
                obj.insert("APS".into(), aps.clone());
            }
            entries.push((name.to_string(), m));
        }
    }
    anyhow::ensure!(
        !entries.is_empty(),
        "{}: neither an \"agents\" object nor a \"variants\" list",
        source.display()
    );
    for s in sets.iter_mut() {
        let names = [Some(s.short_name()), s.agent()];
        if let Some((_, v)) = entries
            .iter()
            .find(|(k, _)| names.iter().flatten().any(|n| n == k))
        {
            s.summary = Some(v.clone());
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn set(path: &str, agent: &str) -> ResultsSet {
        let mut r = crate::testing::record(&[true], lhvln::Robot::Spot);
        r.extra.insert("agent".into(), agent.into());
        r.extra.insert("actions".into(), 10.into());
        r.extra.insert("agent_seconds".into(), 0.5.into());
        ResultsSet {
            path: path.into(),
            label: String::new(),
            records: vec![r],
            summary: None,
        }
    }

    #[test]
    fn labels_aps_and_summaries() {
        let mut sets = vec![
            set("out/results_oracle.jsonl", "oracle"),
            set("a/results_paper.jsonl", "fantasyvln-non_cot"),
            set("a/results_none.jsonl", "fantasyvln-non_cot"),
        ];
        label_sets(&mut sets);
        let labels: Vec<&str> = sets.iter().map(|s| s.label.as_str()).collect();
        assert_eq!(
            labels,
            [
                "oracle",
                "fantasyvln-non_cot (paper)",
                "fantasyvln-non_cot (none)"
            ]
        );
        assert_eq!(sets[0].aps(), Some(20.0));

        let q = json!({"agents": {"oracle": {"SR": 1.0, "ISR_ci": [0.9, 1.0]}}});
        attach_summary(&mut sets, &q, Path::new("q.json")).unwrap();
        assert_eq!(sets[0].summary.as_ref().unwrap()["ISR_ci"][0], 0.9);
        let a = json!({"variants": [{"variant": "none", "test": {"SR": 0.0}, "APS": 3.0}]});
        attach_summary(&mut sets, &a, Path::new("ablation.json")).unwrap();
        assert_eq!(sets[2].summary.as_ref().unwrap()["APS"], 3.0);
        assert!(sets[1].summary.is_none());
        let e = attach_summary(&mut sets, &json!({}), Path::new("x.json")).unwrap_err();
        assert!(format!("{e}").contains("x.json"), "{e}");
    }
}
