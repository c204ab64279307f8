//! `fantasyvln prepare ...`: turn an LH-VLN dataset into the four-mode UM-CoT sample store
//! (`prepare --data ... --out ...`), export it to ms-swift JSONL (`prepare export`), print its
//! counts and token lengths (`prepare stats`), and measure the throughput (`prepare bench`).
//! All logic lives in the `umcot` crate; this file only wires flags to it.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use candle_core::Device;
use umcot::annotate::openai::{OpenAiAnnotator, OpenAiConfig};
use umcot::annotate::template::TemplateAnnotator;
use umcot::annotate::Annotator;
use umcot::export::{export_swift, ImageSource};
use umcot::prepare::{PrepareOptions, PrepareReport};
use umcot::source::parse_split;
use umcot::vcot::{VarScales, VqVaeEncoder};
use umcot::{Mode, SampleStore};

/// Arguments of `fantasyvln prepare`: the flags of the main job, or a subcommand.
pub type Args = super::JobOrSub<Sub, RunArgs>;

/// Subcommands of `fantasyvln prepare`.
#[derive(clap::Subcommand)]
pub enum Sub {
    /// Export a sample store as ms-swift JSONL (one line per slice and mode).
    Export(ExportArgs),
    /// Print counts per split and mode and token-length percentiles per mode.
    Stats(StatsArgs),
    /// Prepare (a part of) a dataset into a temporary store and print slices per second.
    Bench(BenchArgs),
}

/// Flags of the main `prepare` job.
#[derive(clap::Args)]
pub struct RunArgs {
    /// LH-VLN dataset directory (holds `task/`).
    #[arg(long, required = true)]
    data: Option<PathBuf>,
    /// Split: train, val, test or all (by scene id, as LH-VLN).
    #[arg(long, default_value = "train")]
    split: String,
    /// Output sample store directory (an interrupted run resumes into it).
    #[arg(long, required = true)]
    out: Option<PathBuf>,
    #[command(flatten)]
    common: CommonArgs,
}

/// Flags shared by `prepare` and `prepare bench`.
#[derive(clap::Args)]
struct CommonArgs {
    /// T-CoT annotator: template (the simulator's ground truth), openai (a chat-completions
    /// endpoint) or none.
    #[arg(long, default_value = "template")]
    annotator: String,
    /// Endpoint of the openai annotator (`http://host:port/v1`); key from FANTASYVLN_API_KEY.
    #[arg(long)]
    endpoint: Option<String>,
    /// Model name of the openai annotator.
    #[arg(long, default_value = "qwen-vl-max")]
    model: String,
    /// Annotation requests in flight.
    #[arg(long, default_value_t = 8)]
    concurrency: usize,
    /// Per-request timeout of the openai annotator, seconds.
    #[arg(long, default_value_t = 120.0, value_parser = super::flags::positive)]
    timeout_s: f64,
    /// Attempts per slice (transient errors and invalid answers both count).
    #[arg(long, default_value_t = 4, value_parser = super::flags::attempts)]
    max_attempts: u32,
    /// First retry delay in milliseconds (doubled after each retry).
    #[arg(long, default_value_t = 1000)]
    backoff_ms: u64,
    /// Ask again for slices whose annotation failed in an earlier run.
    #[arg(long)]
    retry_failed: bool,
    /// The VAR tokenizer weights (`vqvae.pth` or `.safetensors`).
    #[arg(long, required = true)]
    vqvae: Option<PathBuf>,
    /// VAR scales kept per future image: 4 (16 tokens, the official default) or 1-4 (30).
    #[arg(long, default_value = "4")]
    var_scales: String,
    /// VAR scale schedule the tokenizer runs with, a prefix of 1,2,3,4,5,6,8,10,13,16 (the
    /// default, 256 px inputs). A shorter one (e.g. 1,2,3,4: 64 px inputs) is much faster but
    /// gives different tokens; for smoke runs and tests.
    #[arg(long, default_value = "1,2,3,4,5,6,8,10,13,16")]
    var_schedule: String,
    /// Images per VAR encoder batch.
    #[arg(long, default_value_t = 16)]
    var_batch: usize,
    /// Device for VAR encoding: cpu, cuda or cuda:N (needs a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Side of the stored images in pixels (0 keeps the source size).
    #[arg(long, default_value_t = 224)]
    image_size: u32,
    /// Turn both augmentations off (history perturbation and shifted windows).
    #[arg(long)]
    no_augment: bool,
    /// Also emit the official shifted-window variant (offsets 1..4, complex chunks only).
    #[arg(long)]
    shifted_windows: bool,
    /// Augmentation seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Record a bad trajectory in failures.jsonl and go on instead of stopping.
    #[arg(long)]
    skip_bad: bool,
    /// Prepare at most this many trajectories.
    #[arg(long)]
    limit: Option<usize>,
    /// No progress bar.
    #[arg(long)]
    no_progress: bool,
}

