//! `fantasyvln policy bench`: the trained policy's per-call latency per reasoning mode as the
//! history grows, with and without the frame-embedding cache.

use std::path::PathBuf;

use anyhow::Context;
use image::RgbImage;
use rand::{Rng, SeedableRng};
use serde_json::json;
use umcot::policy::{PolicyAgent, PolicyOptions};
use umcot::Mode;

/// Subcommands of `fantasyvln policy`.
#[derive(clap::Subcommand)]
pub enum Cmd {
    /// Median latency of one model call per mode and history length, frame cache on and off.
    Bench(BenchArgs),
}

/// Arguments of `fantasyvln policy bench`.
#[derive(clap::Args)]
pub struct BenchArgs {
    /// The policy checkpoint: a run's `checkpoints/step-N` (or its `model` directory), or the run, its `checkpoints` directory or `checkpoints/latest` for the newest.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Reasoning modes to time, comma-separated (non_cot, t_cot, v_cot, mm_cot).
    #[arg(long, value_delimiter = ',', default_value = "non_cot")]
    modes: Vec<String>,
    /// History lengths (front views of the current subtask, at most 20), comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "0,1,2,5,10,20", value_parser = super::flags::count0)]
    history: Vec<usize>,
    /// Timed calls per point; the median is reported.
    #[arg(long, default_value_t = 5, value_parser = super::flags::count)]
    repeats: usize,
    /// Side of the (seeded noise) views in pixels; the model resizes them as in evaluation.
    #[arg(long, default_value_t = 112, value_parser = super::flags::view_size)]
    size: u32,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    json: bool,
    /// Where the policy runs: cpu, cuda or cuda:N (a `--features cuda` build).
    #[arg(long, default_value = "cpu")]
    device: qwen25vl::device::DeviceSpec,
}

fn noise_frame(rng: &mut rand_chacha::ChaCha8Rng, size: u32) -> RgbImage {
    let mut img = RgbImage::new(size, size);
    for p in img.pixels_mut() {
        *p = image::Rgb([rng.random(), rng.random(), rng.random()]);
    }
    img
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

/// Runs `fantasyvln policy`.
pub fn run(cmd: Cmd) -> anyhow::Result<i32> {
    let Cmd::Bench(a) = cmd;
    anyhow::ensure!(a.repeats > 0, "--repeats must be > 0");
    if let Some(h) = a.history.iter().find(|&&h| h > umcot::prompt::MAX_HISTORY) {
        anyhow::bail!(
            "--history {h} exceeds the {} frames the prompt carries",
            umcot::prompt::MAX_HISTORY
        );
    }
    let modes = a
        .modes
        .iter()
        .map(|m| Mode::from_name(m).context("--modes"))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let device = a.device.open()?;
    let mut agent = PolicyAgent::load_on(&a.checkpoint, PolicyOptions::default(), &device)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let max_h = a.history.iter().copied().max().unwrap_or(0);
    let history: Vec<RgbImage> = (0..max_h).map(|_| noise_frame(&mut rng, a.size)).collect();
    let instruction = "Bring the towel from the bathroom to the sofa in the living room";
    let mut rows = Vec::new();
    if !a.json {
        println!(
            "{:<8} {:>7} {:>12} {:>12} {:>8}",
            "mode", "history", "cached ms", "uncached ms", "ratio"
        );
    }
    for &mode in &modes {
        for &h in &a.history {
            // Cached and uncached calls alternate on the same views, so drift in the machine's
            // speed hits both alike; one untimed round first warms allocator and thread pool.
            let mut times = [Vec::with_capacity(a.repeats), Vec::with_capacity(a.repeats)];
            for r in 0..=a.repeats {
                let views = lhvln::Views {
                    left: noise_frame(&mut rng, a.size),
                    front: noise_frame(&mut rng, a.size),
                    right: noise_frame(&mut rng, a.size),
                };
                for (k, cache) in [true, false].into_iter().enumerate() {
                    *agent.options_mut() = PolicyOptions {
                        mode,
                        cache_frames: cache,
                        ..PolicyOptions::default()
                    };
                    let (s, _) = agent.time_call(instruction, &history[..h], &views, 0)?;
                    if r > 0 {
                        times[k].push(s);
                    }
                }
            }
            let [cached, uncached] = times;
            let ms = [1e3 * median(cached), 1e3 * median(uncached)];
            if !a.json {
                println!(
                    "{:<8} {:>7} {:>12.2} {:>12.2} {:>7.2}x",
                    mode.name(),
                    h,
                    ms[0],
                    ms[1],
                    ms[1] / ms[0]
                );
            }
            rows.push(json!({"mode": mode.name(), "history": h, "cached_ms": ms[0], "uncached_ms": ms[1]}));
        }
    }
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({ "rows": rows }))?
        );
    }
    Ok(0)
}
