//! The training curves of a run's `metrics.jsonl` (one JSON object per iteration, as the trainer
//! writes it) as inline SVG charts: loss per mode, action accuracy, stop recall, the alignment
//! term and its KL, the learning rate and throughput.
//!
//! Fields are read by name (`loss`, `modes.<mode>.action_acc`, ...), so a file with fewer or
//! more fields still draws what it has; a chart whose fields are absent is listed as not
//! measured. Curves are smoothed with the trainer's PNG window (about 2% of the run).

use std::collections::BTreeMap;
use std::path::Path;

use plot::{smooth, Series};
use serde_json::Value;

use crate::svg::LineChart;

/// Chart size in CSS pixels.
const SIZE: (u32, u32) = (400, 230);

/// Where a chart's values come from: top-level fields (one series each) and per-mode fields
/// (`modes.<mode>.<field>`, one series per mode).
struct Spec {
    title: &'static str,
    y_label: &'static str,
    top: &'static [(&'static str, &'static str)],
    per_mode: Option<&'static str>,
    log_y: bool,
    /// A rate in [0, 1] (drawn on that range).
    rate: bool,
}

const SPECS: &[Spec] = &[
    Spec {
        title: "loss (total and per mode)",
        y_label: "loss",
        top: &[("loss", "total")],
        per_mode: Some("loss"),
        log_y: true,
        rate: false,
    },
    Spec {
        title: "action-token accuracy",
        y_label: "accuracy",
        top: &[],
        per_mode: Some("action_acc"),
        log_y: false,
        rate: true,
    },
    Spec {
        title: "stop recall (stop targets predicted stop)",
        y_label: "recall",
        top: &[],
        per_mode: Some("stop_recall"),
        log_y: false,
        rate: true,
    },
    Spec {
        title: "alignment term (soft CE to non-CoT targets)",
        y_label: "soft CE",
        top: &[("align", "mean")],
        per_mode: Some("align"),
        log_y: false,
        rate: false,
    },
    Spec {
        title: "alignment KL(non-CoT || CoT branch)",
        y_label: "KL (nats)",
        top: &[("align_kl", "mean")],
        per_mode: Some("align_kl"),
        log_y: false,
        rate: false,
    },
    Spec {
        title: "learning rate",
        y_label: "lr",
        top: &[("lr", "lr")],
        per_mode: None,
        log_y: false,
        rate: false,
    },
    Spec {
        title: "throughput",
        y_label: "samples/s",
        top: &[("samples_per_s", "samples/s")],
        per_mode: None,
        log_y: false,
        rate: false,
    },
];

/// Reads every line of a metrics file as a JSON object; a bad line is an error naming it.
pub fn read_lines(path: &Path) -> anyhow::Result<Vec<Value>> {
    let recs: Vec<Value> = lhvln::format::io::read_jsonl(path)?;
    if let Some(i) = recs.iter().position(|v| !v.is_object()) {
        anyhow::bail!("{}: record {} is not a JSON object", path.display(), i + 1);
    }
    Ok(recs)
}

/// The x of a record: its `step` field, else its position (1-based).
fn step_of(rec: &Value, i: usize) -> f64 {
    rec.get("step")
        .and_then(Value::as_f64)
        .unwrap_or((i + 1) as f64)
}

/// The modes in the order the page lists them; other modes follow alphabetically.
const MODE_ORDER: [&str; 4] = ["non_cot", "t_cot", "v_cot", "mm_cot"];

/// Palette index of a series: top-level figures take the first colour, each mode its own, the
/// same in every chart.
fn palette_index(name: &str, is_mode: bool) -> usize {
    if !is_mode {
        return 0;
    }
    MODE_ORDER.iter().position(|m| *m == name).map_or(
        1 + MODE_ORDER.len() + (lhvln::fnv1a(name) % 3) as usize,
        |k| k + 1,
    )
}

