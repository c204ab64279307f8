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
//!
//! [`train_with`] runs one rank of a data-parallel job ([`super::dist`]) through the same loop:
//! each rank its own block of every iteration's samples, gradients averaged over the ranks,
//! the job's figures averaged for the metrics line, rank 0 alone writing.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{bail, ensure, Result};
use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use super::algorithm::{train_iteration, BranchModel, IterationStats, StepSettings};
use super::batching::{mode_batch, render_all, render_sample, Rendered};
use super::checkpoint::{optimizer, CheckpointDir};
use super::config::TrainConfig;
use super::dist::DistEnv;
use super::frames::frame_store;
use super::loss::Logits;
use super::optim::AdamW;
use super::optim::CosineSchedule;
use super::runloop::{
    run_loop, truncate_metrics, Iteration, LoopPlan, MetricsLine, RunOptions, RunState,
};
use crate::navmodel::{NavModel, SeqBatch};
use crate::store::SampleStore;
use crate::Mode;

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

impl MetricsLine for StepRecord {
    fn set_samples_per_s(&mut self, samples_per_s: f64) {
        self.samples_per_s = samples_per_s;
    }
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

/// The model adapter of [`train_iteration`].
struct Branches<'a> {
    nav: &'a mut NavModel,
}

impl BranchModel for Branches<'_> {
    type Input = SeqBatch;
    fn logits(&mut self, _mode: Mode, input: &SeqBatch, grad: bool) -> Result<Logits> {
        self.nav.gathered_head(input, grad)
    }
}

/// Runs (or resumes) a training run in this process alone.
pub fn train(cfg: &TrainConfig, run: RunOptions) -> Result<TrainReport> {
    train_with(cfg, run, &DistEnv::single())
}

