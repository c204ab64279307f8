//! `fantasyvln var ...`: the VAR tokenizer and transformer: parity check against a reference
//! fixture, encode images to tokens, decode tokens to images, the reconstruction-across-scales
//! grid, the per-scale compression/MSE table, training a domain tokenizer, benchmark.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::Device;
use indicatif::{ProgressBar, ProgressStyle};
use var::bench::{bench_encode, synthetic_images};
use var::check::{run_check, CheckInputs};
use var::image_io::{load_rgb, preprocess, save_image_atomic, Preprocess};
use var::recon::{grid, recon_rows, CompletionOptions};
use var::sample::SampleOptions;
use var::train::{collect_images, load_images, recon_table, save, split_holdout, TrainOptions};
use var::{Var, VqVae, VqVaeConfig};

/// Subcommands of `fantasyvln var`.
#[derive(clap::Subcommand)]
pub enum Cmd {
    /// Recompute every tensor of a reference fixture; prints one line per tensor, then PASS or
    /// FAIL (exit code 0 only on PASS).
    Check(CheckArgs),
    /// Encode images to VAR tokens (JSON on stdout: per image, per scale, raster-order ids).
    Encode(EncodeArgs),
    /// Decode tokens (the JSON of `var encode`) to PNGs, straight from f_hat.
    Decode(DecodeArgs),
    /// The reconstruction grid: an image and its decodes from the true tokens up to each
    /// scale; with `--var`, a second row where the transformer completes the other scales.
    Recon(ReconArgs),
    /// Per scale prefix: tokens per image, pixels per token and reconstruction MSE.
    Table(TableArgs),
    /// Train a domain tokenizer (same VQ-VAE architecture, configurable width) on images.
    Train(TrainArgs),
    /// Encoding throughput (images/s at the tokenizer's size), one thread and all threads.
    Bench(BenchArgs),
}

/// Arguments of `var check`.
#[derive(clap::Args)]
pub struct CheckArgs {
    /// A fixture folder holding `vqvae.pth`, `var.pth`, `input.png`, `expected.safetensors`
    /// (the individual paths below override its files).
    #[arg(long)]
    dir: Option<PathBuf>,
    /// VQ-VAE checkpoint.
    #[arg(long)]
    vqvae: Option<PathBuf>,
    /// VAR checkpoint.
    #[arg(long)]
    var: Option<PathBuf>,
    /// Input image.
    #[arg(long)]
    image: Option<PathBuf>,
    /// Expected tensors (safetensors).
    #[arg(long)]
    expected: Option<PathBuf>,
}

/// Arguments of `var encode`.
#[derive(clap::Args)]
pub struct EncodeArgs {
    /// Scale schedule of the tokenizer (not stored in checkpoints).
    #[arg(long, default_value = "1,2,3,4,5,6,8,10,13,16", value_delimiter = ',')]
    patch_nums: Vec<usize>,
    /// VQ-VAE checkpoint (`.pth` or `.safetensors`).
    #[arg(long)]
    vqvae: PathBuf,
    /// Encode scales 1..=N.
    #[arg(long, default_value_t = 4)]
    scales: usize,
    /// Print only the last scale's tokens (e.g. `--scales 4 --only-last`: the 16 tokens of scale 4).
    #[arg(long)]
    only_last: bool,
    /// How images are brought to the tokenizer's size: exact (square views resized whole),
    /// var-eval (VAR's 1.125x resize + center crop) or strict (reject other sizes).
    #[arg(long, default_value = "exact")]
    preprocess: Preprocess,
    /// Input images.
    #[arg(required = true)]
    images: Vec<PathBuf>,
}

/// Arguments of `var decode`.
#[derive(clap::Args)]
pub struct DecodeArgs {
    /// Scale schedule of the tokenizer (not stored in checkpoints).
    #[arg(long, default_value = "1,2,3,4,5,6,8,10,13,16", value_delimiter = ',')]
    patch_nums: Vec<usize>,
    /// VQ-VAE checkpoint.
    #[arg(long)]
    vqvae: PathBuf,
    /// Tokens: the JSON written by `var encode` (without `--only-last`).
    #[arg(long)]
    tokens: PathBuf,
    /// Decode scales 1..=N (default: every scale present).
    #[arg(long, value_parser = super::flags::count)]
    scales: Option<usize>,
    /// Output folder; image i is written as `<stem>.png` (or `i.png`).
    #[arg(long)]
    out: PathBuf,
}

