//! `fantasyvln serve`: the trained policy behind openpi's WebSocket protocol, `POST /act` and
//! `GET /healthz`; `fantasyvln serve bench`: concurrent sessions over loopback.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;
use umcot::policy::PolicyOptions;

/// Arguments of `fantasyvln serve`.
pub type Args = super::JobOrSub<Cmd, ServeArgs>;

/// Subcommands of `fantasyvln serve`.
#[derive(clap::Subcommand)]
pub enum Cmd {
    /// N concurrent sessions against an in-process server over loopback for a bounded time:
    /// p50/p99 latency, throughput, peak memory.
    Bench(BenchArgs),
}

/// The policy and the limits.
#[derive(clap::Args, Clone)]
pub struct PolicyArgs {
    /// The policy checkpoint: a run's `checkpoints/step-N` (or its `model` directory), or the run, its `checkpoints` directory or `checkpoints/latest` for the newest.
    #[arg(long, required = true)]
    checkpoint: Option<PathBuf>,
    /// Reasoning mode: non_cot (default), t_cot, v_cot or mm_cot (the reply then carries the
    /// reasoning text).
    #[arg(long, default_value = "non_cot")]
    mode: String,
    /// Largest request body or WebSocket frame, in MiB.
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u64).range(1..=1024))]
    max_body_mib: u64,
    /// Largest image side in pixels.
    #[arg(long, default_value_t = 1024, value_parser = clap::value_parser!(u64).range(1..=4096))]
    max_image_side: u64,
    /// Most live sessions; past it the least recently used is evicted.
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    max_sessions: u64,
    /// Seconds a session may stay unused before it is dropped.
    #[arg(long, default_value_t = 600, value_parser = clap::value_parser!(u64).range(1..=604_800))]
    idle_timeout: u64,
    /// Requests that may wait for the policy at once; more are refused with `busy`.
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u64).range(1..=10_000))]
    max_in_flight: u64,
}

/// Arguments of `fantasyvln serve` itself.
#[derive(clap::Args)]
pub struct ServeArgs {
    #[command(flatten)]
    policy: PolicyArgs,
    /// Address to bind (127.0.0.1: this machine only).
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// Port (0 picks a free one; the chosen address is printed).
    #[arg(long, default_value_t = 8000)]
    port: u16,
    /// Require this key (`Authorization: Api-Key KEY`, as openpi-client sends it) on every
    /// route but /healthz.
    #[arg(long)]
    api_key: Option<String>,
}

/// Arguments of `fantasyvln serve bench`.
#[derive(clap::Args)]
pub struct BenchArgs {
    #[command(flatten)]
    policy: PolicyArgs,
    /// Concurrent sessions (one WebSocket each).
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u64).range(1..=1024))]
    sessions: u64,
    /// Seconds to send for.
    #[arg(long, default_value_t = 20.0)]
    seconds: f64,
    /// Side of the (seeded noise) views in pixels.
    #[arg(long, default_value_t = 366, value_parser = super::flags::view_size)]
    size: u32,
    /// Print one JSON object instead of the lines.
    #[arg(long)]
    json: bool,
}

fn start(p: &PolicyArgs) -> anyhow::Result<(serve::Engine, serde_json::Value)> {
    let dir = p.checkpoint.clone().context("--checkpoint is required")?;
    let opts = PolicyOptions {
        mode: umcot::Mode::from_name(&p.mode).context("--mode")?,
        ..Default::default()
    };
    let limits = serve::Limits {
        max_body_bytes: (p.max_body_mib as usize) << 20,
        max_image_side: p.max_image_side as usize,
        max_sessions: p.max_sessions as usize,
        idle_timeout: Duration::from_secs(p.idle_timeout),
        max_in_flight: p.max_in_flight as usize,
    };
    let name = model_name(&dir);
    let meta = serve::fantasy::metadata(&name, &opts, &limits);
    let engine = serve::Engine::start(move || serve::FantasyPolicy::load(&dir, opts), limits)?;
    Ok((engine, meta))
}

/// The checkpoint's last path components (`run/checkpoints/step-N`), not the whole path.
fn model_name(dir: &Path) -> String {
    let parts: Vec<String> = dir
        .components()
        .filter(|c| matches!(c, std::path::Component::Normal(_)))
        .rev()
        .take(3)
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    parts.into_iter().rev().collect::<Vec<_>>().join("/")
}

/// Runs `fantasyvln serve`.
pub fn run(args: Args) -> anyhow::Result<i32> {
    match args.cmd {
        Some(Cmd::Bench(b)) => bench(b),
        None => serve_main(args.run),
    }
}

fn serve_main(a: ServeArgs) -> anyhow::Result<i32> {
    let (engine, metadata) = start(&a.policy)?;
    let cfg = serve::ServerConfig {
        api_key: a.api_key.clone(),
        metadata,
        handle_signals: true,
    };
    let mut running = serve::spawn(&format!("{}:{}", a.host, a.port), engine, cfg)?;
    println!(
        "serving on ws://{0}/ (openpi), POST http://{0}/act, GET http://{0}/healthz{1}",
        running.addr,
        if a.api_key.is_some() {
            "; API key required"
        } else {
            ""
        }
    );
    use std::io::Write;
    std::io::stdout().flush()?;
    running.join()?;
    eprintln!("serve: stopped");
    Ok(0)
}

fn bench(a: BenchArgs) -> anyhow::Result<i32> {
    anyhow::ensure!(
        a.seconds.is_finite() && (0.1..=3600.0).contains(&a.seconds),
        "--seconds {} is out of range (0.1..=3600)",
        a.seconds
    );
    let (engine, metadata) = start(&a.policy)?;
    let running = serve::spawn(
        "127.0.0.1:0",
        engine,
        serve::ServerConfig {
            metadata,
            ..Default::default()
        },
    )?;
    let opts = serve::bench::BenchOptions {
        sessions: a.sessions as usize,
        duration: Duration::from_secs_f64(a.seconds),
        size: a.size,
        api_key: None,
    };
    let r = serve::bench::run(running.addr, &opts)?;
    running.stop()?;
    let load = std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().map(str::to_string))
        .unwrap_or_else(|| "?".into());
    let cpus = std::thread::available_parallelism().map_or(0, |n| n.get());
    if a.json {
        let mut v = serde_json::to_value(&r)?;
        v["cpus"] = cpus.into();
        v["load_1min_after"] = load.into();
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(0);
    }
    println!(
        "serve bench: {} sessions for {:.1} s, views {}x{}, {} CPUs (1-min load {} after the run)",
        r.sessions, r.seconds, a.size, a.size, cpus, load
    );
    println!(
        "  steps: {} ({:.2}/s), {} model calls, {} errors",
        r.steps, r.steps_per_s, r.model_calls, r.errors
    );
    println!(
        "  step round trip: p50 {:.1} ms, p99 {:.1} ms; model-call steps: p50 {:.1} ms, p99 {:.1} ms (queue p50 {:.1} ms)",
        r.p50_ms, r.p99_ms, r.model_p50_ms, r.model_p99_ms, r.model_queue_p50_ms
    );
    match r.peak_rss_mib {
        Some(m) => println!("  peak memory (server and clients in one process): {m:.0} MiB"),
        None => println!("  peak memory: not reported by this OS"),
    }
    Ok(0)
}
