//! `fantasyvln train`: UM-CoT training with cross-mode alignment from a TOML config, and
//! `fantasyvln train bench`, the training-throughput benchmark.

use std::path::PathBuf;

use anyhow::{bail, Context};
use umcot::train::bench::{BenchModel, TrainBenchOptions};
use umcot::train::{train_with, RunOptions, TrainConfig};

/// Arguments of `fantasyvln train`: a config to train, or a subcommand.
pub type Args = super::JobOrSub<Sub, RunArgs>;

/// Subcommands of `fantasyvln train`.
#[derive(clap::Subcommand)]
pub enum Sub {
    /// Time training steps on random token sequences (LoRA r32/a64 on every language-model
    /// linear layer, the 4112 FantasyVLN rows trainable, AdamW, clipping, f32); the PyTorch
    /// side is `tools/train_bench/bench_torch.py` with the same flags.
    Bench(BenchArgs),
}

/// Flags of the training job.
#[derive(clap::Args)]
pub struct RunArgs {
    /// The training config (TOML: `[model]`, `[data]`, `[train]`; see README).
    #[arg(long, required = true)]
    config: Option<PathBuf>,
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
    /// Run as a data-parallel job of N threads of this process on the CPU (each rank takes
    /// `batch_size * grad_accum` samples of every iteration, on its share of the cores; the
    /// steps are those of one process with N times the accumulation). Faster for small models,
    /// whose products do not share well between cores; a launcher's WORLD_SIZE is the way for
    /// several processes or GPUs.
    #[arg(long, default_value_t = 1, value_parser = super::flags::count)]
    ranks: usize,
}

/// Flags of `fantasyvln train bench`.
#[derive(clap::Args)]
pub struct BenchArgs {
    /// A directory holding a Qwen2.5-VL `config.json` (random-init weights are timed).
    #[arg(long, conflicts_with = "preset")]
    config: Option<PathBuf>,
    /// A built-in architecture instead of `--config`: `tiny` (the quickstart's model).
    #[arg(long)]
    preset: Option<String>,
    /// Tokens per sequence.
    #[arg(long, default_value_t = 330, value_parser = super::flags::count)]
    seq: usize,
    /// Sequences per step.
    #[arg(long, default_value_t = 8, value_parser = super::flags::count)]
    batch: usize,
    /// The loss covers the last A positions of each sequence.
    #[arg(long, default_value_t = 12, value_parser = super::flags::count)]
    answer: usize,
    /// Timed steps (the median is reported), after 2 untimed warm-up steps.
    #[arg(long, default_value_t = 10, value_parser = super::flags::steps)]
    steps: usize,
    /// Worker threads (default: rayon's, i.e. all cores or RAYON_NUM_THREADS).
    #[arg(long, value_parser = super::flags::threads)]
    threads: Option<usize>,
    /// Seed of the weights and token ids.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Where the step runs: cpu, cuda or cuda:N (a `--features cuda` build).
    #[arg(long, default_value = "cpu")]
    device: qwen25vl::device::DeviceSpec,
    /// Dtype of the frozen weights and activations: f32 or bf16 (trainable factors, loss and
    /// optimizer stay f32).
    #[arg(long, default_value = "f32")]
    dtype: String,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// Runs `fantasyvln train` or `train bench`.
pub fn run(args: Args) -> anyhow::Result<i32> {
    match args.cmd {
        Some(Sub::Bench(b)) => bench(b),
        None => run_training(args.run),
    }
}

fn run_training(args: RunArgs) -> anyhow::Result<i32> {
    let path = args.config.context("--config is required")?;
    let cfg = TrainConfig::from_file(&path)?;
    // One rank of a data-parallel job when a launcher set WORLD_SIZE (torchrun --no-python,
    // SLURM); alone otherwise.
    let dist = umcot::train::dist::DistEnv::from_env()?;
    let run = RunOptions {
        resume: args.resume,
        progress: !args.json,
        stop_after: None,
        allow_config_change: args.allow_config_change,
    };
    let report = if args.ranks > 1 {
        anyhow::ensure!(
            dist.world_size == 1,
            "--ranks {} runs the job in this process, but a launcher set WORLD_SIZE={}: use one",
            args.ranks,
            dist.world_size
        );
        umcot::train::dist::train_local(&cfg, args.ranks, run)?
    } else {
        train_with(&cfg, run, &dist)?
    };
    if !dist.is_main() {
        // Rank 0 reports for the job.
    } else if args.json {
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

fn bench(a: BenchArgs) -> anyhow::Result<i32> {
    let model = match (a.config, a.preset.as_deref()) {
        (Some(dir), None) => BenchModel::ConfigDir(dir),
        (None, Some("tiny")) => BenchModel::Tiny,
        (None, Some(other)) => bail!("--preset {other:?} is not one of: tiny"),
        (None, None) => bail!("give --config DIR (with a config.json) or --preset tiny"),
        (Some(_), Some(_)) => unreachable!("clap rejects --config with --preset"),
    };
    let opts = TrainBenchOptions {
        model,
        seq: a.seq,
        batch: a.batch,
        answer: a.answer,
        steps: a.steps,
        warmup: 2,
        lora_r: 32,
        lora_alpha: 64.0,
        seed: a.seed,
        device: a.device.open()?,
        dtype: match a.dtype.as_str() {
            "f32" => candle_core::DType::F32,
            "bf16" => candle_core::DType::BF16,
            other => bail!("--dtype {other:?} is not one of f32, bf16"),
        },
    };
    let r = match a.threads {
        Some(0) => bail!("--threads must be positive"),
        Some(n) => rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .context("building the thread pool")?
            .install(|| umcot::train::bench::run(&opts))?,
        None => umcot::train::bench::run(&opts)?,
    };
    if a.json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        println!(
            "train bench: seq {} x batch {} (loss on the last {}), {} threads: step {:.1} ms \
             (min {:.1}, max {:.1}), {:.0} tokens/s, {:.2} samples/s; {} trainable parameters; \
             loss {:.3} -> {:.3}",
            r.seq,
            r.batch,
            r.answer,
            r.threads,
            r.step_ms,
            r.step_ms_min,
            r.step_ms_max,
            r.tokens_per_s,
            r.samples_per_s,
            r.trainable_params,
            r.first_loss,
            r.last_loss
        );
    }
    Ok(0)
}