/// Arguments of `var recon`.
#[derive(clap::Args)]
pub struct ReconArgs {
    /// Scale schedule of the tokenizer (not stored in checkpoints).
    #[arg(long, default_value = "1,2,3,4,5,6,8,10,13,16", value_delimiter = ',')]
    patch_nums: Vec<usize>,
    /// VQ-VAE checkpoint.
    #[arg(long)]
    vqvae: PathBuf,
    /// VAR checkpoint: adds the row where the transformer completes the remaining scales.
    #[arg(long)]
    var: Option<PathBuf>,
    /// Class label for the completion (default: unconditional).
    #[arg(long)]
    class: Option<u32>,
    /// Guidance strength of the completion.
    #[arg(long, default_value_t = 1.5, value_parser = super::flags::finite)]
    cfg: f64,
    /// Top-k of the completion (1 = greedy).
    #[arg(long, default_value_t = 1, value_parser = super::flags::count0)]
    top_k: usize,
    /// Top-p of the completion (0 = off).
    #[arg(long, default_value_t = 0.0, value_parser = super::flags::probability)]
    top_p: f64,
    /// Sampler seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Preprocessing (see `var encode`).
    #[arg(long, default_value = "exact")]
    preprocess: Preprocess,
    /// Side of each tile in the grid.
    #[arg(long, default_value_t = 128, value_parser = super::flags::tile_side)]
    tile: u32,
    /// Input image.
    image: PathBuf,
    /// Output PNG.
    #[arg(long)]
    out: PathBuf,
}

/// Arguments of `var table`.
#[derive(clap::Args)]
pub struct TableArgs {
    /// Scale schedule of the tokenizer (not stored in checkpoints).
    #[arg(long, default_value = "1,2,3,4,5,6,8,10,13,16", value_delimiter = ',')]
    patch_nums: Vec<usize>,
    /// VQ-VAE checkpoint.
    #[arg(long)]
    vqvae: PathBuf,
    /// Keep only files with this name inside folders (e.g. `front.png`).
    #[arg(long)]
    name: Option<String>,
    /// Use at most this many images (evenly spaced over the sorted list).
    #[arg(long, value_parser = super::flags::count)]
    max_images: Option<usize>,
    /// Preprocessing (see `var encode`).
    #[arg(long, default_value = "exact")]
    preprocess: Preprocess,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Images or folders (searched recursively).
    #[arg(required = true)]
    images: Vec<PathBuf>,
}

/// Arguments of `var train`.
#[derive(clap::Args)]
pub struct TrainArgs {
    /// Image files or folders (searched recursively).
    #[arg(long, required = true, num_args = 1..)]
    images: Vec<PathBuf>,
    /// Keep only files with this name inside folders (e.g. `front.png`).
    #[arg(long)]
    name: Option<String>,
    /// Use at most this many images (evenly spaced over the sorted list).
    #[arg(long, value_parser = super::flags::count)]
    max_images: Option<usize>,
    /// Output tokenizer (safetensors, reference key layout).
    #[arg(long)]
    out: PathBuf,
    /// Codebook size (token ids stay below it; the FantasyVLN vocabulary holds 4096).
    #[arg(long, default_value_t = 1024)]
    vocab: usize,
    /// Latent channels.
    #[arg(long, default_value_t = 32)]
    z: usize,
    /// Base width (a multiple of 32; the official tokenizer has 160).
    #[arg(long, default_value_t = 32)]
    ch: usize,
    /// Width multipliers per level (5 levels: 16x downsampling).
    #[arg(long, default_value = "1,1,2,2,4", value_delimiter = ',')]
    ch_mult: Vec<usize>,
    /// Residual blocks per encoder level (the decoder has one more).
    #[arg(long, default_value_t = 1)]
    res_blocks: usize,
    /// Optimiser steps.
    #[arg(long, default_value_t = 1000, value_parser = super::flags::steps)]
    steps: usize,
    /// Images per step.
    #[arg(long, default_value_t = 4, value_parser = super::flags::count)]
    batch: usize,
    /// AdamW learning rate.
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// AdamW weight decay.
    #[arg(long, default_value_t = 0.0)]
    weight_decay: f64,
    /// Commitment loss weight.
    #[arg(long, default_value_t = 0.25, value_parser = super::flags::non_negative)]
    beta: f64,
    /// Dead-code restart period in steps (0 = off).
    #[arg(long, default_value_t = 25, value_parser = super::flags::period)]
    restart_every: usize,
    /// Stop after this many minutes (the last step finishes; the model is saved).
    #[arg(long, value_parser = super::flags::positive)]
    max_minutes: Option<f64>,
    /// Save weights as f16 (half the file size).
    #[arg(long)]
    half: bool,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Continue from this tokenizer (same architecture) instead of a random init.
    #[arg(long)]
    init: Option<PathBuf>,
}