/// Arguments of `prepare export`.
#[derive(clap::Args)]
pub struct ExportArgs {
    /// The sample store.
    #[arg(long)]
    samples: PathBuf,
    /// Output format (swift: ms-swift JSONL).
    #[arg(long, default_value = "swift")]
    format: String,
    /// Output JSONL file (written atomically).
    #[arg(long)]
    out: PathBuf,
    /// Modes to export, comma separated (non_cot,t_cot,v_cot,mm_cot).
    #[arg(long, default_value = "non_cot,t_cot,v_cot,mm_cot")]
    modes: String,
    /// Which image files the paths point at: store (resized copies) or dataset (the sources).
    #[arg(long, default_value = "store")]
    images: String,
}

/// Arguments of `prepare stats`.
#[derive(clap::Args)]
pub struct StatsArgs {
    /// The sample store.
    samples: PathBuf,
}

/// Arguments of `prepare bench`.
#[derive(clap::Args)]
pub struct BenchArgs {
    /// LH-VLN dataset directory.
    #[arg(long)]
    data: PathBuf,
    /// Split.
    #[arg(long, default_value = "all")]
    split: String,
    /// Store directory to write (must not exist; kept). Default: a temporary folder, removed.
    #[arg(long)]
    out: Option<PathBuf>,
    #[command(flatten)]
    common: CommonArgs,
}

/// Runs `fantasyvln prepare` or one of its subcommands.
pub fn run(args: Args) -> Result<i32> {
    match args.cmd {
        Some(Sub::Export(a)) => export(a),
        Some(Sub::Stats(a)) => stats(a),
        Some(Sub::Bench(a)) => bench(a),
        None => {
            let r = args.run;
            let data = r.data.context("--data is required")?;
            let out = r.out.context("--out is required")?;
            let report = prepare(&data, &r.split, &out, &r.common)?;
            print_report(&report, &out);
            Ok(0)
        }
    }
}

/// `--device` of the VAR encoding, through the shared parser (`cpu`, `cuda`, `cuda:N`).
fn device(name: &str) -> Result<Device> {
    qwen25vl::device::open_named("--device", name)
}

fn annotator(c: &CommonArgs) -> Result<Option<Box<dyn Annotator>>> {
    Ok(match c.annotator.as_str() {
        "none" => None,
        "template" => Some(Box::new(TemplateAnnotator { seed: c.seed })),
        "openai" => {
            let endpoint = c
                .endpoint
                .as_deref()
                .context("--annotator openai needs --endpoint URL")?;
            if c.timeout_s.is_nan() || c.timeout_s <= 0.0 {
                bail!("--timeout-s must be positive (got {})", c.timeout_s);
            }
            let mut cfg = OpenAiConfig::new(endpoint, &c.model);
            cfg.timeout = Duration::from_secs_f64(c.timeout_s);
            cfg.max_attempts = c.max_attempts.max(1);
            cfg.backoff = Duration::from_millis(c.backoff_ms);
            Some(Box::new(OpenAiAnnotator::new(cfg)))
        }
        other => bail!("unknown --annotator {other:?} (expected template, openai or none)"),
    })
}

