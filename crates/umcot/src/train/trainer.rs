//! `fantasyvln train`: the resumable training loop over a sample store.
//!
//! Per iteration it takes `batch_size * grad_accum` samples in a seeded per-epoch order, renders
//! each in every enabled mode with the one prompt builder, and runs [`train_iteration`]
//! (Algorithm 1 or an ablation). Loss is computed on answer tokens only. Vision embeddings of
//! the store's frames are computed once (the tower is frozen). Checkpoints (adapter in the PEFT
//! layout + new token rows, optimizer moments, step, data cursor) are written atomically every
//! `checkpoint_every` steps; `resume` continues from the newest so that the losses after resuming
//! equal those of an uninterrupted run. One JSON line of metrics per step goes to `metrics.jsonl`;
//! its curves are drawn to `plots/*.png` at every checkpoint.

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use candle_core::{Device, Tensor};
use indicatif::{ProgressBar, ProgressStyle};
use qwen25vl::Grid;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use super::algorithm::{
    train_iteration, Alignment, BranchModel, BranchTargets, IterationStats, ModeBatch, StepSettings,
};
use super::checkpoint::{write_atomic, CheckpointDir};
use super::optim::{AdamW, AdamWConfig, CosineSchedule};
use crate::navmodel::{build_batch, ModelSpec, NavModel, SeqBatch, SeqInput};
use crate::store::SampleStore;
use crate::Mode;

/// The whole training configuration (`train.toml`).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// The policy network.
    #[serde(default = "default_model")]
    pub model: ModelSpec,
    /// Where the samples come from.
    pub data: DataConfig,
    /// Optimisation.
    #[serde(default)]
    pub train: TrainSettings,
}

fn default_model() -> ModelSpec {
    ModelSpec::tiny(0)
}

/// The `[data]` table.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// The sample store written by `fantasyvln prepare`.
    pub samples: PathBuf,
    /// Enabled modes (the paper's Table 3 rows): any of non_cot, t_cot, v_cot, mm_cot.
    #[serde(default = "default_modes")]
    pub modes: Vec<String>,
}

fn default_modes() -> Vec<String> {
    Mode::ALL.iter().map(|m| m.name().to_string()).collect()
}

/// The `[train]` table; defaults are the paper's (ms-swift) settings.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainSettings {
    /// Run directory: checkpoints, metrics, final adapter.
    pub out: PathBuf,
    /// Iterations (each takes one or two optimizer steps, per the alignment).
    pub steps: usize,
    /// Samples per micro-batch.
    pub batch_size: usize,
    /// Micro-batches accumulated per iteration.
    pub grad_accum: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// AdamW decoupled weight decay.
    pub weight_decay: f64,
    /// Fraction of the steps spent in linear warmup.
    pub warmup_ratio: f64,
    /// Global gradient-norm clip (0 disables).
    pub max_grad_norm: f64,
    /// `paper` (Algorithm 1), `mean` (the official release: mean of the four losses), `none`.
    pub alignment: Alignment,
    /// The CoT branches take part in every `cot_every`-th iteration only; the others are the
    /// non-CoT step alone (Algorithm 1's first step). 1 is the paper. A CoT branch costs 10 to
    /// 40 times the tokens of the non-CoT answer, so on a CPU budget a larger value buys the
    /// inference-time (non-CoT) branch many more updates.
    pub cot_every: usize,
    /// Seed of the data order.
    pub seed: u64,
    /// Steps between checkpoints (0: only at the end).
    pub checkpoint_every: usize,
    /// Checkpoints kept (0 keeps all).
    pub keep_checkpoints: usize,
    /// `cpu`, or `cuda` / `cuda:N` (a build with `--features cuda`; pair it with
    /// `model.dtype = "bf16"`).
    pub device: String,
    /// Consecutive iterations with a NaN or infinite loss or gradient tolerated (their updates
    /// skipped) before the run stops with an error; 0 stops at the first.
    pub max_nonfinite_steps: usize,
}

/// The device a `train.device` value names (the one parser of `--device`:
/// [`qwen25vl::device::DeviceSpec`]).
pub(crate) fn device(name: &str) -> Result<Device> {
    qwen25vl::device::open_named("train.device", name)
}

