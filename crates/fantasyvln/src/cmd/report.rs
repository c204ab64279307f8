//! `fantasyvln report`: a run and its episodes as one self-contained HTML page (the `report`
//! crate), with the VAR tokenizer as the decoder of imagined views when `--vqvae` is given.
//! `quickstart` and `ablation` call [`write_report`] at their end.

use std::path::{Path, PathBuf};

use anyhow::Context;
use image::RgbImage;
use report::cot::Imagination;
use report::inputs::{attach_summary, label_sets};
use report::{Inputs, ReportOptions, ResultsSet};
use umcot::vcot::VAR_PATCH_NUMS;

/// Arguments of `fantasyvln report`.
#[derive(clap::Args)]
pub struct Args {
    /// A training run directory (its `metrics.jsonl` gives the curves); repeat for several.
    #[arg(long)]
    run: Vec<PathBuf>,
    /// Results files (`eval --out`), compared side by side; repeat or list several.
    #[arg(long, num_args = 1..)]
    results: Vec<PathBuf>,
    /// The dataset the results were evaluated on: the embedded simulator's datasets are
    /// replayed (maps, views, distances); LH-VLN task folders give the expert's path and views.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Output HTML file.
    #[arg(long, default_value = "report.html")]
    out: PathBuf,
    /// A summary JSON naming the results files' agents or variants (`quickstart --json`
    /// output, `ablation.json`): its APS and intervals (`ISR_ci`, ...) join the table.
    #[arg(long)]
    summary: Option<PathBuf>,
    /// Episodes drawn per results file (in file order).
    #[arg(long, default_value_t = ReportOptions::default().max_episodes, value_parser = super::flags::count)]
    episodes: usize,
    /// Steps drawn per episode (every stop, the first and last state, evenly spaced others).
    #[arg(long, default_value_t = ReportOptions::default().max_steps, value_parser = super::flags::count)]
    steps: usize,
    /// Model calls drawn per episode (explicit CoT records).
    #[arg(long, default_value_t = ReportOptions::default().max_calls, value_parser = super::flags::count)]
    calls: usize,
    /// Side of a view on the page, in pixels.
    #[arg(long, default_value_t = ReportOptions::default().view_px)]
    view_px: u32,
    /// The page stops adding episodes once it would exceed this many bytes.
    #[arg(long, default_value_t = ReportOptions::default().max_bytes)]
    max_bytes: usize,
    /// The VAR tokenizer that decodes the imagined views of V-CoT / MM-CoT records.
    #[arg(long)]
    vqvae: Option<PathBuf>,
}

/// The VAR tokenizer as the page's decoder of imagined views.
struct VarImagination {
    vae: var::VqVae,
}

impl Imagination for VarImagination {
    fn decode(&self, tokens: &[u32]) -> anyhow::Result<RgbImage> {
        // Tokens of scales 1..=k concatenated: 1, 5, 14, 30, ... of them.
        let mut per_scale = Vec::new();
        let mut at = 0usize;
        for &p in &VAR_PATCH_NUMS {
            if at == tokens.len() {
                break;
            }
            let end = at + p * p;
            anyhow::ensure!(
                end <= tokens.len(),
                "not VAR scales 1..k concatenated (1, 5, 14, 30, 55, ... tokens): samples that keep only some scales (prepare's default, scale 4 alone) cannot be decoded"
            );
            per_scale.push(tokens[at..end].to_vec());
            at = end;
        }
        anyhow::ensure!(
            at == tokens.len() && at > 0,
            "{} tokens: VAR's schedule holds 1 to {at} tokens",
            tokens.len()
        );
        let k = per_scale.len();
        let mut imgs = self.vae.decode_tokens(&[per_scale], k)?;
        imgs.pop().context("the decoder returned no image")
    }
}

/// The files a page is built from.
pub struct ReportFiles<'a> {
    /// Training run directories.
    pub runs: &'a [PathBuf],
    /// Results files.
    pub results: &'a [PathBuf],
    /// The dataset they were evaluated on.
    pub data: Option<&'a Path>,
    /// A summary naming their agents or variants, and where it came from (for errors).
    pub summary: Option<(&'a serde_json::Value, &'a Path)>,
}

/// Builds the page from `files` and writes it to `out`; `command` is shown in its header.
pub fn write_report(
    out: &Path,
    files: &ReportFiles,
    opts: &ReportOptions,
    imagination: Option<&dyn Imagination>,
    command: String,
) -> anyhow::Result<report::Report> {
    let mut sets = files
        .results
        .iter()
        .map(|p| ResultsSet::read(p))
        .collect::<anyhow::Result<Vec<_>>>()?;
    label_sets(&mut sets);
    if let Some((s, source)) = files.summary {
        attach_summary(&mut sets, s, source)?;
    }
    let inputs = Inputs {
        runs: files.runs.to_vec(),
        sets,
        data: files.data.map(Path::to_path_buf),
        imagination,
        command: Some(command),
    };
    let page = report::build(&inputs, opts)?;
    report::write(out, &page)?;
    Ok(page)
}

/// Runs `fantasyvln report`.
pub fn run(args: Args) -> anyhow::Result<i32> {
    anyhow::ensure!(
        !args.run.is_empty() || !args.results.is_empty(),
        "nothing to report: give --run RUN and/or --results R.jsonl"
    );
    let opts = ReportOptions {
        max_episodes: args.episodes,
        max_steps: args.steps,
        max_calls: args.calls,
        view_px: args.view_px,
        max_bytes: args.max_bytes,
        ..ReportOptions::default()
    };
    opts.validate()?;
    let summary = match &args.summary {
        Some(p) => Some((
            lhvln::format::io::read_json::<serde_json::Value>(p)?,
            p.clone(),
        )),
        None => None,
    };
    let imagination = match &args.vqvae {
        Some(p) => Some(VarImagination {
            vae: var::VqVae::load(p, &candle_core::Device::Cpu)
                .with_context(|| format!("--vqvae {}", p.display()))?,
        }),
        None => None,
    };
    let command: Vec<String> = std::iter::once("fantasyvln".to_string())
        .chain(std::env::args().skip(1))
        .collect();
    let files = ReportFiles {
        runs: &args.run,
        results: &args.results,
        data: args.data.as_deref(),
        summary: summary.as_ref().map(|(v, p)| (v, p.as_path())),
    };
    let page = write_report(
        &args.out,
        &files,
        &opts,
        imagination.as_ref().map(|i| i as &dyn Imagination),
        command.join(" "),
    )?;
    println!(
        "wrote {} ({} bytes, {} episodes{})",
        args.out.display(),
        page.html.len(),
        page.episodes,
        if page.left_out > 0 {
            format!(", {} left out by --max-bytes", page.left_out)
        } else {
            String::new()
        }
    );
    Ok(0)
}

/// The page `quickstart` and `ablation` write at their end: `dir/report.html` from their runs,
/// results files, dataset and summary (`{"agents": ..}` or `{"variants": ..}`), with the default
/// budget. Prints its path (to stderr when stdout carries JSON).
pub fn report_at_end(
    dir: &Path,
    files: &ReportFiles,
    command: &str,
    json: bool,
) -> anyhow::Result<PathBuf> {
    let out = dir.join("report.html");
    let page = write_report(
        &out,
        files,
        &ReportOptions::default(),
        None,
        command.to_string(),
    )
    .context("writing the report page")?;
    let line = format!(
        "report: {} ({} episodes, {} bytes)",
        out.display(),
        page.episodes,
        page.html.len()
    );
    if json {
        eprintln!("{line}");
    } else {
        println!("{line}");
    }
    Ok(out)
}
