//! `fantasyvln var ...`: the VAR tokenizer and transformer: parity check against a reference
//! fixture, encode images to tokens, decode tokens to images, the reconstruction-across-scales
//! grid, the per-scale compression/MSE table, training a domain tokenizer, benchmark.
//!
//! The files: `check`, `tokens` (encode, decode), `recon` (recon, table), `train` and `bench`;
//! this one holds the subcommands and the loading shared by them.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use candle_core::Device;
use var::image_io::{load_rgb, preprocess, Preprocess};
use var::VqVae;

mod bench;
mod check;
mod recon;
mod tokens;
mod train;

pub use bench::BenchArgs;
pub use check::CheckArgs;
pub use recon::{ReconArgs, TableArgs};
pub use tokens::{DecodeArgs, EncodeArgs};
pub use train::TrainArgs;

use bench::bench;
use check::check;
use recon::{recon, table};
use tokens::{decode, encode};
use train::train;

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