impl Default for TrainSettings {
    fn default() -> Self {
        TrainSettings {
            out: PathBuf::from("runs/train"),
            steps: 1000,
            batch_size: 1,
            grad_accum: 1,
            lr: 1e-4,
            weight_decay: 0.1,
            warmup_ratio: 0.05,
            max_grad_norm: 1.0,
            alignment: Alignment::Paper,
            cot_every: 1,
            seed: 0,
            checkpoint_every: 100,
            keep_checkpoints: 2,
            device: "cpu".into(),
            max_nonfinite_steps: 0,
        }
    }
}

impl TrainConfig {
    /// Reads a TOML config; errors name the file and the field.
    pub fn from_file(path: &Path) -> Result<TrainConfig> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let cfg: TrainConfig =
            toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        cfg.validate()
            .with_context(|| format!("in {}", path.display()))?;
        Ok(cfg)
    }

    /// The enabled modes, parsed.
    pub fn modes(&self) -> Result<Vec<Mode>> {
        let mut modes = Vec::new();
        for name in &self.data.modes {
            let m = Mode::from_name(name).context("data.modes")?;
            if !modes.contains(&m) {
                modes.push(m);
            }
        }
        modes.sort();
        Ok(modes)
    }

    /// Checks the values.
    pub fn validate(&self) -> Result<()> {
        let modes = self.modes()?;
        ensure!(!modes.is_empty(), "data.modes is empty");
        if self.train.alignment != Alignment::Mean {
            ensure!(
                modes.contains(&Mode::NonCot),
                "train.alignment = {:?} needs non_cot in data.modes (use alignment = \"mean\" otherwise)",
                self.train.alignment
            );
        }
        ensure!(self.train.steps > 0, "train.steps must be > 0");
        ensure!(self.train.cot_every > 0, "train.cot_every must be > 0");
        ensure!(
            self.train.cot_every == 1 || modes.contains(&Mode::NonCot),
            "train.cot_every = {} needs non_cot in data.modes (it is what the other iterations train)",
            self.train.cot_every
        );
        ensure!(self.train.batch_size > 0, "train.batch_size must be > 0");
        ensure!(self.train.grad_accum > 0, "train.grad_accum must be > 0");
        super::bounds::check(self)?;
        ensure!(
            (0.0..1.0).contains(&self.train.warmup_ratio),
            "train.warmup_ratio must be in [0, 1)"
        );
        Ok(())
    }
}

/// The state that makes a run resumable (`state.json` of a checkpoint).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RunState {
    /// Iterations done.
    pub step: usize,
    /// Samples consumed so far (position in the seeded stream of epochs).
    pub cursor: usize,
    /// Loss of the first iteration.
    pub initial_loss: Option<f64>,
    /// Loss of the last iteration.
    pub last_loss: Option<f64>,
}

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StepRecord {
    /// Iteration number (1-based).
    pub step: usize,
    /// Learning rate of the iteration.
    pub lr: f64,
    /// Total objective.
    pub loss: f64,
    /// Mean alignment term of the CoT branches (paper mode).
    pub align: Option<f64>,
    /// Mean `KL(P || Q)` of the CoT branches' action distributions to the non-CoT targets.
    #[serde(default)]
    pub align_kl: Option<f64>,
    /// Per mode: loss, token accuracy, action accuracy, alignment.
    pub modes: BTreeMap<String, super::algorithm::ModeStats>,
    /// Pre-clip gradient norms of the iteration's steps.
    pub grad_norms: Vec<f64>,
    /// Throughput of the iteration (samples per second, all modes of a sample count once).
    pub samples_per_s: f64,
}

/// What a finished run reports.
#[derive(Debug, Clone, Serialize)]
pub struct TrainReport {
    /// Iterations run in total (including before a resume).
    pub steps: usize,
    /// Loss of the first iteration.
    pub initial_loss: f64,
    /// Loss of the last iteration.
    pub final_loss: f64,
    /// The newest checkpoint's model directory (load with [`NavModel::load`]); `None` when a
    /// run stopped early before its first checkpoint.
    pub model_dir: Option<PathBuf>,
    /// The metrics file.
    pub metrics: PathBuf,
}

