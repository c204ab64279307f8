//! `var recon` and `var table`: the reconstruction grid across scales (with the transformer's
//! completion when given) and the per-scale tokens, pixels per token and reconstruction MSE.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use candle_core::Device;
use var::image_io::{load_rgb, preprocess, save_image_atomic, Preprocess};
use var::recon::{grid, recon_rows, CompletionOptions};
use var::sample::SampleOptions;
use var::train::{collect_images, recon_table};
use var::Var;

use super::{evenly, load_prepped, load_vae};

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
    #[arg(long, default_value_t = 1.5, value_parser = crate::cmd::flags::finite)]
    cfg: f64,
    /// Top-k of the completion (1 = greedy).
    #[arg(long, default_value_t = 1, value_parser = crate::cmd::flags::count0)]
    top_k: usize,
    /// Top-p of the completion (0 = off).
    #[arg(long, default_value_t = 0.0, value_parser = crate::cmd::flags::probability)]
    top_p: f64,
    /// Sampler seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Preprocessing (see `var encode`).
    #[arg(long, default_value = "exact")]
    preprocess: Preprocess,
    /// Side of each tile in the grid.
    #[arg(long, default_value_t = 128, value_parser = crate::cmd::flags::tile_side)]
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
    #[arg(long, value_parser = crate::cmd::flags::count)]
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

pub(super) fn recon(a: ReconArgs, dev: &Device) -> Result<i32> {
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

pub(super) fn table(a: TableArgs, dev: &Device) -> Result<i32> {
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
