//! Training a domain tokenizer: the same VQ-VAE architecture (configurable width), trained with
//! reconstruction MSE + the multi-scale VQ loss (commitment weight beta, straight-through
//! codes), AdamW, on CPU. Saved as safetensors in the reference key layout, so
//! [`crate::VqVae::load`] and the reference PyTorch `VQVAE.load_state_dict` both read it.
//!
//! Codebook collapse is the known failure of small VQ training (spec var.md §5.12); codes that
//! no scale used during the last `restart_every` steps are re-seeded from random latent
//! vectors of the current batch (dead-code restart).

use crate::config::VqVaeConfig;
use crate::image_io::{images_to_tensor, load_rgb, preprocess, Preprocess};
use crate::vqvae::VqVae;
use crate::weights::{read_checkpoint, save_safetensors_atomic};
use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use image::RgbImage;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Training settings.
#[derive(Clone, Debug)]
pub struct TrainOptions {
    /// Architecture (vocab, z, ch, ch_mult, ...).
    pub cfg: VqVaeConfig,
    /// Optimiser steps.
    pub steps: usize,
    /// Images per step.
    pub batch: usize,
    /// AdamW learning rate.
    pub lr: f64,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// Seed (init, shuffling, restarts).
    pub seed: u64,
    /// Dead-code restart period in steps (0 = off).
    pub restart_every: usize,
    /// Save as f16 (halves the file) instead of f32.
    pub half: bool,
    /// Start from these weights (a tokenizer of the same architecture, `.pth` or
    /// `.safetensors`) instead of a random init: continues an earlier run.
    pub init: Option<PathBuf>,
}

