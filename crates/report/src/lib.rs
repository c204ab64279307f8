//! report: a run and its episodes as one self-contained static HTML page (`fantasyvln report`).
//!
//! The page holds, with every image inlined as a data URI and every chart as inline SVG (nothing
//! is fetched at view time; a few lines of inline script filter the episode list):
//!
//! - the metric table of every results file side by side, per bucket (`result`, `2`/`3`/`4`
//!   subtasks, `spot`/`stretch`, `step`), with APS and any interval a summary carries
//!   ([`table`]);
//! - the training curves of `RUN/metrics.jsonl` ([`curves`]);
//! - per episode: the instruction and subtasks with how each ended, the top-down map with the
//!   expert and agent paths and the stops, the distance to the current target over time, the
//!   left/front/right views with the action taken, and the reasoning of explicit CoT calls with
//!   the imagined views next to the real ones ([`episode`]). On the embedded simulator's
//!   datasets the recorded actions are replayed ([`replay`]); LH-VLN task folders show the
//!   expert's path and views.
//!
//! The crate reads results, metrics and dataset files only; decoding imagined views is the
//! caller's [`cot::Imagination`].
//!
//! Page weight: views are rendered at [`ReportOptions::view_px`] (96) pixels, the three of a
//! step as one JPEG; at most [`ReportOptions::max_steps`] (12) steps and
//! [`ReportOptions::max_episodes`] (8) episodes per results file are shown, and the page stops
//! adding episodes at [`ReportOptions::max_bytes`] (8 MB). With the defaults an episode weighs at
//! most [`EPISODE_BUDGET_BYTES`] plus [`CALL_BUDGET_BYTES`] per CoT call shown, a run's training
//! curves [`RUN_BUDGET_BYTES`], and the rest of the page [`BASE_BUDGET_BYTES`].

#![warn(missing_docs)]

pub mod cot;
pub mod curves;
pub mod episode;
pub mod html;
pub mod images;
pub mod inputs;
pub mod map;
pub mod page;
pub mod replay;
pub mod select;
pub mod source;
pub mod svg;
pub mod table;

/// Records for the unit tests.
#[cfg(test)]
pub(crate) mod testing {
    use lhvln::{EpisodeKind, EpisodeRecord, Robot};

    /// An LH record of `robot` with these subtask outcomes (every subtask 10 steps, 0.5 m NE).
    pub fn record(successes: &[bool], robot: Robot) -> EpisodeRecord {
        let n = successes.len();
        EpisodeRecord {
            episode: "e".into(),
            kind: EpisodeKind::Lh,
            robot,
            successes: successes.to_vec(),
            oracle_successes: vec![true; n],
            navigation_steps: vec![10; n],
            navigation_errors: vec![0.5; n],
            gt_step: vec![8; n],
            gt_path: vec![3.0; n],
            extra: Default::default(),
        }
    }
}

use std::fmt::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;

use crate::cot::Imagination;
use crate::episode::{render_episode, EpisodeInput};
use crate::html::esc;
pub use crate::inputs::ResultsSet;
use crate::source::DataSource;

/// Bytes one episode may add to the page with the default options (96-px views, 12 steps):
/// 12 view strips of at most 14 KB (textured views as 65% JPEG, base64), the map (up to 40 KB)
/// and the distance chart and text (up to 20 KB).
pub const EPISODE_BUDGET_BYTES: usize = 230_000;
/// Bytes each explicit CoT call shown adds at most: its reasoning text (the policy keeps up to
/// 4000 characters) and up to five imagined and five real 96-px views.
pub const CALL_BUDGET_BYTES: usize = 60_000;
/// Bytes of everything but the episodes and the training curves (style, script, header, metric
/// table, episode list).
pub const BASE_BUDGET_BYTES: usize = 60_000;
/// Bytes of one run's training curves at most: seven charts of up to five series of at most 300
/// points each.
pub const RUN_BUDGET_BYTES: usize = 130_000;

/// What the page shows and how heavy it may get.
#[derive(Debug, Clone)]
pub struct ReportOptions {
    /// Title of the page.
    pub title: String,
    /// Episodes shown per results file (in file order).
    pub max_episodes: usize,
    /// Steps shown per episode (stops, first and last state, evenly spaced others).
    pub max_steps: usize,
    /// Model calls shown per episode (explicit CoT modes).
    pub max_calls: usize,
    /// Side of a view in pixels.
    pub view_px: u32,
    /// JPEG quality of the views (1-100).
    pub jpeg_quality: u8,
    /// The page stops adding episodes once it would exceed this many bytes.
    pub max_bytes: usize,
}

impl Default for ReportOptions {
    fn default() -> Self {
        ReportOptions {
            title: "fantasyvln report".into(),
            max_episodes: 8,
            max_steps: 12,
            max_calls: 6,
            view_px: 96,
            jpeg_quality: 65,
            max_bytes: 8_000_000,
        }
    }
}

impl ReportOptions {
    /// Checks the settings (sizes at least 1, quality in 1..=100), naming the bad one.
    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.view_px >= 16 && self.view_px <= 512,
            "view size {} px must lie in 16..=512",
            self.view_px
        );
        anyhow::ensure!(
            (1..=100).contains(&self.jpeg_quality),
            "JPEG quality {} must lie in 1..=100",
            self.jpeg_quality
        );
        anyhow::ensure!(
            self.max_steps >= 2,
            "steps shown per episode ({}) must be at least 2",
            self.max_steps
        );
        anyhow::ensure!(
            self.max_calls >= 1,
            "calls shown per episode ({}) must be at least 1",
            self.max_calls
        );
        Ok(())
    }
}

