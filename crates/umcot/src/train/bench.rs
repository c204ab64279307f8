//! The training-throughput benchmark of `fantasyvln train bench`: the trainer's step (LoRA on
//! every language-model linear layer, the 4112 FantasyVLN token rows trainable, AdamW, global
//! gradient clipping, f32) on random token sequences, so that the same shapes can be timed in
//! PyTorch (`tools/train_bench/bench_torch.py`).

use std::path::PathBuf;
use std::time::Instant;

use crate::vocab::fantasy_token_list;
use anyhow::{ensure, Context, Result};
use candle_core::{Device, Tensor};
use qwen25vl::lora::{apply_lora, LoraConfig};
use qwen25vl::vocab::{ExtendedVocab, TokenRows};
use qwen25vl::weights::RandomInit;
use qwen25vl::{Config, ForwardInput, ForwardMode, Qwen25VL};
use rand::{Rng, SeedableRng};

use super::checkpoint::optimizer;
use super::loss::{masked_ce, Logits};
use super::optim::Grads;

/// Which architecture to time.
#[derive(Debug, Clone)]
pub enum BenchModel {
    /// The built-in `tiny` preset (the quickstart's model).
    Tiny,
    /// A Qwen2.5-VL `config.json` (in this directory), random-init weights.
    ConfigDir(PathBuf),
}

/// The workload.
#[derive(Debug, Clone)]
pub struct TrainBenchOptions {
    /// The model.
    pub model: BenchModel,
    /// Tokens per sequence.
    pub seq: usize,
    /// Sequences per step.
    pub batch: usize,
    /// The loss covers the last `answer` positions of each sequence.
    pub answer: usize,
    /// Timed steps (after `warmup` untimed ones).
    pub steps: usize,
    /// Untimed steps first.
    pub warmup: usize,
    /// LoRA rank and alpha.
    pub lora_r: usize,
    /// LoRA alpha.
    pub lora_alpha: f64,
    /// Seed of the weights and the token ids.
    pub seed: u64,
    /// Where the step runs.
    pub device: Device,
    /// Dtype of the frozen weights and activations (the trainable LoRA factors and token rows
    /// stay f32 master weights, the loss and the optimizer are f32).
    pub dtype: candle_core::DType,
}

/// Measured figures.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TrainBenchResult {
    /// Tokens per sequence.
    pub seq: usize,
    /// Sequences per step.
    pub batch: usize,
    /// Loss positions per sequence.
    pub answer: usize,
    /// Worker threads.
    pub threads: usize,
    /// Median step time (forward, backward, clip, AdamW), milliseconds.
    pub step_ms: f64,
    /// Fastest and slowest timed step.
    pub step_ms_min: f64,
    /// Slowest timed step.
    pub step_ms_max: f64,
    /// `batch * seq / step`.
    pub tokens_per_s: f64,
    /// `batch / step`.
    pub samples_per_s: f64,
    /// Trainable parameters.
    pub trainable_params: usize,
    /// Rows of the vocabulary before the FantasyVLN tokens (the PyTorch side's `--vocab`).
    pub base_vocab: usize,
    /// Loss of the first and last step (it must fall: the sequences repeat).
    pub first_loss: f64,
    /// Loss of the last step.
    pub last_loss: f64,
}

fn config(model: &BenchModel) -> Result<Config> {
    match model {
        BenchModel::Tiny => crate::navmodel::tiny_config(),
        BenchModel::ConfigDir(dir) => {
            let path = dir.join("config.json");
            Config::from_path(&path).with_context(|| format!("reading {}", path.display()))
        }
    }
}

/// Most tokens one benchmark step may hold (`--seq` x `--batch`).
pub const MAX_TOKENS: usize = 1 << 20;