/// The series of one chart (smoothed with `window`) with their palette indices.
fn series_of(spec: &Spec, recs: &[Value], window: usize) -> Vec<(Series, usize)> {
    let mut out = Vec::new();
    for (field, name) in spec.top {
        let pts: Vec<(f64, f64)> = recs
            .iter()
            .enumerate()
            .filter_map(|(i, r)| Some((step_of(r, i), r.get(*field)?.as_f64()?)))
            .collect();
        if !pts.is_empty() {
            out.push((
                Series::new(*name, smooth(&pts, window)),
                palette_index(name, false),
            ));
        }
    }
    if let Some(field) = spec.per_mode {
        let mut by_mode: BTreeMap<&str, Vec<(f64, f64)>> = BTreeMap::new();
        for (i, r) in recs.iter().enumerate() {
            let Some(modes) = r.get("modes").and_then(Value::as_object) else {
                continue;
            };
            for (m, s) in modes {
                if let Some(v) = s.get(field).and_then(Value::as_f64) {
                    by_mode.entry(m).or_default().push((step_of(r, i), v));
                }
            }
        }
        let mut modes: Vec<(&str, Vec<(f64, f64)>)> = by_mode.into_iter().collect();
        modes.sort_by_key(|(m, _)| MODE_ORDER.iter().position(|o| o == m).unwrap_or(usize::MAX));
        for (m, pts) in modes {
            out.push((Series::new(m, smooth(&pts, window)), palette_index(m, true)));
        }
    }
    out
}

/// The charts of a run's records, and the titles of those it did not measure.
pub fn charts(recs: &[Value]) -> (Vec<LineChart>, Vec<&'static str>) {
    let window = (recs.len() / 50).max(1);
    let mut drawn = Vec::new();
    let mut missing = Vec::new();
    for spec in SPECS {
        let label = if window > 1 {
            format!("iteration (moving average of {window})")
        } else {
            "iteration".to_string()
        };
        let mut c = LineChart::new(spec.title, &label, spec.y_label, SIZE.0, SIZE.1);
        for (series, k) in series_of(spec, recs, window) {
            c.series.push(series);
            c.colors.push(crate::svg::color(k));
        }
        c.log_y = spec.log_y;
        c.y_from_zero = !spec.log_y;
        c.y_fixed = spec.rate.then_some((0.0, 1.0));
        if c.has_data() {
            drawn.push(c);
        } else {
            missing.push(spec.title);
        }
    }
    (drawn, missing)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn draws_what_the_file_has() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("metrics.jsonl");
        let mut text = String::new();
        for step in 1..=20 {
            let r = json!({"step": step, "lr": 1e-3, "loss": 3.0 / step as f64,
                "modes": {"non_cot": {"loss": 1.0, "action_acc": 0.5, "stop_recall": null},
                          "t_cot": {"loss": 2.0, "action_acc": 0.25, "align_kl": 0.1}},
                "samples_per_s": 12.0});
            text.push_str(&format!("{r}\n"));
        }
        std::fs::write(&p, &text).unwrap();
        let recs = read_lines(&p).unwrap();
        let (drawn, missing) = charts(&recs);
        let titles: Vec<&str> = drawn.iter().map(|c| c.title.as_str()).collect();
        assert_eq!(
            titles,
            [
                "loss (total and per mode)",
                "action-token accuracy",
                "alignment KL(non-CoT || CoT branch)",
                "learning rate",
                "throughput"
            ]
        );
        let names: Vec<&str> = drawn[0].series.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["total", "non_cot", "t_cot"]);
        // A mode keeps its colour from chart to chart.
        assert_eq!(drawn[0].colors[2], drawn[1].colors[1]);
        assert_eq!(missing.len(), 2, "{missing:?}");

        // The longest run stays within the stated weight of its curves.
        let long: Vec<Value> = (1..=20_000)
            .map(|step| {
                let m = json!({"loss": 1.0 / step as f64, "action_acc": 0.5, "stop_recall": 0.25,
                               "align": 0.125, "align_kl": 0.0625});
                json!({"step": step, "lr": 1e-3, "loss": 2.0 / step as f64, "align": 0.1,
                       "align_kl": 0.01, "samples_per_s": 10.0 + (step % 7) as f64,
                       "modes": {"non_cot": m, "t_cot": m, "v_cot": m, "mm_cot": m}})
            })
            .collect();
        let bytes: usize = charts(&long).0.iter().map(|c| c.render().len()).sum();
        assert!(bytes <= crate::RUN_BUDGET_BYTES, "{bytes} bytes of curves");

        std::fs::write(&p, format!("{text}{{oops\n")).unwrap();
        let e = format!("{:#}", read_lines(&p).unwrap_err());
        assert!(e.contains("metrics.jsonl line 21"), "{e}");
        std::fs::write(&p, format!("{text}[1]\n")).unwrap();
        let e = format!("{:#}", read_lines(&p).unwrap_err());
        assert!(e.contains("record 21 is not a JSON object"), "{e}");
    }
}
