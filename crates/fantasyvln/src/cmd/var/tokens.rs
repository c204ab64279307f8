//! `var encode` and `var decode`: images to VAR tokens (JSON on stdout) and tokens back to PNGs.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::Device;
use var::image_io::{save_image_atomic, Preprocess};

use super::{load_prepped, load_vae};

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
    #[arg(long, value_parser = crate::cmd::flags::count)]
    scales: Option<usize>,
    /// Output folder; image i is written as `<stem>.png` (or `i.png`).
    #[arg(long)]
    out: PathBuf,
}

pub(super) fn encode(a: EncodeArgs, dev: &Device) -> Result<i32> {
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

pub(super) fn decode(a: DecodeArgs, dev: &Device) -> Result<i32> {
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