fn prepare(data: &Path, split: &str, out: &Path, c: &CommonArgs) -> Result<PrepareReport> {
    let split = parse_split(split)?;
    let mut opts = PrepareOptions::new(data, split, out);
    opts.scales = VarScales::parse(&c.var_scales)?;
    opts.image_size = c.image_size;
    opts.history_augment = !c.no_augment;
    opts.shifted_windows = c.shifted_windows && !c.no_augment;
    opts.seed = c.seed;
    opts.var_batch = c.var_batch;
    opts.concurrency = c.concurrency;
    opts.skip_bad = c.skip_bad;
    opts.retry_failed = c.retry_failed;
    opts.progress = !c.no_progress;
    opts.limit = c.limit;
    opts.validate()?;
    let ann = annotator(c)?;
    let schedule: Vec<usize> = c
        .var_schedule
        .split(',')
        .map(|x| {
            x.trim().parse().with_context(|| {
                format!("--var-schedule {:?}: {x:?} is not a number", c.var_schedule)
            })
        })
        .collect::<Result<_>>()?;
    if opts.scales.max() > schedule.len() {
        bail!(
            "--var-scales {} needs at least {} scales in --var-schedule",
            c.var_scales,
            opts.scales.max()
        );
    }
    let encoder = VqVaeEncoder::load_with_schedule(
        c.vqvae.as_deref().context("--vqvae is required")?,
        &device(&c.device)?,
        &schedule,
    )?;
    umcot::prepare::run(&opts, ann.as_deref(), &encoder)
}

fn print_report(r: &PrepareReport, out: &Path) {
    println!(
        "prepared {} trajectories ({} bad) into {}: {} slices, {} samples, {} images VAR-encoded, \
         annotations {} new / {} cached / {} failed, {:.1} s, {:.2} slices/s",
        r.trajectories,
        r.bad_trajectories,
        out.display(),
        r.slices,
        r.samples,
        r.var_encoded,
        r.annotated,
        r.annotations_cached,
        r.annotation_failures,
        r.seconds,
        r.slices_per_second()
    );
}

fn export(a: ExportArgs) -> Result<i32> {
    if a.format != "swift" {
        bail!("unknown --format {:?} (expected swift)", a.format);
    }
    let modes: Vec<Mode> = a
        .modes
        .split(',')
        .map(|m| Mode::from_name(m.trim()))
        .collect::<Result<_>>()?;
    let images = ImageSource::from_name(&a.images)?;
    let store = SampleStore::open(&a.samples)?;
    let st = export_swift(&store, &modes, images, &a.out)?;
    let per: Vec<String> = Mode::ALL
        .iter()
        .zip(st.per_mode.iter().zip(st.skipped.iter()))
        .filter(|(m, _)| modes.contains(m))
        .map(|(m, (n, k))| {
            if *k > 0 {
                format!("{m} {n} ({k} skipped: no reasoning)")
            } else {
                format!("{m} {n}")
            }
        })
        .collect();
    println!(
        "wrote {} ({} records: {})",
        a.out.display(),
        st.per_mode.iter().sum::<usize>(),
        per.join(", ")
    );
    Ok(0)
}

fn stats(a: StatsArgs) -> Result<i32> {
    let store = SampleStore::open(&a.samples)?;
    let st = umcot::stats::compute(&store, &umcot::tokens::ProxyCounter)?;
    print!("{}", st.render());
    Ok(0)
}

fn bench(a: BenchArgs) -> Result<i32> {
    let (out, remove) = match &a.out {
        Some(p) => (p.clone(), false),
        None => (
            std::env::temp_dir().join(format!("fantasyvln-prepare-bench-{}", std::process::id())),
            true,
        ),
    };
    if out.exists() {
        bail!(
            "{} exists; the benchmark needs a fresh store directory",
            out.display()
        );
    }
    let r = prepare(&a.data, &a.split, &out, &a.common);
    if remove {
        let _ = std::fs::remove_dir_all(&out);
    }
    let r = r?;
    let images_per_s = if r.seconds > 0.0 {
        r.var_encoded as f64 / r.seconds
    } else {
        0.0
    };
    println!(
        "prepare bench: {} trajectories, {} slices, {} samples, {} future views VAR-encoded (scales {} on {}), \
         annotator {}, {:.2} s: {:.2} slices/s, {:.2} encoded views/s",
        r.trajectories,
        r.slices,
        r.samples,
        r.var_encoded,
        a.common.var_scales,
        a.common.device,
        a.common.annotator,
        r.seconds,
        r.slices_per_second(),
        images_per_s
    );
    Ok(0)
}