/// One sample rendered in one mode: token ids, which rows carry loss, targets.
struct Rendered {
    ids: Vec<u32>,
    images: Vec<String>,
    rows: Vec<usize>,
    targets: Vec<u32>,
    reasoning: Vec<f32>,
    actions: Vec<usize>,
}

/// The model adapter of [`train_iteration`].
struct Branches<'a> {
    nav: &'a mut NavModel,
}

impl BranchModel for Branches<'_> {
    type Input = SeqBatch;
    fn logits(&mut self, _mode: Mode, input: &SeqBatch, grad: bool) -> Result<Tensor> {
        Ok(self.nav.gathered_logits(input, grad)?.unsqueeze(0)?)
    }
}

/// How a run is driven (not part of the config: the same config resumes).
#[derive(Debug, Clone, Copy, Default)]
pub struct RunOptions {
    /// Continue from the newest checkpoint under `train.out`.
    pub resume: bool,
    /// Show progress bars.
    pub progress: bool,
    /// Stop after this many iterations of this process (as if interrupted), e.g. for tests.
    pub stop_after: Option<usize>,
    /// Let `resume` continue a run recorded with another config or sample store.
    pub allow_config_change: bool,
}

/// Runs (or resumes) a training run in this process alone.
pub fn train(cfg: &TrainConfig, run: RunOptions) -> Result<TrainReport> {
    train_with(cfg, run, &super::dist::DistEnv::single())
}