/// Lists image files (png/jpg) under `roots` recursively, sorted; `name` keeps only files with
/// that exact file name (e.g. `front.png`).
pub fn collect_images(roots: &[PathBuf], name: Option<&str>) -> Result<Vec<PathBuf>> {
    fn walk(dir: &Path, name: Option<&str>, out: &mut Vec<PathBuf>) -> Result<()> {
        for e in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
            let p = e?.path();
            if p.is_dir() {
                walk(&p, name, out)?;
            } else {
                let ext_ok = matches!(
                    p.extension()
                        .and_then(|e| e.to_str())
                        .map(|e| e.to_ascii_lowercase())
                        .as_deref(),
                    Some("png" | "jpg" | "jpeg")
                );
                let name_ok =
                    name.is_none_or(|n| p.file_name().and_then(|f| f.to_str()) == Some(n));
                if ext_ok && name_ok {
                    out.push(p);
                }
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    for r in roots {
        if r.is_file() {
            out.push(r.clone());
        } else if r.is_dir() {
            walk(r, name, &mut out)?;
        } else {
            bail!("{}: no such file or folder", r.display());
        }
    }
    out.sort();
    Ok(out)
}

/// Loads and preprocesses images in parallel to `size x size` ([`Preprocess::Exact`]).
pub fn load_images(paths: &[PathBuf], size: u32) -> Result<Vec<RgbImage>> {
    paths
        .par_iter()
        .map(|p| {
            preprocess(&load_rgb(p)?, size, Preprocess::Exact)
                .with_context(|| format!("{}", p.display()))
        })
        .collect()
}

/// Deterministic split of a sorted list: every `k`-th item (k = round(1/frac)) is held out.
pub fn split_holdout<T: Clone>(items: &[T], frac: f64) -> (Vec<T>, Vec<T>) {
    if frac <= 0.0 {
        return (items.to_vec(), Vec::new());
    }
    let k = (1.0 / frac).round().max(2.0) as usize;
    let (mut tr, mut te) = (Vec::new(), Vec::new());
    for (i, it) in items.iter().enumerate() {
        if i % k == k - 1 {
            te.push(it.clone())
        } else {
            tr.push(it.clone())
        }
    }
    (tr, te)
}

/// Per-step statistics.
#[derive(Clone, Debug)]
pub struct StepStats {
    /// Step index (1-based).
    pub step: usize,
    /// Reconstruction MSE on [-1,1] pixels.
    pub rec: f32,
    /// VQ loss (beta·commitment + codebook).
    pub vq: f32,
    /// Distinct codes used in this batch over all scales.
    pub codes_used: usize,
}

/// Trains a tokenizer on `images` (already `size x size`); calls `on_step` after each step and
/// stops early when it returns false. Returns the trained variables. A step whose loss is NaN or
/// infinite stops the run with an error naming the step (the caller saves nothing).
pub fn train(
    images: &[RgbImage],
    opts: &TrainOptions,
    mut on_step: impl FnMut(&StepStats) -> bool,
) -> Result<VarMap> {
    opts.cfg.validate()?;
    if !(1..=4096).contains(&opts.batch) {
        bail!("batch = {} is out of range (1..=4096)", opts.batch);
    }
    if !(opts.lr.is_finite() && opts.lr > 0.0 && opts.weight_decay.is_finite()) {
        bail!(
            "lr = {} and weight_decay = {} must be finite (lr > 0)",
            opts.lr,
            opts.weight_decay
        );
    }
    if images.is_empty() {
        bail!("no training images");
    }
    let size = opts.cfg.image_size() as u32;
    if let Some((i, img)) = images
        .iter()
        .enumerate()
        .find(|(_, im)| im.dimensions() != (size, size))
    {
        bail!(
            "training image {i} is {:?}, expected {size}x{size}",
            img.dimensions()
        );
    }
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
    let model = VqVae::new(vb, &opts.cfg)?;
    if let Some(p) = &opts.init {
        init_from(&varmap, p)?;
    }
    let params = ParamsAdamW {
        lr: opts.lr,
        weight_decay: opts.weight_decay,
        ..Default::default()
    };
    let mut opt = AdamW::new(varmap.all_vars(), params)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(opts.seed);
    let mut order: Vec<usize> = (0..images.len()).collect();
    order.shuffle(&mut rng);
    let mut cursor = 0;
    let v = opts.cfg.vocab_size;
    let mut hits = vec![0u32; v];
    for step in 1..=opts.steps {
        let mut batch = Vec::with_capacity(opts.batch);
        for _ in 0..opts.batch {
            if cursor == order.len() {
                order.shuffle(&mut rng);
                cursor = 0;
            }
            let mut img = images[order[cursor]].clone();
            if rng.random::<bool>() {
                image::imageops::flip_horizontal_in_place(&mut img);
            }
            batch.push(img);
            cursor += 1;
        }
        let x = images_to_tensor(&batch, &dev)?;
        let (rec, vq, used) = model.forward_train(&x)?;
        let rec_loss = (rec - &x)?.sqr()?.mean_all()?;
        let loss = (&rec_loss + &vq)?;
        opt.backward_step(&loss)?;
        let mut distinct = vec![false; v];
        for s in &used {
            for &id in s {
                distinct[id as usize] = true;
                hits[id as usize] += 1;
            }
        }
        let stats = StepStats {
            step,
            rec: rec_loss.to_scalar::<f32>()?,
            vq: vq.to_scalar::<f32>()?,
            codes_used: distinct.iter().filter(|&&d| d).count(),
        };
        if !(stats.rec.is_finite() && stats.vq.is_finite()) {
            bail!(
                "training diverged at step {step}: reconstruction loss {}, VQ loss {} \
                 (lr = {}); nothing was saved: lower --lr",
                stats.rec,
                stats.vq,
                opts.lr
            );
        }
        if !on_step(&stats) {
            break;
        }
        if opts.restart_every > 0 && step % opts.restart_every == 0 && step < opts.steps {
            restart_dead_codes(&model, &varmap, &x, &hits, &mut rng)?;
            hits.iter_mut().for_each(|h| *h = 0);
        }
    }
    Ok(varmap)
}

/// Overwrites every variable of `varmap` with the tensor of the same key in checkpoint `path`
/// (converted to f32); a missing key or a different shape is an error naming the key.
fn init_from(varmap: &VarMap, path: &Path) -> Result<()> {
    let map = read_checkpoint(path, DType::F32, &Device::Cpu)?;
    let data = varmap.data().lock().expect("varmap lock");
    for (k, v) in data.iter() {
        let t = map
            .get(k)
            .with_context(|| format!("{}: missing key `{k}`", path.display()))?;
        if t.dims() != v.dims() {
            bail!(
                "{}: key `{k}` has shape {:?}, the model has {:?}",
                path.display(),
                t.dims(),
                v.dims()
            );
        }
        v.set(t)
            .with_context(|| format!("{}: setting `{k}`", path.display()))?;
    }
    Ok(())
}

/// Re-seeds codebook rows with zero hits from random latent vectors of batch `x`.
fn restart_dead_codes(
    model: &VqVae,
    varmap: &VarMap,
    x: &Tensor,
    hits: &[u32],
    rng: &mut impl Rng,
) -> Result<()> {
    let dead: Vec<usize> = hits
        .iter()
        .enumerate()
        .filter(|(_, &h)| h == 0)
        .map(|(i, _)| i)
        .collect();
    if dead.is_empty() {
        return Ok(());
    }
    let f = model.encode_f(x)?.detach(); // B,C,H,W
    let (b, c, h, w) = f.dims4()?;
    let z = f.permute((0, 2, 3, 1))?.reshape((b * h * w, c))?;
    // Latents at the coarse scales are area averages; mix full-res vectors and pooled ones.
    let pooled = model
        .quantize
        .area(&f, model.cfg.patch_nums[0])?
        .permute((0, 2, 3, 1))?
        .reshape((b, c))?;
    let pool = Tensor::cat(&[&z, &pooled], 0)?;
    let n = pool.dim(0)?;
    let data = varmap.data().lock().expect("varmap lock");
    let emb = data
        .get("quantize.embedding.weight")
        .context("varmap lacks quantize.embedding.weight")?;
    let mut rows = emb.as_tensor().to_vec2::<f32>()?;
    let pool_rows = pool.to_vec2::<f32>()?;
    for &d in &dead {
        let src = &pool_rows[rng.random_range(0..n)];
        for (j, r) in rows[d].iter_mut().enumerate() {
            *r = src[j] + 0.01 * (rng.random::<f32>() - 0.5);
        }
    }
    let flat: Vec<f32> = rows.into_iter().flatten().collect();
    emb.set(&Tensor::from_vec(flat, (hits.len(), c), &Device::Cpu)?)?;
    Ok(())
}

/// The trained variables as a state dict in the reference key layout (plus the
/// `quantize.ema_vocab_hit_SV` buffer, zero-filled), optionally cast to f16.
pub fn state_dict(
    varmap: &VarMap,
    cfg: &VqVaeConfig,
    half: bool,
) -> Result<HashMap<String, Tensor>> {
    let data = varmap.data().lock().expect("varmap lock");
    let mut out = HashMap::new();
    for (k, v) in data.iter() {
        let t = v.as_tensor().detach();
        out.insert(k.clone(), if half { t.to_dtype(DType::F16)? } else { t });
    }
    let dt = if half { DType::F16 } else { DType::F32 };
    out.insert(
        "quantize.ema_vocab_hit_SV".into(),
        Tensor::zeros((cfg.patch_nums.len(), cfg.vocab_size), dt, &Device::Cpu)?,
    );
    Ok(out)
}

/// Saves the trained tokenizer atomically.
pub fn save(varmap: &VarMap, cfg: &VqVaeConfig, half: bool, path: &Path) -> Result<()> {
    save_safetensors_atomic(&state_dict(varmap, cfg, half)?, path)
}

/// One row of the reconstruction table.
#[derive(Clone, Debug, serde::Serialize)]
pub struct TableRow {
    /// Number of scales in the prefix.
    pub scales: usize,
    /// Tokens per image.
    pub tokens: usize,
    /// Pixels per token (`S²/tokens`).
    pub pixels_per_token: f64,
    /// Mean squared error on [0,1] pixels (mean over images, channels, pixels).
    pub mse: f64,
}

/// Reconstruction MSE per scale prefix (`prefixes`, 1-based) over `images` (`S x S`), in
/// batches.
pub fn recon_table(vae: &VqVae, images: &[RgbImage], prefixes: &[usize]) -> Result<Vec<TableRow>> {
    let s = vae.image_size();
    let mut sums = vec![0f64; prefixes.len()];
    for chunk in images.chunks(8) {
        let x = images_to_tensor(chunk, vae.device())?;
        let recs = vae.reconstruct_prefixes(&x, prefixes)?;
        for (i, r) in recs.iter().enumerate() {
            // [-1,1] -> [0,1]: squared error scales by 1/4.
            let se = (r - &x)?.sqr()?.sum_all()?.to_scalar::<f32>()? as f64 / 4.0;
            sums[i] += se;
        }
    }
    let n = (images.len() * 3 * s * s) as f64;
    Ok(prefixes
        .iter()
        .zip(sums)
        .map(|(&k, se)| {
            let tokens = vae.cfg.tokens_upto(k);
            TableRow {
                scales: k,
                tokens,
                pixels_per_token: (s * s) as f64 / tokens as f64,
                mse: se / n,
            }
        })
        .collect())
}