/// Runs (or resumes) one rank of a data-parallel run ([`super::dist`]): this rank's block of
/// each iteration's samples, gradients averaged over the ranks before every step, parameters
/// broadcast from rank 0 at the start; rank 0 alone locks the run directory, admits the run
/// (`run.json`) and writes checkpoints, metrics and plots. Every rank must see rank 0's
/// checkpoints to resume (a shared `train.out`); a rank that starts from another step or
/// cursor than rank 0 is an error. At world size 1 this is [`train`].
pub fn train_with(cfg: &TrainConfig, run: RunOptions, dist: &DistEnv) -> Result<TrainReport> {
    let main = dist.is_main();
    let (resume, progress) = (run.resume, run.progress && main);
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
                RunState::default(),
                None,
            )
        }
    };
    if opt_state.is_some() {
        ensure!(
            nav.spec.same_model(&cfg.model),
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
    let mirror = s.mirror > 0.0;
    let frames = frame_store(&mut nav, &store, &usable, mirror, progress)?;
    let rendered = render_all(&nav, &store, &usable, &modes, &frames.by_hash)?;
    // The non-CoT rendering of every sample's mirror image (train.mirror).
    let mirrored: Vec<Rendered> = if mirror {
        usable
            .iter()
            .map(|&i| {
                let m = crate::mirror::mirrored(&store.samples()[i]);
                let mut r = render_sample(&nav, &m, &[Mode::NonCot], &frames.by_hash)?;
                Ok(r.remove(0))
            })
            .collect::<Result<_>>()?
    } else {
        Vec::new()
    };

    let action_ids = Tensor::new(&nav.action_ids(), &device)?;
    let sched = CosineSchedule::with_ratio(s.steps, s.warmup_ratio);
    let plan = LoopPlan {
        label: "train",
        steps: s.steps,
        samples: usable.len(),
        per_iter: s.batch_size * s.grad_accum,
        rank: dist.rank,
        world_size: dist.world_size,
        seed: s.seed,
        checkpoint_every: s.checkpoint_every,
        keep_checkpoints: s.keep_checkpoints,
        max_nonfinite_steps: s.max_nonfinite_steps,
        ckpts: &ckpts,
        metrics: &metrics_path,
        run: RunOptions { progress, ..run },
    };
    let iterate = |nav: &mut NavModel,
                   opt: &mut AdamW,
                   picks: &[usize],
                   done: usize|
     -> Result<Iteration<StepRecord>> {
        // Iterations 1, 1 + k, 1 + 2k, ... carry the CoT branches (all of them with k = 1).
        let with_cot = done.is_multiple_of(s.cot_every);
        // Mirrored samples only where no CoT branch runs beside the non-CoT one.
        let may_mirror = mirror && !(with_cot && modes.iter().any(|&m| m != Mode::NonCot));
        let mut micro = Vec::with_capacity(s.grad_accum);
        for chunk in picks.chunks(s.batch_size) {
            let mut batches = Vec::with_capacity(modes.len());
            for (mi, &mode) in modes.iter().enumerate() {
                if !with_cot && mode != Mode::NonCot {
                    continue;
                }
                let seqs: Vec<&Rendered> = chunk
                    .iter()
                    .map(|&k| {
                        if may_mirror
                            && mode == Mode::NonCot
                            && mirror_pick(s.seed, done, k, s.mirror)
                        {
                            &mirrored[k]
                        } else {
                            &rendered[k][mi]
                        }
                    })
                    .collect();
                batches.push(mode_batch(
                    nav,
                    mode,
                    &seqs,
                    &frames,
                    s.stop_weight as f32,
                    &device,
                )?);
            }
            micro.push(batches);
        }
        let lr = s.lr * sched.factor(done);
        let settings = StepSettings {
            alignment: s.alignment,
            lr,
            max_grad_norm: s.max_grad_norm,
        };
        let mut stats = train_iteration(&mut Branches { nav }, opt, &micro, &action_ids, settings)?;
        // The job's figures (every rank the same), so the guard stops all ranks together.
        if let Some(c) = opt.collective_mut() {
            super::dist::mean_stats(c, &mut stats, &device)?;
        }
        Ok(Iteration {
            loss: stats.loss,
            grad_norms: stats.grad_norms.clone(),
            message: format!("loss {:.3}", stats.loss),
            record: record(&stats, done + 1, lr, 0.0),
        })
    };
    // A chart that fails to draw must not stop a run: say so and go on.
    let plots = || {
        if let Err(e) = super::plots::write_plots(&metrics_path, &s.out.join("plots")) {
            tracing::warn!("plotting {}: {e:#}", metrics_path.display());
        }
    };
    run_loop(&plan, &mut nav, &mut opt, &mut state, iterate, plots)?;
    // The other ranks wait for rank 0's last checkpoint before reporting it.
    if let Some(c) = opt.collective_mut() {
        super::dist::barrier(c, &device)?;
    }
    let last = ckpts.latest()?;
    Ok(TrainReport {
        steps: state.step,
        initial_loss: state.initial_loss.unwrap_or(f64::NAN),
        final_loss: state.last_loss.unwrap_or(f64::NAN),
        model_dir: last.map(|d| d.join("model")),
        metrics: metrics_path,
    })
}

/// Whether iteration `done` sees sample `k` mirrored: a draw with probability `p` that depends
/// only on the seed, the iteration and the sample, so a resumed run and every rank of a
/// data-parallel one draw alike.
fn mirror_pick(seed: u64, done: usize, k: usize, p: f64) -> bool {
    // splitmix64 over the three numbers.
    let mut z = seed
        .wrapping_add((done as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15))
        .wrapping_add((k as u64).wrapping_mul(0xBF58_476D_1CE4_E5B9));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    ((z >> 11) as f64 / (1u64 << 53) as f64) < p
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

#[cfg(test)]
mod tests {
    use super::mirror_pick;

    /// The draw is deterministic, takes about the asked share, and 0 and 1 mean never and always.
    #[test]
    fn mirror_pick_draws_its_probability() {
        let draws = |p: f64| {
            (0..200)
                .flat_map(|done| (0..50).map(move |k| (done, k)))
                .filter(|&(done, k)| mirror_pick(7, done, k, p))
                .count()
        };
        assert_eq!(draws(0.0), 0);
        assert_eq!(draws(1.0), 10_000);
        let half = draws(0.5);
        assert!((4_800..=5_200).contains(&half), "{half} of 10000");
        assert_eq!(half, draws(0.5));
        assert_ne!(
            (0..64)
                .map(|k| mirror_pick(7, 3, k, 0.5))
                .collect::<Vec<_>>(),
            (0..64)
                .map(|k| mirror_pick(8, 3, k, 0.5))
                .collect::<Vec<_>>(),
            "the seed changes the draws"
        );
    }
}
