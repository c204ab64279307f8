//! `fantasyvln`: the FantasyVLN pipeline in one tool. This file only wires subcommands; each
//! subcommand lives in `cmd/<name>.rs` and delegates to the library crates.

use clap::{Parser, Subcommand};

mod cmd;

/// FantasyVLN: vision-language navigation with unified multimodal chain-of-thought, from
/// benchmark data to a served policy.
#[derive(Parser)]
#[command(name = "fantasyvln", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

// Parsed once per process: the size difference between variants costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum Command {
    /// The embedded house simulator: generate LH-VLN datasets, view episodes, benchmark.
    Sim {
        #[command(subcommand)]
        cmd: cmd::sim::Cmd,
    },
    /// Run agents online on an LH-VLN dataset and write one record per episode.
    Eval(cmd::eval::Args),
    /// Compute the LH-VLN metrics (SR OSR SPL NE ISR CSR CGT TAR, score) of a results file.
    Metrics(cmd::metrics::Args),
    /// The VAR tokenizer: check parity, encode, decode, reconstruct, train a domain tokenizer.
    Var {
        /// Where the tokenizer runs: cpu, cuda or cuda:N (a `--features cuda` build); `var
        /// train` runs on the CPU.
        #[arg(long, global = true, default_value = "cpu")]
        device: qwen25vl::device::DeviceSpec,
        #[command(subcommand)]
        cmd: cmd::var::Cmd,
    },
    /// Turn an LH-VLN dataset into four-mode UM-CoT training samples; export, stats.
    Prepare(cmd::prepare::Args),
    /// The whole pipeline on the embedded simulator: generate, prepare, train, evaluate.
    Quickstart(cmd::quickstart::Args),
    /// Pretrain the tiny base on perception questions about simulator views (a model that sees).
    Pretrain(cmd::pretrain::Args),
    /// Train the policy: UM-CoT modes with cross-mode alignment (Algorithm 1), resumable.
    Train(cmd::train::Args),
    /// Table 3 on the embedded benchmark: non-CoT only vs four modes, aligned vs not.
    Ablation(cmd::ablation::Args),
    /// A run and its episodes as one self-contained HTML page: metric tables, training curves,
    /// per-episode maps, views, stops and reasoning.
    Report(cmd::report::Args),
    /// Qwen2.5-VL: check parity against a fixture, benchmark.
    Model {
        #[command(subcommand)]
        cmd: cmd::model::Cmd,
    },
    /// Serve the trained policy: openpi's WebSocket protocol, POST /act, GET /healthz;
    /// `serve bench` measures it under concurrent sessions.
    Serve(cmd::serve::Args),
    /// The trained policy: per-call latency per mode and history length, frame cache on/off.
    Policy {
        #[command(subcommand)]
        cmd: cmd::policy::Cmd,
    },
}

fn main() {
    // Allocator and thread settings for candle's CPU path, before any thread starts.
    qwen25vl::runtime::tune();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Sim { cmd } => cmd::sim::run(cmd),
        Command::Eval(args) => cmd::eval::run(args),
        Command::Ablation(args) => cmd::ablation::run(args),
        Command::Policy { cmd } => cmd::policy::run(cmd),
        Command::Serve(args) => cmd::serve::run(args),
        Command::Metrics(args) => cmd::metrics::run(args),
        Command::Var { device, cmd } => cmd::var::run(cmd, device),
        Command::Model { cmd } => cmd::model::run(cmd),
        Command::Prepare(args) => cmd::prepare::run(args),
        Command::Pretrain(args) => cmd::pretrain::run(args),
        Command::Train(args) => cmd::train::run(args),
        Command::Quickstart(args) => cmd::quickstart::run(args),
        Command::Report(args) => cmd::report::run(args),
    };
    match result {
        Ok(code) => std::process::exit(code),
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::exit(2);
        }
    }
}