/// Runs (or resumes) one rank of a data-parallel run ([`super::dist`]): this rank's block of
/// each iteration's samples, gradients averaged over the ranks; rank 0 alone locks the run
/// directory and writes checkpoints, metrics and plots. At world size 1 this is [`train`].
pub fn train_with(
    cfg: &TrainConfig,
    run: RunOptions,
    dist: &super::dist::DistEnv,
) -> Result<TrainReport> {
    let (resume, progress) = (run.resume, run.progress && dist.is_main());
    cfg.validate()?;
    let device = dist.device(&cfg.train.device)?;
    let collective = dist.connect(&device)?;
    let modes = cfg.modes()?;
    let s = &cfg.train;
    let store = SampleStore::open(&cfg.data.samples)?;
    let usable: Vec<usize> = (0..store.len())
        .filter(|&i| modes.iter().all(|m| store.samples()[i].has_mode(*m)))
        .collect();
    ensure!(
        !usable.is_empty(),
        "{}: no sample can be rendered in all of the modes {:?}",
        cfg.data.samples.display(),
        cfg.data.modes
    );
    if usable.len() < store.len() {
        tracing::warn!(
            "{} of {} samples lack one of the enabled modes and are skipped",
            store.len() - usable.len(),
            store.len()
        );
    }

    let ckpts = CheckpointDir::new(s.out.join("checkpoints"));
    let metrics_path = s.out.join("metrics.jsonl");
    let main = dist.is_main();
    let _lock = main
        .then(|| super::rundir::lock(&s.out, "train"))
        .transpose()?;
    let latest = if resume {
        super::rundir::newest_intact(&ckpts, &device)?
    } else {
        None
    };
    let (mut nav, mut state, opt_state) = match latest {
        Some(c) => (c.nav, c.state, Some(c.optimizer)),
        None => {
            if main && !resume && ckpts.latest()?.is_some() {
                bail!("{} already holds checkpoints: pass --resume to continue, or choose another train.out", s.out.display());
            }
            (
                NavModel::new(&cfg.model, &device)?,
                RunState {
                    step: 0,
                    cursor: 0,
                    initial_loss: None,
                    last_loss: None,
                },
                None,
            )
        }
    };
    if opt_state.is_some() {
        ensure!(
            nav.spec == cfg.model,
            "the checkpoint's model spec differs from the config's [model]"
        );
    }
    let resumed = opt_state.is_some().then_some(&state);
    if main {
        super::rundir::admit(&s.out, cfg, &store, resumed, run.allow_config_change)?;
    }
    let mut opt = optimizer(nav.trainable(), s.lr, s.weight_decay, opt_state)?;
    opt.set_collective(collective);
    if let Some(c) = opt.collective_mut() {
        super::dist::ensure_same(
            c,
            &[state.step, state.cursor],
            "the run's step and cursor",
            &device,
        )?;
    }
    opt.broadcast_params_from_rank0()?;
    if main {
        truncate_metrics(&metrics_path, state.step)?;
    }

    // Frame embeddings once (frozen tower) or, with trainable vision adapters, the frames'
    // patches (encoded in every step's graph); then every sample rendered in every mode.
    let frames = frame_store(&mut nav, &store, &usable, progress)?;
    let rendered = render_all(&nav, &store, &usable, &modes, &frames.by_hash)?;

    let action_ids = Tensor::new(&nav.action_ids(), &device)?;
    let sched = CosineSchedule::with_ratio(s.steps, s.warmup_ratio);
    // This rank's samples per iteration; the iteration takes `world_size` times as many.
    let per_iter = s.batch_size * s.grad_accum;
    let (rank_offset, global_per_iter) = (dist.rank * per_iter, dist.world_size * per_iter);
    let bar = progress_bar(
        progress,
        s.steps,
        "train",
        "{prefix} [{bar:30}] {pos}/{len} {msg} ETA {eta}",
    );
    bar.set_position(state.step as u64);
    let mut metrics = main
        .then(|| {
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&metrics_path)
                .with_context(|| format!("opening {}", metrics_path.display()))
        })
        .transpose()?;
    let order = EpochOrder {
        n: usable.len(),
        seed: s.seed,
    };
    let stop_at = run
        .stop_after
        .map(|n| (state.step + n).min(s.steps))
        .unwrap_or(s.steps);
    let mut guard = super::guard::NonFiniteGuard::new(s.max_nonfinite_steps);
    while state.step < stop_at {
        let t0 = Instant::now();
        let picks: Vec<usize> = (0..per_iter)
            .map(|k| order.at(state.cursor + rank_offset + k))
            .collect();
        // Iterations 1, 1 + k, 1 + 2k, ... carry the CoT branches (all of them with k = 1).
        let with_cot = state.step.is_multiple_of(s.cot_every);
        let mut micro = Vec::with_capacity(s.grad_accum);
        for chunk in picks.chunks(s.batch_size) {
            let mut batches = Vec::with_capacity(modes.len());
            for (mi, &mode) in modes.iter().enumerate() {
                if !with_cot && mode != Mode::NonCot {
                    continue;
                }
                let seqs: Vec<&Rendered> = chunk.iter().map(|&k| &rendered[k][mi]).collect();
                batches.push(mode_batch(&nav, mode, &seqs, &frames, &device)?);
            }
            micro.push(batches);
        }
        let lr = s.lr * sched.factor(state.step);
        let settings = StepSettings {
            alignment: s.alignment,
            lr,
            max_grad_norm: s.max_grad_norm,
        };
        let mut stats = train_iteration(
            &mut Branches { nav: &mut nav },
            &mut opt,
            &micro,
            &action_ids,
            settings,
        )?;
        if let Some(c) = opt.collective_mut() {
            super::dist::mean_stats(c, &mut stats, &device)?;
        }
        guard.check(state.step + 1, stats.loss, &stats.grad_norms)?;
        state.step += 1;
        state.cursor += global_per_iter;
        state.initial_loss.get_or_insert(stats.loss);
        state.last_loss = Some(stats.loss);
        let rec = record(
            &stats,
            state.step,
            lr,
            global_per_iter as f64 / t0.elapsed().as_secs_f64(),
        );
        if let Some(metrics) = metrics.as_mut() {
            writeln!(metrics, "{}", serde_json::to_string(&rec)?)?;
        }
        bar.set_message(format!("loss {:.3}", stats.loss));
        bar.inc(1);
        if let Some(metrics) = metrics.as_mut().filter(|_| {
            (s.checkpoint_every > 0 && state.step.is_multiple_of(s.checkpoint_every))
                || state.step == s.steps
        }) {
            metrics.sync_all()?;
            save_checkpoint(&ckpts, &mut nav, &opt, &state, s.keep_checkpoints)?;
            // A chart that fails to draw must not stop a run: say so and go on.
            if let Err(e) = super::plots::write_plots(&metrics_path, &s.out.join("plots")) {
                tracing::warn!("plotting {}: {e:#}", metrics_path.display());
            }
        }
    }
    bar.finish_and_clear();
    let last = ckpts.latest()?;
    Ok(TrainReport {
        steps: state.step,
        initial_loss: state.initial_loss.unwrap_or(f64::NAN),
        final_loss: state.last_loss.unwrap_or(f64::NAN),
        model_dir: last.map(|d| d.join("model")),
        metrics: metrics_path,
    })
}

