//! `fantasyvln quickstart`: the whole pipeline on the embedded simulator in one command —
//! generate an arena dataset (160 one-room houses x 4 tasks), prepare UM-CoT samples of 112 of
//! its training trajectories (template annotator, the shipped domain VAR tokenizer), fine-tune
//! the `tiny` preset from the shipped perception base with cross-mode alignment (the CoT
//! branches on every 4th iteration; two data-parallel ranks, threads of this process), and
//! evaluate `random` (eight seeded draws of each episode), `forward`, `oracle` and the trained
//! policy on the 128 test episodes, each ISR with its 95% bootstrap interval over episodes.
//!
//! The files: `builtin` (the tokenizer and perception base built into the binary), `data` (the
//! generated dataset and its samples), `config` (the training config and the policy's decoding
//! settings the flags give) and `evaluate` (one agent's evaluation and the metric table); this
//! one holds the command.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use lhvln::format::{Dataset, Split};
use serde_json::json;
use umcot::train::RunOptions;

mod builtin;
mod config;
mod data;
mod evaluate;

// Only what other commands use is re-exported (this is a binary crate: an unused re-export
// is a warning); the rest stays at its module's path.
pub use builtin::{base_adapter, ensure_base, vqvae_encoder, BASE_HELP, VQVAE_HELP};
pub use config::{alignment, quickstart_config, DecodingArgs, RanksArgs};
pub use data::{ensure_samples, DataArgs, DataPlan};
pub use evaluate::{cot_updates, eval_agent, metric_table, Policy, RANDOM_DRAWS};

/// Arguments of `fantasyvln quickstart`.
#[derive(clap::Args)]
pub struct Args {
    /// Output directory (dataset, samples, run, results); reused and resumed if present.
    #[arg(long, default_value = "out/quickstart")]
    out: PathBuf,
    /// Print one JSON object (`agents`, `train`) instead of the table.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    data: DataArgs,
    /// Training iterations (2000: chosen on a validation dataset, where 1000 left the stop
    /// decision unlearnt; docs/EXPERIMENTS.md).
    #[arg(long, default_value_t = 2000, value_parser = super::flags::steps)]
    steps: usize,
    #[arg(long, help = VQVAE_HELP)]
    vqvae: Option<PathBuf>,
    /// Alignment of the CoT branches: paper, mean or none.
    #[arg(long, default_value = "paper")]
    alignment: String,
    /// The CoT branches train on every k-th iteration, the non-CoT step alone in between
    /// (1: the paper's Algorithm 1 on every iteration; a four-mode iteration costs several
    /// non-CoT ones on a CPU).
    #[arg(long, default_value_t = 4)]
    cot_every: usize,
    #[command(flatten)]
    decoding: DecodingArgs,
    #[command(flatten)]
    ranks: RanksArgs,
    #[arg(long, default_value = "builtin", help = BASE_HELP)]
    base: String,
}

