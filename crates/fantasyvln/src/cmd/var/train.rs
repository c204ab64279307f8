//! `var train`: trains a domain tokenizer (the VQ-VAE architecture at a configurable width) on
//! images, with a progress bar, and reports the held-out reconstruction error.

use std::path::PathBuf;

use anyhow::{bail, Result};
use candle_core::Device;
use indicatif::{ProgressBar, ProgressStyle};
use var::train::{collect_images, load_images, recon_table, save, split_holdout, TrainOptions};
use var::{VqVae, VqVaeConfig};

use super::evenly;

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
    #[arg(long, value_parser = crate::cmd::flags::count)]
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
    #[arg(long, default_value_t = 1000, value_parser = crate::cmd::flags::steps)]
    steps: usize,
    /// Images per step.
    #[arg(long, default_value_t = 4, value_parser = crate::cmd::flags::count)]
    batch: usize,
    /// AdamW learning rate.
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// AdamW weight decay.
    #[arg(long, default_value_t = 0.0)]
    weight_decay: f64,
    /// Commitment loss weight.
    #[arg(long, default_value_t = 0.25, value_parser = crate::cmd::flags::non_negative)]
    beta: f64,
    /// Dead-code restart period in steps (0 = off).
    #[arg(long, default_value_t = 25, value_parser = crate::cmd::flags::period)]
    restart_every: usize,
    /// Stop after this many minutes (the last step finishes; the model is saved).
    #[arg(long, value_parser = crate::cmd::flags::positive)]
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

pub(super) fn train(a: TrainArgs) -> Result<i32> {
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