/// Runs the benchmark on `opts.device` (on the CPU, threads: rayon's pool).
pub fn run(opts: &TrainBenchOptions) -> Result<TrainBenchResult> {
    ensure!(opts.seq >= 2, "--seq must be at least 2, got {}", opts.seq);
    ensure!(opts.batch > 0, "--batch must be positive");
    ensure!(opts.steps > 0, "--steps must be positive");
    ensure!(
        opts.seq.saturating_mul(opts.batch) <= MAX_TOKENS,
        "--seq x --batch = {} x {} is more than {MAX_TOKENS} tokens per step",
        opts.seq,
        opts.batch
    );
    ensure!(
        opts.answer > 0 && opts.answer < opts.seq,
        "--answer must be in 1..{} (the sequence length), got {}",
        opts.seq,
        opts.answer
    );
    let dev = opts.device.clone();
    let cfg = config(&opts.model)?;
    let init = match opts.model {
        BenchModel::Tiny => RandomInit::FanIn,
        BenchModel::ConfigDir(_) => RandomInit::Std(0.02),
    };
    let mut model = Qwen25VL::random_init(&cfg, opts.seed, init, opts.dtype, &dev)?;
    // The FantasyVLN rows appended after the base vocabulary, trainable.
    let base_rows = model.embed_tokens().dim(0)?;
    let rows = base_rows + fantasy_token_list().len();
    let vocab = ExtendedVocab {
        embed_tokens: TokenRows::extend(model.embed_tokens(), base_rows, rows)?,
        lm_head: if model.is_tied() {
            None
        } else {
            Some(TokenRows::extend(
                &model.lm_head().weight.clone(),
                base_rows,
                rows,
            )?)
        },
    };
    vocab.install(&mut model)?;
    let lora = LoraConfig {
        r: opts.lora_r,
        alpha: opts.lora_alpha,
        dropout: 0.0,
        ..LoraConfig::default()
    };
    apply_lora(model.model.linears_mut(), &lora, opts.seed)?;
    let params: Vec<_> = qwen25vl::trainable::Trainable::from_model(&mut model, Some(&vocab))
        .params
        .into_iter()
        .map(|p| (p.name, p.var))
        .collect();
    let trainable_params = params.iter().map(|(_, v)| v.elem_count()).sum();
    let mut opt = optimizer(params, 1e-4, 0.1, None)?;

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(opts.seed);
    let (b, l, a) = (opts.batch, opts.seq, opts.answer);
    // Any id but the image and video placeholders (those need pixels).
    let special = [cfg.image_token_id, cfg.video_token_id];
    let ids: Vec<u32> = (0..b * l)
        .map(|_| loop {
            let id = rng.random_range(0..rows as u32);
            if !special.contains(&id) {
                break id;
            }
        })
        .collect();
    let input_ids = Tensor::from_vec(ids.clone(), (b, l), &dev)?;
    let pos: Vec<i64> = (0..3)
        .flat_map(|_| (0..b).flat_map(|_| 0..l as i64))
        .collect();
    let position_ids = Tensor::from_vec(pos, (3, b, l), &dev)?;
    // Position t predicts token t + 1: the loss covers the last `a` next-token predictions.
    let targets: Vec<u32> = (0..b)
        .flat_map(|s| ids[s * l + l - a..(s + 1) * l].to_vec())
        .collect();
    let targets = Tensor::from_vec(targets, (1, b * a), &dev)?;
    let mask = Tensor::ones((1, b * a), candle_core::DType::F32, &dev)?;

    let mut times = Vec::with_capacity(opts.steps);
    let (mut first_loss, mut last_loss) = (f64::NAN, f64::NAN);
    for step in 0..opts.warmup + opts.steps {
        let t0 = Instant::now();
        vocab.install(&mut model)?;
        let inp = ForwardInput {
            input_ids: &input_ids,
            image_embeds: None,
            position_ids: &position_ids,
            attention_mask: None,
        };
        let hidden = model.forward_hidden(&inp, ForwardMode::Differentiable)?;
        // The trainer's form: the loss rows as one sequence of hidden states and the head.
        let h = hidden.narrow(1, l - a - 1, a)?;
        let h = h.reshape((b * a, h.dim(2)?))?;
        let logits = Logits::of_head(model.lm_head(), h)?;
        let ce = masked_ce(&logits, &targets, &mask)?;
        let loss = ce.loss.to_scalar::<f32>()? as f64;
        let mut grads = Grads::new();
        opt.accumulate(&mut grads, &ce.loss.backward()?)?;
        opt.clipped_step(&grads, 1e-4, 1.0, 1)?;
        // The step's work is queued on a GPU: wait for it before reading the clock.
        dev.synchronize()?;
        if step == 0 {
            first_loss = loss;
        }
        last_loss = loss;
        if step >= opts.warmup {
            times.push(t0.elapsed().as_secs_f64() * 1e3);
        }
    }
    times.sort_by(f64::total_cmp);
    let step_ms = times[times.len() / 2];
    Ok(TrainBenchResult {
        seq: l,
        batch: b,
        answer: a,
        threads: rayon::current_num_threads(),
        step_ms,
        step_ms_min: times[0],
        step_ms_max: *times.last().unwrap(),
        tokens_per_s: (b * l) as f64 / (step_ms / 1e3),
        samples_per_s: b as f64 / (step_ms / 1e3),
        trainable_params,
        base_vocab: base_rows,
        first_loss,
        last_loss,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A short run on the tiny preset: figures are finite and the repeated batch is learnt.
    #[test]
    fn tiny_bench_runs_and_learns_its_batch() -> Result<()> {
        let r = run(&TrainBenchOptions {
            model: BenchModel::Tiny,
            seq: 24,
            batch: 2,
            answer: 6,
            steps: 3,
            warmup: 1,
            lora_r: 8,
            lora_alpha: 16.0,
            seed: 3,
            device: Device::Cpu,
            dtype: candle_core::DType::F32,
        })?;
        assert!(r.step_ms > 0.0 && r.tokens_per_s.is_finite());
        assert!(r.trainable_params > 0);
        assert!(
            r.last_loss < r.first_loss,
            "{} -> {}",
            r.first_loss,
            r.last_loss
        );
        assert!(run(&TrainBenchOptions {
            answer: 24,
            ..TrainBenchOptions {
                model: BenchModel::Tiny,
                seq: 24,
                batch: 2,
                answer: 6,
                steps: 1,
                warmup: 0,
                lora_r: 8,
                lora_alpha: 16.0,
                seed: 3,
                device: Device::Cpu,
                dtype: candle_core::DType::F32,
            }
        })
        .is_err());
        Ok(())
    }
}
