//! `fantasyvln train`: UM-CoT training with cross-mode alignment from a TOML config.

use std::path::PathBuf;

use umcot::train::{train, RunOptions, TrainConfig};

/// Arguments of `fantasyvln train`.
#[derive(clap::Args)]
pub struct Args {
    /// The training config (TOML: `[model]`, `[data]`, `[train]`; see README).
    #[arg(long)]
    config: PathBuf,
    /// Continue from the newest checkpoint under `train.out`.
    #[arg(long)]
    resume: bool,
    /// With --resume: continue even if the config or the sample store differ from the run's
    /// (`run.json`); each difference is printed.
    #[arg(long, requires = "resume")]
    allow_config_change: bool,
    /// Print the final report as JSON.
    #[arg(long)]
    json: bool,
}

/// Runs `fantasyvln train`.
pub fn run(args: Args) -> anyhow::Result<i32> {
    let cfg = TrainConfig::from_file(&args.config)?;
    let report = train(
        &cfg,
        RunOptions {
            resume: args.resume,
            progress: !args.json,
            stop_after: None,
            allow_config_change: args.allow_config_change,
        },
    )?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "trained {} steps: loss {:.4} -> {:.4}; metrics {}; model {}",
            report.steps,
            report.initial_loss,
            report.final_loss,
            report.metrics.display(),
            report
                .model_dir
                .as_ref()
                .map(|d| d.display().to_string())
                .unwrap_or_default()
        );
    }
    Ok(0)
}