/// A bar of `len` steps with `template`, or a hidden one.
pub(crate) fn progress_bar(
    show: bool,
    len: usize,
    prefix: &'static str,
    template: &str,
) -> ProgressBar {
    let bar = if show {
        ProgressBar::new(len as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template(template).unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_prefix(prefix);
    bar
}

/// The seeded stream of sample indices: epoch `e` is a permutation seeded by `(seed, e)`.
pub(crate) struct EpochOrder {
    pub(crate) n: usize,
    pub(crate) seed: u64,
}

impl EpochOrder {
    pub(crate) fn at(&self, k: usize) -> usize {
        let (epoch, i) = (k / self.n, k % self.n);
        let mut perm: Vec<usize> = (0..self.n).collect();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
            self.seed ^ (epoch as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
        );
        perm.shuffle(&mut rng);
        perm[i]
    }
}

fn record(stats: &IterationStats, step: usize, lr: f64, samples_per_s: f64) -> StepRecord {
    StepRecord {
        step,
        lr,
        loss: stats.loss,
        align: stats.align,
        align_kl: stats.align_kl,
        modes: stats.modes.clone(),
        grad_norms: stats.grad_norms.clone(),
        samples_per_s,
    }
}

/// AdamW over `params`, continuing from a checkpoint's optimizer tensors when given.
pub(crate) fn optimizer(
    params: Vec<(String, candle_core::Var)>,
    lr: f64,
    weight_decay: f64,
    state: Option<HashMap<String, Tensor>>,
) -> Result<AdamW> {
    let mut opt = AdamW::new(
        params,
        AdamWConfig {
            lr,
            weight_decay,
            ..AdamWConfig::default()
        },
    )?;
    if let Some(t) = state {
        restore_optimizer(&mut opt, t)?;
    }
    Ok(opt)
}

/// Loads the moments and step count [`save_checkpoint`] wrote into `opt`.
fn restore_optimizer(opt: &mut AdamW, t: HashMap<String, Tensor>) -> Result<()> {
    let steps = t
        .get("__steps")
        .context("optimizer.safetensors lacks __steps")?
        .to_vec1::<i64>()?
        .first()
        .map_or(0, |&n| n.max(0) as usize);
    let moments: BTreeMap<String, Tensor> = t.into_iter().filter(|(k, _)| k != "__steps").collect();
    opt.load_state(&moments, steps)
}

pub(crate) fn save_checkpoint(
    ckpts: &CheckpointDir,
    nav: &mut NavModel,
    opt: &AdamW,
    state: &RunState,
    keep: usize,
) -> Result<()> {
    let what = format!("refusing to checkpoint step {}", state.step);
    super::guard::ensure_finite_params(&nav.trainable(), &what)?;
    ckpts.save(state.step, keep, |dir| {
        nav.save(&dir.join("model"))?;
        let (moments, steps) = opt.state();
        let mut all: HashMap<String, Tensor> = moments.into_iter().collect();
        all.insert(
            "__steps".into(),
            Tensor::new(&[steps as i64], &Device::Cpu)?,
        );
        candle_core::safetensors::save(&all, dir.join("optimizer.safetensors"))?;
        write_atomic(
            &dir.join("state.json"),
            serde_json::to_string_pretty(state)?.as_bytes(),
        )
    })?;
    Ok(())
}

/// The `step` field of a metrics line (trainer or pretraining).
#[derive(Deserialize)]
struct StepOnly {
    step: usize,
}

/// Drops metric lines of steps after `step` (written after the checkpoint a resume starts from).
pub(crate) fn truncate_metrics(path: &Path, step: usize) -> Result<()> {
    if !path.exists() {
        return Ok(());
    }
    let text = std::fs::read_to_string(path)?;
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<StepOnly>(l)
                .map(|r| r.step <= step)
                .unwrap_or(false)
        })
        .collect();
    let mut out = kept.join("\n");
    if !out.is_empty() {
        out.push('\n');
    }
    write_atomic(path, out.as_bytes())
}