/// Arguments of `var bench`.
#[derive(clap::Args)]
pub struct BenchArgs {
    /// Scale schedule of the tokenizer (not stored in checkpoints).
    #[arg(long, default_value = "1,2,3,4,5,6,8,10,13,16", value_delimiter = ',')]
    patch_nums: Vec<usize>,
    /// VQ-VAE checkpoint.
    #[arg(long)]
    vqvae: PathBuf,
    /// Images to encode per measurement (synthetic, at the tokenizer's size).
    #[arg(long, default_value_t = 16, value_parser = super::flags::count)]
    images: usize,
    /// Images per batch.
    #[arg(long, default_value_t = 8, value_parser = super::flags::count)]
    batch: usize,
    /// Thread counts to measure (default: 1 and all cores).
    #[arg(long, value_delimiter = ',', value_parser = super::flags::threads)]
    threads: Vec<usize>,
    /// Print JSON lines instead of text.
    #[arg(long)]
    json: bool,
}

/// Runs a `var` subcommand on `device` (`var train` on the CPU only).
pub fn run(cmd: Cmd, device: qwen25vl::device::DeviceSpec) -> Result<i32> {
    let dev = device.open()?;
    match cmd {
        Cmd::Check(a) => check(a, &dev),
        Cmd::Encode(a) => encode(a, &dev),
        Cmd::Decode(a) => decode(a, &dev),
        Cmd::Recon(a) => recon(a, &dev),
        Cmd::Table(a) => table(a, &dev),
        Cmd::Train(a) => {
            anyhow::ensure!(
                !device.is_cuda(),
                "var train runs on the CPU only (got --device {device})"
            );
            train(a)
        }
        Cmd::Bench(a) => bench(a, &dev),
    }
}

fn load_vae(path: &Path, patch_nums: &[usize], dev: &Device) -> Result<VqVae> {
    let opts = var::LoadOptions {
        patch_nums: patch_nums.to_vec(),
        ..Default::default()
    };
    VqVae::load_with(path, dev, &opts)
}

fn check(a: CheckArgs, dev: &Device) -> Result<i32> {
    let base = match &a.dir {
        Some(d) => CheckInputs::from_dir(d),
        None => {
            let (Some(vqvae), Some(var), Some(image), Some(expected)) =
                (&a.vqvae, &a.var, &a.image, &a.expected)
            else {
                bail!("var check: give --dir, or all of --vqvae, --var, --image and --expected");
            };
            CheckInputs {
                vqvae: vqvae.clone(),
                var: var.clone(),
                image: image.clone(),
                expected: expected.clone(),
            }
        }
    };
    let inp = CheckInputs {
        vqvae: a.vqvae.unwrap_or(base.vqvae),
        var: a.var.unwrap_or(base.var),
        image: a.image.unwrap_or(base.image),
        expected: a.expected.unwrap_or(base.expected),
    };
    let report = run_check(&inp, dev)?;
    for l in &report.lines {
        println!("{l}");
    }
    println!("{}", if report.pass { "PASS" } else { "FAIL" });
    Ok(if report.pass { 0 } else { 1 })
}

/// Picks at most `max` items evenly spaced over `items`.
fn evenly<T: Clone>(items: Vec<T>, max: Option<usize>) -> Vec<T> {
    match max {
        Some(m) if m > 0 && m < items.len() => {
            (0..m).map(|i| items[i * items.len() / m].clone()).collect()
        }
        _ => items,
    }
}

fn load_prepped(paths: &[PathBuf], size: u32, mode: Preprocess) -> Result<Vec<image::RgbImage>> {
    use rayon::prelude::*;
    paths
        .par_iter()
        .map(|p| preprocess(&load_rgb(p)?, size, mode).with_context(|| format!("{}", p.display())))
        .collect()
}