/// Where the page's figures come from.
pub struct Inputs<'a> {
    /// Training run directories (each holds `metrics.jsonl`), one curve section each.
    pub runs: Vec<PathBuf>,
    /// The results files, labelled (see [`inputs::label_sets`]).
    pub sets: Vec<ResultsSet>,
    /// The dataset the results were evaluated on.
    pub data: Option<PathBuf>,
    /// Decodes imagined views (V-CoT / MM-CoT records), if the caller has a tokenizer.
    pub imagination: Option<&'a dyn Imagination>,
    /// The command that made the page, shown in its header.
    pub command: Option<String>,
}

/// A built page.
#[derive(Debug, Clone)]
pub struct Report {
    /// The HTML document.
    pub html: String,
    /// Episodes drawn.
    pub episodes: usize,
    /// Episodes left out by the byte budget.
    pub left_out: usize,
}

/// Builds the page.
pub fn build(inputs: &Inputs, opts: &ReportOptions) -> anyhow::Result<Report> {
    opts.validate()?;
    let mut data = match &inputs.data {
        Some(d) => Some(DataSource::open(d).with_context(|| format!("--data {}", d.display()))?),
        None => None,
    };
    let mut meta = Vec::new();
    if let Some(c) = &inputs.command {
        meta.push(format!("made by <code>{}</code>", esc(c)));
    }
    for s in &inputs.sets {
        meta.push(format!(
            "results <b>{}</b>: <code>{}</code> ({} episodes)",
            esc(&s.label),
            esc(&s.path.display().to_string()),
            s.records.len()
        ));
    }
    for r in &inputs.runs {
        meta.push(format!(
            "run <code>{}</code>",
            esc(&r.display().to_string())
        ));
    }
    if let Some(d) = &data {
        meta.push(format!(
            "data <code>{}</code> ({})",
            esc(&d.root().display().to_string()),
            if d.is_sim() {
                "embedded simulator: episodes replayed"
            } else {
                "LH-VLN task folders: the expert's paths and views"
            }
        ));
    }
    let mut html = page::head(&opts.title, &meta);
    if !inputs.sets.is_empty() {
        html.push_str(&page::section(
            "metrics-section",
            "Metrics (rates in %, NE in metres, best in bold)",
            &table::metric_table(&inputs.sets),
        ));
    }
    for run in &inputs.runs {
        html.push_str(&training(run, inputs.runs.len() > 1)?);
    }

    // Episodes.
    let mut sections = String::new();
    let mut rows = String::new();
    let mut shown = 0usize;
    let mut left_out = 0usize;
    let mut max_subtasks = 0usize;
    let mut index = 0usize;
    for (set_i, set) in inputs.sets.iter().enumerate() {
        for r in set.records.iter().take(opts.max_episodes) {
            if html.len() + sections.len() + rows.len() >= opts.max_bytes {
                left_out += 1;
                continue;
            }
            let input = EpisodeInput {
                index,
                set: set_i,
                label: &set.label,
                record: r,
            };
            let e = render_episode(&input, data.as_mut(), opts, inputs.imagination)
                .with_context(|| format!("{}: episode {:?}", set.path.display(), r.episode))?;
            if html.len() + sections.len() + rows.len() + e.section.len() > opts.max_bytes {
                left_out += 1;
                continue;
            }
            index += 1;
            shown += 1;
            max_subtasks = max_subtasks.max(r.successes.len());
            sections.push_str(&e.section);
            rows.push_str(&e.row);
        }
    }
    if shown > 0 || left_out > 0 {
        let labels: Vec<String> = inputs.sets.iter().map(|s| s.label.clone()).collect();
        let mut body = page::filters(&labels, max_subtasks);
        let total: usize = inputs.sets.iter().map(|s| s.records.len()).sum();
        let _ = write!(
            body,
            r#"<p class="meta">{shown} of {total} episodes drawn (at most {} per results file{}).</p>"#,
            opts.max_episodes,
            if left_out > 0 {
                format!(
                    "; {left_out} left out to keep the page under {} bytes",
                    opts.max_bytes
                )
            } else {
                String::new()
            }
        );
        body.push_str(&page::episode_list(&rows));
        body.push_str(&sections);
        html.push_str(&page::section("episodes", "Episodes", &body));
    }
    html.push_str(&page::tail(&format!(
        "Views at {} px, at most {} steps and {} CoT calls per episode; self-contained (no network at view time).",
        opts.view_px, opts.max_steps, opts.max_calls
    )));
    Ok(Report {
        html,
        episodes: shown,
        left_out,
    })
}

/// The training section of a run directory (titled with the run's folder name when `named`).
fn training(run: &Path, named: bool) -> anyhow::Result<String> {
    let path = run.join("metrics.jsonl");
    let recs = curves::read_lines(&path).with_context(|| format!("--run {}", run.display()))?;
    let (charts, missing) = curves::charts(&recs);
    let mut body = format!(
        r#"<p class="meta">{} iterations from <code>{}</code></p><div class="charts">"#,
        recs.len(),
        esc(&path.display().to_string())
    );
    for c in &charts {
        body.push_str(&c.render());
    }
    body.push_str("</div>");
    if !missing.is_empty() {
        let _ = write!(
            body,
            r#"<p class="meta">not measured in this run: {}</p>"#,
            esc(&missing.join("; "))
        );
    }
    let name = run
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    let (id, title) = if named {
        (
            format!("training-{}", esc(&name)),
            format!("Training: {name}"),
        )
    } else {
        ("training".to_string(), "Training".to_string())
    };
    Ok(page::section(&id, &title, &body))
}

/// Writes the page atomically to `path`.
pub fn write(path: &Path, report: &Report) -> anyhow::Result<()> {
    lhvln::format::io::write_atomic(path, report.html.as_bytes())
}