/// What the batches feed the model per frame hash, with the frame's grid: merged embeddings
/// of the frozen tower, or (`pixels`) preprocessed patches for a trainable one.
struct Frames {
    by_hash: HashMap<String, (Tensor, Grid)>,
    pixels: bool,
}

/// Every usable sample's unique frames, deduplicated by hash, in first-use order.
fn unique_frames<'a>(store: &'a SampleStore, usable: &[usize]) -> Vec<&'a crate::store::ImageRef> {
    let mut refs = Vec::new();
    let mut seen = std::collections::HashSet::new();
    for &i in usable {
        for r in store.samples()[i].images() {
            if seen.insert(r.hash.as_str()) {
                refs.push(r);
            }
        }
    }
    refs
}

/// Prepares every frame once: with a frozen tower its merged embeddings, with trainable vision
/// adapters (`lora_vision`) its patches `[n_patches, patch_dim]`, encoded in each step's graph.
fn frame_store(
    nav: &mut NavModel,
    store: &SampleStore,
    usable: &[usize],
    progress: bool,
) -> Result<Frames> {
    let pixels = nav.spec.lora_vision;
    let refs = unique_frames(store, usable);
    let bar = progress_bar(
        progress,
        refs.len(),
        if pixels { "patches" } else { "vision" },
        "{prefix} [{bar:30}] {pos}/{len} frames {per_sec}",
    );
    // Rows per grid cell: one per patch, or one per merged token.
    let per_row = if pixels {
        1
    } else {
        nav.model.config().vision.merge_unit()
    };
    let mut by_hash = HashMap::with_capacity(refs.len());
    for chunk in refs.chunks(64) {
        let imgs: Vec<image::RgbImage> = chunk
            .iter()
            .map(|r| store.load_image(r))
            .collect::<Result<_>>()?;
        let (rows, grids) = if pixels {
            nav.processor.preprocess_batch(&imgs, nav.model.device())?
        } else {
            let views: Vec<&image::RgbImage> = imgs.iter().collect();
            let out = nav.embed_frames(&views)?;
            nav.clear_cache();
            out
        };
        let mut off = 0;
        for (r, g) in chunk.iter().zip(grids) {
            let n = g[0] * g[1] * g[2] / per_row;
            by_hash.insert(r.hash.clone(), (rows.narrow(0, off, n)?, g));
            off += n;
        }
        bar.inc(chunk.len() as u64);
    }
    bar.finish_and_clear();
    Ok(Frames { by_hash, pixels })
}

fn render_all(
    nav: &NavModel,
    store: &SampleStore,
    usable: &[usize],
    modes: &[Mode],
    embeds: &HashMap<String, (Tensor, Grid)>,
) -> Result<Vec<Vec<Rendered>>> {
    let action_set = nav.action_ids();
    let answer_tok = nav.tokens.answer_start;
    usable
        .iter()
        .map(|&i| {
            let sample = &store.samples()[i];
            let images: Vec<String> = sample.images().map(|r| r.hash.clone()).collect();
            let grids: Vec<Grid> = images.iter().map(|h| embeds[h].1).collect();
            modes
                .iter()
                .map(|&mode| {
                    let enc =
                        nav.encode(&sample.prompt(mode), &grids, Some(&sample.answer(mode)?))?;
                    let (mut rows, mut targets, mut reasoning, mut actions) =
                        (vec![], vec![], vec![], vec![]);
                    let mut in_answer = false;
                    for t in 0..enc.input_ids.len().saturating_sub(1) {
                        let next = enc.input_ids[t + 1];
                        if !enc.answer_mask[t + 1] {
                            continue;
                        }
                        let is_action = in_answer && action_set.contains(&next);
                        if next == answer_tok {
                            in_answer = true;
                        }
                        if is_action {
                            actions.push(rows.len());
                        }
                        rows.push(t);
                        targets.push(next);
                        reasoning.push(if is_action { 0.0 } else { 1.0 });
                    }
                    ensure!(
                        actions.len() == sample.actions.len(),
                        "slice {} mode {mode}: {} action tokens in the answer, {} actions",
                        sample.slice_id,
                        actions.len(),
                        sample.actions.len()
                    );
                    Ok(Rendered {
                        ids: enc.input_ids,
                        images: images.clone(),
                        rows,
                        targets,
                        reasoning,
                        actions,
                    })
                })
                .collect::<Result<Vec<_>>>()
                .with_context(|| format!("slice {}", sample.slice_id))
        })
        .collect()
}