fn encode(a: EncodeArgs, dev: &Device) -> Result<i32> {
    let vae = load_vae(&a.vqvae, &a.patch_nums, dev)?;
    let sn = vae.cfg.patch_nums.len();
    if a.scales == 0 || a.scales > sn {
        bail!("--scales {} is outside 1..={sn}", a.scales);
    }
    let imgs = load_prepped(&a.images, vae.image_size() as u32, a.preprocess)?;
    let toks = vae.encode_images_with(&imgs, a.scales, Preprocess::Strict)?;
    let out: Vec<serde_json::Value> = a
        .images
        .iter()
        .zip(toks)
        .map(|(p, t)| {
            let tokens = if a.only_last {
                serde_json::json!(t[a.scales - 1])
            } else {
                serde_json::json!(t)
            };
            serde_json::json!({ "image": p.display().to_string(), "tokens": tokens })
        })
        .collect();
    println!("{}", serde_json::to_string(&out)?);
    Ok(0)
}

fn decode(a: DecodeArgs, dev: &Device) -> Result<i32> {
    let vae = load_vae(&a.vqvae, &a.patch_nums, dev)?;
    let text = std::fs::read_to_string(&a.tokens)
        .with_context(|| format!("reading {}", a.tokens.display()))?;
    let entries: Vec<serde_json::Value> = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a JSON list", a.tokens.display()))?;
    let mut names = Vec::new();
    let mut tokens: Vec<Vec<Vec<u32>>> = Vec::new();
    for (i, e) in entries.iter().enumerate() {
        let t = e
            .get("tokens")
            .with_context(|| format!("{}: entry {i} has no `tokens`", a.tokens.display()))?;
        let t: Vec<Vec<u32>> = serde_json::from_value(t.clone()).with_context(|| {
            format!("{}: entry {i}: `tokens` must be a list of scales (lists of ids); --only-last output cannot be decoded", a.tokens.display())
        })?;
        let stem = e
            .get("image")
            .and_then(|v| v.as_str())
            .and_then(|s| {
                Path::new(s)
                    .file_stem()
                    .and_then(|x| x.to_str())
                    .map(str::to_string)
            })
            .unwrap_or_else(|| i.to_string());
        names.push(format!("{i:03}_{stem}.png"));
        tokens.push(t);
    }
    if tokens.is_empty() {
        bail!("{}: no entries", a.tokens.display());
    }
    let upto = a
        .scales
        .unwrap_or_else(|| tokens.iter().map(|t| t.len()).min().unwrap_or(0));
    let imgs = vae.decode_tokens(&tokens, upto)?;
    for (img, n) in imgs.iter().zip(&names) {
        let p = a.out.join(n);
        save_image_atomic(img, &p)?;
        println!("{}", p.display());
    }
    Ok(0)
}

fn recon(a: ReconArgs, dev: &Device) -> Result<i32> {
    let vae = load_vae(&a.vqvae, &a.patch_nums, dev)?;
    let img = preprocess(&load_rgb(&a.image)?, vae.image_size() as u32, a.preprocess)
        .with_context(|| format!("{}", a.image.display()))?;
    let var = match &a.var {
        Some(p) => Some(Var::load(p, dev, &vae.cfg.patch_nums, None)?),
        None => None,
    };
    let opts = CompletionOptions {
        label: a
            .class
            .unwrap_or_else(|| var.as_ref().map(|v| v.cfg.num_classes as u32).unwrap_or(0)),
        cfg: a.cfg,
        sample: SampleOptions {
            top_k: a.top_k,
            top_p: a.top_p,
        },
        seed: a.seed,
    };
    let rows = recon_rows(&vae, var.as_ref().map(|v| (v, &opts)), &img)?;
    save_image_atomic(&grid(&rows, a.tile, 4)?, &a.out)?;
    println!(
        "wrote {} ({} row(s): input, then scales 1..{})",
        a.out.display(),
        rows.len(),
        vae.cfg.patch_nums.len()
    );
    Ok(0)
}