/// Runs `fantasyvln quickstart`.
pub fn run(mut args: Args) -> anyhow::Result<i32> {
    // Absolute, so that the run's config (the base's folder above all) and so its checkpoints
    // name the same files from any working directory.
    args.out =
        std::path::absolute(&args.out).with_context(|| format!("--out {}", args.out.display()))?;
    let t0 = Instant::now();
    let data = args.out.join("data");
    let say = |msg: String| {
        if !args.json {
            eprintln!("[{:>6.1}s] {msg}", t0.elapsed().as_secs_f64());
        }
    };

    // 1-2. Dataset and samples (every setting checked before anything is written).
    let vqvae = vqvae_encoder(args.vqvae.as_deref())?;
    let plan = args.data.plan(&vqvae)?;
    let options = args.decoding.options(args.data.seed)?;
    let samples = args.out.join("samples");
    let mut cfg = quickstart_config(
        &samples,
        &args.out.join("run"),
        args.steps,
        alignment(&args.alignment)?,
        base_adapter(&args.base, &args.out)?,
    );
    cfg.train.cot_every = args.cot_every;
    args.ranks.apply(&mut cfg)?;
    cfg.validate()?;
    ensure_base(&args.base, &args.out)?;
    plan.ensure(&data, &samples, !args.json, &say)?;

    // 3. Training.
    say(format!(
        "training the tiny preset for {} iterations (alignment {})",
        args.steps, args.alignment
    ));
    let report = args.ranks.train(
        &cfg,
        RunOptions {
            resume: true,
            progress: !args.json,
            stop_after: None,
            allow_config_change: false,
        },
    )?;
    let model_dir = report
        .model_dir
        .clone()
        .context("training wrote no checkpoint")?;
    say(format!(
        "loss {:.3} -> {:.3}",
        report.initial_loss, report.final_loss
    ));

    // 4. Evaluation on the test split (of the WiSE-FT policy unless `--wise 1`).
    let run_dir = args.out.join("run");
    let policy_dir = args
        .decoding
        .policy_dir(&model_dir, &args.decoding.wise_dir(&run_dir))?;
    if policy_dir != model_dir {
        say(format!(
            "policy: {} moved to {} of its way from the start (WiSE-FT, --wise), in {}",
            model_dir.display(),
            args.decoding.wise,
            policy_dir.display()
        ));
    }
    let policy = Policy {
        model_dir: &policy_dir,
        options,
    };
    let dataset = Dataset::open(&data)?;
    let episodes = dataset.episodes(Split::Test, false)?;
    let mut agents = BTreeMap::new();
    let mut table = Vec::new();
    let mut results = Vec::new();
    for name in ["random", "forward", "oracle", "fantasyvln"] {
        say(format!(
            "evaluating {name} on {} test episodes",
            episodes.len()
        ));
        let out = args.out.join(format!("results_{name}.jsonl"));
        let e = eval_agent(
            &data,
            &episodes,
            name,
            &policy,
            args.data.seed,
            &out,
            !args.json,
        )?;
        results.push(out);
        table.push((name, e.metrics, e.aps));
        agents.insert(name.to_string(), e.to_json()?);
    }
    let cot_updates = cot_updates(&report.metrics)?;
    if args.json {
        let out = json!({
            "agents": agents,
            "train": {
                "steps": report.steps,
                "initial_loss": report.initial_loss,
                "final_loss": report.final_loss,
                "cot_every": args.cot_every,
                "cot_updates": cot_updates,
                "wise": args.decoding.wise,
                "ranks": args.ranks.ranks,
            },
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        print!("{}", metric_table(&table));
        for (name, v) in &agents {
            if let Some(ci) = v["ISR_ci"].as_array() {
                let draws = match v["draws"].as_u64() {
                    Some(n) if n > 1 => format!(" (the mean of {n} seeded draws of each)"),
                    _ => String::new(),
                };
                println!(
                    "{name:<24} ISR 95% interval over episodes: [{:.1}, {:.1}]{draws}",
                    100.0 * ci[0].as_f64().unwrap_or(f64::NAN),
                    100.0 * ci[1].as_f64().unwrap_or(f64::NAN)
                );
            }
        }
        println!(
            "CoT branches trained on {cot_updates} of {} iterations (every {})",
            report.steps, args.cot_every
        );
        println!(
            "train: {} iterations, loss {:.3} -> {:.3}; everything is under {} ({:.0} s)",
            report.steps,
            report.initial_loss,
            report.final_loss,
            args.out.display(),
            t0.elapsed().as_secs_f64()
        );
    }
    let summary = json!({ "agents": agents });
    let files = super::report::ReportFiles {
        runs: &[args.out.join("run")],
        results: &results,
        data: Some(&data),
        summary: Some((&summary, Path::new("the quickstart's agents"))),
    };
    super::report::report_at_end(&args.out, &files, "fantasyvln quickstart", args.json)?;
    Ok(0)
}