fn mode_batch(
    nav: &NavModel,
    mode: Mode,
    seqs: &[&Rendered],
    frames: &Frames,
    device: &Device,
) -> Result<ModeBatch<SeqBatch>> {
    let embeds = &frames.by_hash;
    let mut grids: Vec<Vec<Grid>> = Vec::with_capacity(seqs.len());
    let mut img: Vec<Option<Tensor>> = Vec::with_capacity(seqs.len());
    for r in seqs {
        grids.push(r.images.iter().map(|h| embeds[h].1).collect());
        let parts: Vec<Tensor> = r.images.iter().map(|h| embeds[h].0.clone()).collect();
        img.push(if parts.is_empty() {
            None
        } else {
            Some(Tensor::cat(&parts, 0)?)
        });
    }
    let inputs: Vec<SeqInput> = seqs
        .iter()
        .zip(&grids)
        .zip(&img)
        .map(|((r, g), e)| SeqInput {
            ids: &r.ids,
            grids: g,
            image_embeds: e.as_ref().filter(|_| !frames.pixels),
            pixels: e.as_ref().filter(|_| frames.pixels),
            rows: &r.rows,
        })
        .collect();
    let input = build_batch(nav, &inputs)?;
    let (mut targets, mut reasoning, mut positions) = (vec![], vec![], vec![]);
    for r in seqs {
        let base = targets.len();
        targets.extend_from_slice(&r.targets);
        reasoning.extend_from_slice(&r.reasoning);
        positions.extend(r.actions.iter().map(|&k| (0usize, base + k)));
    }
    let n = targets.len();
    Ok(ModeBatch {
        mode,
        input,
        targets: BranchTargets {
            targets: Tensor::from_vec(targets, (1, n), device)?,
            answer_mask: Tensor::ones((1, n), candle_core::DType::F32, device)?,
            reasoning_mask: Tensor::from_vec(reasoning, (1, n), device)?,
            action_positions: positions,
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<TrainConfig> {
        let cfg: TrainConfig = toml::from_str(text)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// A `[model]` table may name only the preset and what differs; the rest is the preset's.
    #[test]
    fn model_keys_default_per_preset() -> Result<()> {
        let c = parse("[model]\npreset = \"tiny\"\nimage_side = 56\n[data]\nsamples = \"s\"\n")?;
        assert_eq!(
            c.model,
            ModelSpec {
                image_side: 56,
                ..ModelSpec::tiny(0)
            }
        );
        let c = parse("[model]\npreset = \"dir\"\nmodel_dir = \"m\"\n[data]\nsamples = \"s\"\n")?;
        assert_eq!(c.model, ModelSpec::dir("m".into(), 0));
        let e = parse("[model]\npreset = \"tiny\"\nlora_rank = 8\n[data]\nsamples = \"s\"\n")
            .unwrap_err();
        assert!(format!("{e:#}").contains("lora_rank"), "{e:#}");
        let e = parse("[model]\npreset = \"huge\"\n[data]\nsamples = \"s\"\n").unwrap_err();
        assert!(format!("{e:#}").contains("huge"), "{e:#}");
        Ok(())
    }

    /// `cot_every` defaults to the paper's 1, must be positive and needs the non-CoT branch.
    #[test]
    fn cot_every_is_validated() -> Result<()> {
        let c = parse("[data]\nsamples = \"s\"\n")?;
        assert_eq!(c.train.cot_every, 1);
        let e = parse("[data]\nsamples = \"s\"\n[train]\ncot_every = 0\n").unwrap_err();
        assert!(format!("{e:#}").contains("cot_every"), "{e:#}");
        let e = parse(
            "[data]\nsamples = \"s\"\nmodes = [\"t_cot\"]\n[train]\nalignment = \"mean\"\ncot_every = 2\n",
        )
        .unwrap_err();
        assert!(format!("{e:#}").contains("non_cot"), "{e:#}");
        Ok(())
    }
}