fn table(a: TableArgs, dev: &Device) -> Result<i32> {
    let vae = load_vae(&a.vqvae, &a.patch_nums, dev)?;
    let paths = evenly(collect_images(&a.images, a.name.as_deref())?, a.max_images);
    if paths.is_empty() {
        bail!("no images found under {:?}", a.images);
    }
    let imgs = load_prepped(&paths, vae.image_size() as u32, a.preprocess)?;
    let prefixes: Vec<usize> = (1..=vae.cfg.patch_nums.len()).collect();
    let rows = recon_table(&vae, &imgs, &prefixes)?;
    if a.json {
        println!("{}", serde_json::to_string(&rows)?);
        return Ok(0);
    }
    println!(
        "{} images, {}x{}; MSE on [0,1] pixels",
        imgs.len(),
        vae.image_size(),
        vae.image_size()
    );
    println!(
        "{:>7} {:>7} {:>16} {:>12}",
        "scales", "tokens", "pixels/token", "recon MSE"
    );
    for r in rows {
        println!(
            "{:>7} {:>7} {:>16.1} {:>12.6}",
            format!("1-{}", r.scales),
            r.tokens,
            r.pixels_per_token,
            r.mse
        );
    }
    Ok(0)
}

fn train(a: TrainArgs) -> Result<i32> {
    let cfg = VqVaeConfig {
        vocab_size: a.vocab,
        z_channels: a.z,
        ch: a.ch,
        ch_mult: a.ch_mult.clone(),
        num_res_blocks: a.res_blocks,
        beta: a.beta,
        ..VqVaeConfig::default()
    };
    cfg.validate()?;
    let paths = evenly(collect_images(&a.images, a.name.as_deref())?, a.max_images);
    if paths.is_empty() {
        bail!("no images found under {:?}", a.images);
    }
    let size = cfg.image_size() as u32;
    eprintln!("loading {} images at {size}x{size}", paths.len());
    let imgs = load_images(&paths, size)?;
    let (train_imgs, held) = split_holdout(&imgs, 0.05);
    let opts = TrainOptions {
        cfg: cfg.clone(),
        steps: a.steps,
        batch: a.batch,
        lr: a.lr,
        weight_decay: a.weight_decay,
        seed: a.seed,
        restart_every: a.restart_every,
        half: a.half,
        init: a.init.clone(),
    };
    let pb = ProgressBar::new(a.steps as u64);
    pb.set_style(
        ProgressStyle::with_template(
            "{bar:30} {pos}/{len} [{elapsed_precise}<{eta_precise}] {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let t0 = std::time::Instant::now();
    let max_s = a.max_minutes.map(|m| m * 60.0);
    let varmap = var::train::train(&train_imgs, &opts, |s| {
        pb.set_position(s.step as u64);
        pb.set_message(format!(
            "rec {:.4} vq {:.4} codes {}",
            s.rec, s.vq, s.codes_used
        ));
        if s.step % 50 == 0 {
            pb.suspend(|| {
                eprintln!(
                    "step {} rec {:.5} vq {:.5} codes {}",
                    s.step, s.rec, s.vq, s.codes_used
                )
            });
        }
        max_s.is_none_or(|m| t0.elapsed().as_secs_f64() < m)
    })?;
    pb.finish_and_clear();
    save(&varmap, &cfg, a.half, &a.out)?;
    eprintln!(
        "saved {} after {:.1} min",
        a.out.display(),
        t0.elapsed().as_secs_f64() / 60.0
    );
    if !held.is_empty() {
        let vae = VqVae::load(&a.out, &Device::Cpu)?;
        let rows = recon_table(&vae, &held, &[1, 4, vae.cfg.patch_nums.len()])?;
        for r in rows {
            eprintln!(
                "held-out ({} images) MSE scales 1-{}: {:.6}",
                held.len(),
                r.scales,
                r.mse
            );
        }
    }
    Ok(0)
}

fn bench(a: BenchArgs, dev: &Device) -> Result<i32> {
    let vae = load_vae(&a.vqvae, &a.patch_nums, dev)?;
    let imgs = synthetic_images(a.images, vae.image_size() as u32);
    let all = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let threads = if a.threads.is_empty() {
        vec![1, all]
    } else {
        a.threads.clone()
    };
    for t in threads {
        let f = bench_encode(&vae, &imgs, a.batch, t)?;
        if a.json {
            println!("{}", serde_json::to_string(&f)?);
        } else {
            println!(
                "encode {}: {} images {}x{}, batch {}, {} thread(s): {:.2} images/s ({:.2} s)",
                a.vqvae.display(),
                f.images,
                vae.image_size(),
                vae.image_size(),
                f.batch,
                f.threads,
                f.images_per_s,
                f.seconds
            );
        }
    }
    Ok(0)
}
