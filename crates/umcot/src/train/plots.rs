//! PNG curves of a run's `metrics.jsonl`: loss (total and per mode), action accuracy per mode,
//! and the CoT branches' divergence from the non-CoT targets, smoothed over a short window.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use plot::{save_png, smooth, Chart, Series};

use super::trainer::StepRecord;

/// Width and height of the written charts.
const SIZE: (u32, u32) = (800, 480);

/// Reads every record of a metrics file; a line that does not parse is an error naming it.
pub fn read_metrics(path: &Path) -> Result<Vec<StepRecord>> {
    lhvln::format::io::read_jsonl(path)
}

/// The smoothing window for `n` steps: about 2% of the run, at least 1.
fn window(n: usize) -> usize {
    (n / 50).max(1)
}

/// Per-mode series of one field, smoothed.
fn per_mode(
    recs: &[StepRecord],
    field: impl Fn(&super::algorithm::ModeStats) -> Option<f64>,
) -> Vec<Series> {
    let mut by_mode: BTreeMap<&str, Vec<(f64, f64)>> = BTreeMap::new();
    for r in recs {
        for (m, s) in &r.modes {
            if let Some(v) = field(s) {
                by_mode.entry(m).or_default().push((r.step as f64, v));
            }
        }
    }
    let w = window(recs.len());
    by_mode
        .into_iter()
        .map(|(m, pts)| Series::new(m, smooth(&pts, w)))
        .collect()
}

/// Writes `loss.png`, `action_accuracy.png` and, when the run measured them, `stop_recall.png`
/// and `alignment.png` into `dir`; returns the files written.
pub fn write_plots(metrics: &Path, dir: &Path) -> Result<Vec<PathBuf>> {
    let recs = read_metrics(metrics)?;
    if recs.is_empty() {
        return Ok(vec![]);
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let w = window(recs.len());
    let mut written = Vec::new();

    let total: Vec<(f64, f64)> = recs.iter().map(|r| (r.step as f64, r.loss)).collect();
    let mut loss = Chart::new(
        format!("training loss (moving average of {w})"),
        "iteration",
        "loss",
    )
    .with_series(Series::new("total", smooth(&total, w)));
    for s in per_mode(&recs, |s| Some(s.loss)) {
        loss = loss.with_series(s);
    }
    loss.log_y = true;
    written.push(save(&loss, &dir.join("loss.png"))?);

    let mut acc = Chart::new(
        format!("action-token accuracy (moving average of {w})"),
        "iteration",
        "accuracy",
    );
    for s in per_mode(&recs, |s| Some(s.action_acc)) {
        acc = acc.with_series(s);
    }
    written.push(save(&acc, &dir.join("action_accuracy.png"))?);

    let stop = Chart::new(
        format!("stop recall: stop targets predicted stop (moving average of {w})"),
        "iteration",
        "recall",
    );
    let stop_series = per_mode(&recs, |s| s.stop_recall);
    written.extend(save_if_any(
        stop,
        stop_series,
        &dir.join("stop_recall.png"),
    )?);

    let kl = Chart::new(
        format!("KL(non-CoT targets || CoT branch) on actions (moving average of {w})"),
        "iteration",
        "KL (nats)",
    );
    let kl_series = per_mode(&recs, |s| s.align_kl);
    written.extend(save_if_any(kl, kl_series, &dir.join("alignment.png"))?);
    Ok(written)
}

/// Saves `chart` with `series` to `path` unless there is no series (a figure the run did not
/// measure).
fn save_if_any(mut chart: Chart, series: Vec<Series>, path: &Path) -> Result<Option<PathBuf>> {
    if series.is_empty() {
        return Ok(None);
    }
    for s in series {
        chart = chart.with_series(s);
    }
    save(&chart, path).map(Some)
}

fn save(chart: &Chart, path: &Path) -> Result<PathBuf> {
    save_png(chart, SIZE.0, SIZE.1, path)?;
    Ok(path.to_path_buf())
}
