//! The speed benchmark of `fantasyvln model bench`: a FantasyVLN-shaped prompt (text, then
//! current + history views each as `<|vision_start|>` + image pads + `<|vision_end|>` + one text
//! token, then text), timing vision encode, prefill (vision + LM, last-position logits) and
//! greedy generation, each the median of several runs.

use crate::generate::{GenerateOptions, Generator, Prompt, Sampling};
use crate::model::Qwen25VL;
use crate::ops::ForwardMode;
use crate::vision::Grid;
use anyhow::{bail, Result};
use candle_core::Tensor;
use rand::{Rng, SeedableRng};
use std::time::Instant;

/// Shape of the benchmark prompt.
#[derive(Debug, Clone)]
pub struct BenchShape {
    /// Text tokens before the images.
    pub text_before: usize,
    /// Images (3 current + history views).
    pub images: usize,
    /// Image side in pixels (a multiple of 28).
    pub image_side: usize,
    /// Text tokens after the images.
    pub text_after: usize,
    /// Tokens to generate.
    pub new_tokens: usize,
    /// Runs per figure (the median is reported).
    pub repeats: usize,
}

impl Default for BenchShape {
    /// `bench_small`'s shape: 60 + 23 x (1 + 64 + 1 + 1) + 60 = 1661 tokens, 5 new tokens, 3 runs.
    fn default() -> Self {
        Self {
            text_before: 60,
            images: 23,
            image_side: 224,
            text_after: 60,
            new_tokens: 5,
            repeats: 3,
        }
    }
}

/// Measured figures (milliseconds unless noted).
#[derive(Debug, Clone)]
pub struct BenchResult {
    /// Prompt length in tokens.
    pub prompt_tokens: usize,
    /// Vision encode of all images.
    pub vision_ms: f64,
    /// Vision encode per image.
    pub vision_per_image_ms: f64,
    /// Prefill: vision + LM over the prompt, logits of the last position.
    pub prefill_ms: f64,
    /// Full greedy generation of `new_tokens` tokens (vision + prefill + decode).
    pub generate_ms: f64,
    /// Decode speed after the prefill, tokens per second.
    pub decode_tok_per_s: f64,
    /// Actions per second as the paper defines APS: one call (vision + prefill + decode)
    /// yields `new_tokens` actions (5 in FantasyVLN), so `new_tokens / generate` in seconds.
    pub aps: f64,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

/// Builds the prompt ids, grids and random pixel values for `shape`.
pub fn build_inputs(
    model: &Qwen25VL,
    shape: &BenchShape,
    seed: u64,
) -> Result<(Vec<u32>, Vec<Grid>, Tensor)> {
    let cfg = model.config();
    let p = cfg.vision.patch_size;
    if !shape
        .image_side
        .is_multiple_of(p * cfg.vision.spatial_merge_size)
    {
        bail!(
            "image side {} is not a multiple of {}",
            shape.image_side,
            p * cfg.vision.spatial_merge_size
        );
    }
    let g = shape.image_side / p;
    let grid: Grid = [1, g, g];
    let n_img_tok = g * g / cfg.vision.merge_unit();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let text_hi = cfg
        .vision_start_token_id
        .min(cfg.image_token_id)
        .min(cfg.text.vocab_size as u32);
    let mut text = |n: usize, v: &mut Vec<u32>| {
        for _ in 0..n {
            v.push(rng.random_range(0..text_hi));
        }
    };
    let mut ids = Vec::new();
    text(shape.text_before, &mut ids);
    for _ in 0..shape.images {
        ids.push(cfg.vision_start_token_id);
        ids.extend(std::iter::repeat_n(cfg.image_token_id, n_img_tok));
        ids.push(cfg.vision_end_token_id);
        text(1, &mut ids);
    }
    text(shape.text_after, &mut ids);
    let rows = shape.images * g * g;
    let dim = cfg.vision.patch_dim();
    let mut prng = rand_chacha::ChaCha8Rng::seed_from_u64(seed + 1);
    let px: Vec<f32> = (0..rows * dim)
        .map(|_| prng.random_range(-1.8f32..2.1))
        .collect();
    let pv = Tensor::from_vec(px, (rows, dim), model.device())?;
    Ok((ids, vec![grid; shape.images], pv))
}

/// Runs the benchmark.
pub fn run(model: &Qwen25VL, shape: &BenchShape) -> Result<BenchResult> {
    if shape.repeats == 0 || shape.new_tokens == 0 {
        bail!("repeats and new_tokens must be positive");
    }
    let (ids, grids, pv) = build_inputs(model, shape, 7)?;
    let mut vision = Vec::new();
    let mut prefill = Vec::new();
    let mut generate = Vec::new();
    let mut decode = Vec::new();
    for _ in 0..shape.repeats {
        let t = Instant::now();
        let emb = model.encode_images(&pv, &grids, ForwardMode::Inference)?;
        // A GPU queues the work: wait for it before reading the clock.
        model.device().synchronize()?;
        vision.push(t.elapsed().as_secs_f64() * 1e3);

        let t = Instant::now();
        let emb2 = model.encode_images(&pv, &grids, ForwardMode::Inference)?;
        let mut g = Generator::new(model);
        let (logits, _) = g.prefill(&Prompt {
            ids: &ids,
            image_embeds: Some(&emb2),
            grids: &grids,
        })?;
        let _ = logits.to_vec1::<f32>()?;
        prefill.push(t.elapsed().as_secs_f64() * 1e3);
        drop(emb);

        let t = Instant::now();
        let emb3 = model.encode_images(&pv, &grids, ForwardMode::Inference)?;
        let mut g = Generator::new(model);
        let opts = GenerateOptions {
            max_new_tokens: shape.new_tokens,
            sampling: Sampling::Greedy,
            allowed_tokens: None,
            stop_tokens: vec![],
            ..Default::default()
        };
        let out = g.generate(
            &Prompt {
                ids: &ids,
                image_embeds: Some(&emb3),
                grids: &grids,
            },
            &opts,
        )?;
        model.device().synchronize()?;
        generate.push(t.elapsed().as_secs_f64() * 1e3);

        // Decode speed on the warm cache.
        let t = Instant::now();
        let mut tok = *out.last().unwrap();
        let steps = shape.new_tokens.max(2);
        for _ in 0..steps {
            let l = g.step(tok)?;
            tok = crate::generate::select_token(
                &l,
                Sampling::Greedy,
                None,
                &mut rand_chacha::ChaCha8Rng::seed_from_u64(0),
            )?;
        }
        model.device().synchronize()?;
        decode.push(steps as f64 / t.elapsed().as_secs_f64());
    }
    let vision_ms = median(vision);
    let generate_ms = median(generate);
    Ok(BenchResult {
        prompt_tokens: ids.len(),
        vision_ms,
        vision_per_image_ms: vision_ms / shape.images.max(1) as f64,
        prefill_ms: median(prefill),
        generate_ms,
        decode_tok_per_s: median(decode),
        aps: shape.new_tokens as f64 / (generate_ms / 1e3),
    })
}
