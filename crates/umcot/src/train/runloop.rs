//! The one run loop of training and perception pretraining ([`run_loop`]) and what it stands
//! on: the state that makes a run resumable, how a run is driven, the seeded order of samples,
//! the progress bar and the metrics file cut back to a checkpoint.

use std::io::Write;
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use super::checkpoint::{save_checkpoint, write_atomic, CheckpointDir};
use super::guard::NonFiniteGuard;
use super::optim::AdamW;
use crate::navmodel::NavModel;

/// The state that makes a run resumable (`state.json` of a checkpoint); the default is a run
/// that has not begun (step 0, nothing consumed, no loss yet).
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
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

/// What one iteration of a run loop reports back to [`run_loop`].
pub(crate) struct Iteration<R> {
    /// The iteration's objective.
    pub(crate) loss: f64,
    /// Pre-clip gradient norms of its optimizer steps.
    pub(crate) grad_norms: Vec<f64>,
    /// Its line of `metrics.jsonl` (the loop fills in the throughput).
    pub(crate) record: R,
    /// The progress bar's message after it.
    pub(crate) message: String,
}

/// A line of `metrics.jsonl` whose throughput the loop measures.
pub(crate) trait MetricsLine: Serialize {
    /// Sets the iteration's samples per second.
    fn set_samples_per_s(&mut self, samples_per_s: f64);
}

/// How [`run_loop`] runs: the schedule, the data order, checkpoints and progress.
pub(crate) struct LoopPlan<'a> {
    /// The progress bar's prefix (`train`, `pretrain`).
    pub(crate) label: &'static str,
    /// Iterations of the whole schedule.
    pub(crate) steps: usize,
    /// Samples the seeded order draws from.
    pub(crate) samples: usize,
    /// Samples per iteration of this rank (the iteration takes `world_size` times as many).
    pub(crate) per_iter: usize,
    /// This process's rank in a data-parallel job (0 alone): it takes the `rank`-th block of
    /// `per_iter` samples of each iteration, and only rank 0 writes metrics and checkpoints.
    pub(crate) rank: usize,
    /// Processes in the job (1 alone); the data cursor advances by `world_size * per_iter`, so
    /// it counts the job's samples and a run resumes at any world size.
    pub(crate) world_size: usize,
    /// Seed of the order.
    pub(crate) seed: u64,
    /// Iterations between checkpoints (0: only at the end of the schedule).
    pub(crate) checkpoint_every: usize,
    /// Checkpoints kept (0 keeps all).
    pub(crate) keep_checkpoints: usize,
    /// Consecutive non-finite iterations tolerated (see [`NonFiniteGuard`]).
    pub(crate) max_nonfinite_steps: usize,
    /// Where checkpoints go.
    pub(crate) ckpts: &'a CheckpointDir,
    /// The metrics file (appended to by rank 0).
    pub(crate) metrics: &'a Path,
    /// Progress (shown by rank 0 only) and `stop_after`.
    pub(crate) run: RunOptions,
}

/// The one run loop of training and pretraining: from `state` up to the schedule's end (or
/// `stop_after` iterations of this process), each iteration takes this rank's block of the next
/// `world_size * per_iter` samples of the seeded order and calls `iterate(nav, opt, picks,
/// done)` (`done`: iterations before it); the loop stops at a non-finite iteration past the
/// allowance (before anything of it is written), appends the iteration's metrics line, advances
/// the state, and writes a checkpoint every `checkpoint_every` iterations and at the end of the
/// schedule, calling `after_checkpoint` after each.
///
/// In a data-parallel job (`world_size > 1`) every rank runs this loop in step: `iterate`
/// averages the gradients (the optimizer's collective) and must return the job's loss and
/// figures, the same on every rank, so the non-finite guard stops all ranks at the same
/// iteration; rank 0 alone appends metrics, writes checkpoints and calls `after_checkpoint`.
/// At world size 1 this is the single-process loop exactly.
pub(crate) fn run_loop<R: MetricsLine>(
    plan: &LoopPlan<'_>,
    nav: &mut NavModel,
    opt: &mut AdamW,
    state: &mut RunState,
    mut iterate: impl FnMut(&mut NavModel, &mut AdamW, &[usize], usize) -> Result<Iteration<R>>,
    mut after_checkpoint: impl FnMut(),
) -> Result<()> {
    anyhow::ensure!(
        plan.world_size >= 1 && plan.rank < plan.world_size,
        "rank {} of a job of {} processes",
        plan.rank,
        plan.world_size
    );
    let main = plan.rank == 0;
    let bar = progress_bar(
        plan.run.progress && main,
        plan.steps,
        plan.label,
        "{prefix} [{bar:30}] {pos}/{len} {msg} ETA {eta}",
    );
    bar.set_position(state.step as u64);
    let mut metrics = main
        .then(|| {
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(plan.metrics)
                .with_context(|| format!("opening {}", plan.metrics.display()))
        })
        .transpose()?;
    let (rank_offset, global_per_iter) =
        (plan.rank * plan.per_iter, plan.world_size * plan.per_iter);
    let order = EpochOrder {
        n: plan.samples,
        seed: plan.seed,
    };
    let stop_at = plan
        .run
        .stop_after
        .map(|n| (state.step + n).min(plan.steps))
        .unwrap_or(plan.steps);
    let mut guard = NonFiniteGuard::new(plan.max_nonfinite_steps);
    while state.step < stop_at {
        let t0 = Instant::now();
        let picks: Vec<usize> = (0..plan.per_iter)
            .map(|k| order.at(state.cursor + rank_offset + k))
            .collect();
        let mut it = iterate(nav, opt, &picks, state.step)?;
        guard.check(state.step + 1, it.loss, &it.grad_norms)?;
        state.step += 1;
        state.cursor += global_per_iter;
        state.initial_loss.get_or_insert(it.loss);
        state.last_loss = Some(it.loss);
        it.record
            .set_samples_per_s(global_per_iter as f64 / t0.elapsed().as_secs_f64());
        let Some(metrics) = metrics.as_mut() else {
            // Another rank than 0: nothing to write.
            continue;
        };
        writeln!(metrics, "{}", serde_json::to_string(&it.record)?)?;
        bar.set_message(it.message);
        bar.inc(1);
        if (plan.checkpoint_every > 0 && state.step.is_multiple_of(plan.checkpoint_every))
            || state.step == plan.steps
        {
            metrics.sync_all()?;
            save_checkpoint(plan.ckpts, nav, opt, state, plan.keep_checkpoints)?;
            after_checkpoint();
        }
    }
    bar.finish_and_clear();
    Ok(())
}
