//! `fantasyvln metrics RESULTS.jsonl`: the LH-VLN metrics of a results file, as a table
//! (percent, NE in metres) or as JSON keyed by bucket (rates as fractions).

use std::path::PathBuf;

use anyhow::Context;
use lhvln::metrics::{compute_buckets, format_table, IsrMode};
use lhvln::results::read_results;
use lhvln::EpisodeKind;

/// Arguments of `fantasyvln metrics`.
#[derive(clap::Args)]
pub struct Args {
    /// A results file (one episode record per line).
    results: PathBuf,
    /// Print one JSON object keyed by bucket (`SR OSR SPL NE ISR CSR CGT TAR score episodes`).
    #[arg(long)]
    json: bool,
    /// ISR averaging: `micro` as the official code computes it, `macro` as the paper defines it.
    #[arg(long, value_enum, default_value_t = IsrArg::Micro)]
    isr: IsrArg,
    /// Also give the 95% bootstrap interval of the ISR over episodes (all episodes, resampled
    /// with this seed; the quickstart's `ISR_ci`): a line after the table, or `ISR_ci` in the
    /// `result` bucket of the JSON.
    #[arg(long, value_name = "SEED")]
    ci: Option<u64>,
}

/// ISR averaging on the command line.
#[derive(Clone, Copy, clap::ValueEnum)]
pub enum IsrArg {
    /// Successful subtasks over all subtasks (official code).
    Micro,
    /// Mean of per-episode fractions (paper, Eq. 2).
    Macro,
}

impl From<IsrArg> for IsrMode {
    fn from(a: IsrArg) -> IsrMode {
        match a {
            IsrArg::Micro => IsrMode::Micro,
            IsrArg::Macro => IsrMode::Macro,
        }
    }
}

/// Prints the buckets of `records` as a table or as JSON; with `ci_seed`, also the ISR's 95%
/// bootstrap interval over all episodes (a line after the table, `ISR_ci` in the JSON's
/// `result` bucket).
pub fn print_buckets(
    records: &[lhvln::EpisodeRecord],
    json: bool,
    isr: IsrMode,
    ci_seed: Option<u64>,
) -> anyhow::Result<()> {
    note_unreachable(records);
    let buckets = compute_buckets(records, isr);
    let ci = ci_seed.map(|seed| (seed, lhvln::interval::isr_interval(records, isr, seed)));
    if json {
        let mut v = serde_json::to_value(&buckets).context("serialising metrics")?;
        if let Some((_, ci)) = ci {
            v["result"]["ISR_ci"] = serde_json::json!(ci);
        }
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        print!("{}", format_table(&buckets));
        if let Some((seed, ci)) = ci {
            // Records sharing an id are draws of one episode, resampled together.
            let episodes = lhvln::interval::subtask_counts(records).len();
            let lh = records.iter().filter(|r| r.kind == EpisodeKind::Lh).count();
            let draws = if lh > episodes {
                format!(", {lh} records as their draws")
            } else {
                String::new()
            };
            println!(
                "ISR 95% interval over the {episodes} episodes{draws} (bootstrap, seed {seed}): [{:.2}, {:.2}]",
                100.0 * ci[0],
                100.0 * ci[1]
            );
        }
    }
    Ok(())
}

/// Says on stderr which records hold an unreachable (`null`, infinite) distance: NE, TAR and the
/// score of their buckets are then undefined (`null` in JSON, `inf`/`NaN` in the table), as
/// in LH-VLN's `NavigationMetrics`, rather than silently so.
fn note_unreachable(records: &[lhvln::EpisodeRecord]) {
    let ids: Vec<&str> = records
        .iter()
        .filter(|r| {
            r.navigation_errors
                .iter()
                .chain(&r.gt_path)
                .any(|d| !d.is_finite())
        })
        .map(|r| r.episode.as_str())
        .collect();
    if !ids.is_empty() {
        let shown: Vec<&str> = ids.iter().take(5).copied().collect();
        eprintln!(
            "note: {} record(s) hold an unreachable (null) distance ({}{}): NE, TAR and the score \
             of their buckets are undefined, as upstream",
            ids.len(),
            shown.join(", "),
            if ids.len() > shown.len() { ", ..." } else { "" }
        );
    }
}

/// Runs `fantasyvln metrics`.
pub fn run(args: Args) -> anyhow::Result<i32> {
    let records = read_results(&args.results)?;
    print_buckets(&records, args.json, args.isr.into(), args.ci)?;
    Ok(0)
}
