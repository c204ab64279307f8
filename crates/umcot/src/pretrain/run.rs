//! The resumable pretraining run: the checkpointed loop over batches of questions, the base
//! adapter it saves and its held-out scores at the end.

use std::path::{Path, PathBuf};

use anyhow::{ensure, Context, Result};
use qwen25vl::vocab::TokenRows;
use serde::{Deserialize, Serialize};

use super::heldout::{score_heldout, HeldoutScore};
use super::qa::{qa_set, score_batch};
use super::{run_record, PerceptionSource, PretrainConfig};
use crate::navmodel::NavModel;
use crate::train::checkpoint::optimizer;
use crate::train::checkpoint::{write_atomic, CheckpointDir};
use crate::train::config::device;
use crate::train::optim::AdamW;
use crate::train::optim::{CosineSchedule, Grads};
use crate::train::runloop::{
    run_loop, truncate_metrics, Iteration, LoopPlan, MetricsLine, RunOptions, RunState,
};

/// One line of the pretraining `metrics.jsonl`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PretrainRecord {
    /// Iteration (1-based).
    pub step: usize,
    /// Learning rate.
    pub lr: f64,
    /// Mean answer-token cross-entropy.
    pub loss: f64,
    /// Answer-token accuracy (teacher forced).
    pub token_acc: f64,
    /// Pre-clip gradient norm.
    pub grad_norm: f64,
    /// Questions per second.
    pub samples_per_s: f64,
}

impl MetricsLine for PretrainRecord {
    fn set_samples_per_s(&mut self, samples_per_s: f64) {
        self.samples_per_s = samples_per_s;
    }
}

/// What a finished run reports.
#[derive(Debug, Clone, Serialize)]
pub struct PretrainReport {
    /// Iterations done.
    pub steps: usize,
    /// Loss of the first iteration.
    pub initial_loss: f64,
    /// Loss of the last iteration.
    pub final_loss: f64,
    /// The base directory (`OUT/base`) to name in `model.base_adapter`.
    pub base_dir: PathBuf,
    /// Held-out scores (when the source has held-out samples).
    pub heldout: Option<HeldoutScore>,
}

/// The config file of a run directory.
const CONFIG_FILE: &str = "pretrain.json";

/// Runs (or, with `run.resume`, continues) a pretraining run under `out` on the views of
/// `source`.
pub fn pretrain(
    cfg: &PretrainConfig,
    source: &dyn PerceptionSource,
    out: &Path,
    run: RunOptions,
) -> Result<PretrainReport> {
    cfg.validate()?;
    let record = run_record(cfg, source)?;
    let device = device(&cfg.device)?;
    let _lock = crate::train::rundir::lock(out, "pretrain")?;
    let cfg_path = out.join(CONFIG_FILE);
    let ckpts = CheckpointDir::new(out.join("checkpoints"));
    let latest = if run.resume {
        crate::train::rundir::newest_intact(&ckpts, &device)?
    } else {
        None
    };
    if latest.is_some() {
        let text = std::fs::read_to_string(&cfg_path)
            .with_context(|| format!("reading {}", cfg_path.display()))?;
        let before: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("parsing {}", cfg_path.display()))?;
        ensure!(
            before == record,
            "{} holds a run with other settings than these: choose another --out",
            out.display()
        );
    } else if ckpts.latest()?.is_some() {
        anyhow::bail!(
            "{} already holds checkpoints: pass --resume to continue, or choose another --out",
            out.display()
        );
    }
    write_atomic(&cfg_path, serde_json::to_string_pretty(&record)?.as_bytes())?;

    let resumed = latest.is_some();
    let (mut nav, mut state, opt_state) = match latest {
        Some(c) => (c.nav, c.state, Some(c.optimizer)),
        None => (
            NavModel::new(&cfg.model, &device)?,
            RunState::default(),
            None,
        ),
    };
    // A random-init `lm_head` bounds the logits (rows of norm ~0.16 against a normed hidden
    // state: |logit| < 1.3), so the answer words could never become likely: all its rows but the
    // first are trained, saved as PEFT trainable tokens. The new FantasyVLN input rows stay
    // frozen at their init; they are saved too, and a policy built on the base reads them as
    // the base did (`navmodel::base::base_token_rows`).
    ensure!(
        state.step <= cfg.steps,
        "{}: the newest checkpoint is at step {}, beyond steps = {}: nothing left to train",
        out.display(),
        state.step,
        cfg.steps
    );
    if !resumed {
        if let Some(head) = nav.vocab.lm_head.as_mut() {
            *head = TokenRows::split(&head.weight()?, 1)?;
        }
    }
    let params: Vec<_> = nav
        .trainable()
        .into_iter()
        .filter(|(name, _)| name != "model.embed_tokens.new_rows")
        .collect();
    let mut opt = optimizer(params, cfg.lr, cfg.weight_decay, opt_state)?;
    let metrics_path = out.join("metrics.jsonl");
    truncate_metrics(&metrics_path, state.step)?;

    let set = qa_set(&nav, source.samples(false)?, cfg.seed, cfg.locate_form)?;
    let sched = CosineSchedule::with_ratio(cfg.steps, cfg.warmup_ratio);
    let plan = LoopPlan {
        label: "pretrain",
        steps: cfg.steps,
        samples: set.items.len(),
        per_iter: cfg.batch_size,
        // One process: pretraining is not data-parallel (the CLI refuses WORLD_SIZE > 1).
        rank: 0,
        world_size: 1,
        seed: cfg.seed,
        checkpoint_every: cfg.checkpoint_every,
        keep_checkpoints: 2,
        max_nonfinite_steps: 0,
        ckpts: &ckpts,
        metrics: &metrics_path,
        run,
    };
    let iterate = |nav: &mut NavModel,
                   opt: &mut AdamW,
                   picks: &[usize],
                   done: usize|
     -> Result<Iteration<PretrainRecord>> {
        let score = score_batch(nav, &set, picks, true, &device)?;
        let loss = score.loss.to_scalar::<f32>()? as f64;
        let mut grads = Grads::new();
        opt.accumulate(&mut grads, &score.loss.backward()?)?;
        let lr = cfg.lr * sched.factor(done);
        let grad_norm = opt.clipped_step(&grads, lr, cfg.max_grad_norm, 1)?;
        let token_acc = score.correct_tokens as f64 / score.tokens.max(1) as f64;
        Ok(Iteration {
            loss,
            grad_norms: vec![grad_norm],
            message: format!("loss {loss:.3} acc {token_acc:.2}"),
            record: PretrainRecord {
                step: done + 1,
                lr,
                loss,
                token_acc,
                grad_norm,
                samples_per_s: 0.0,
            },
        })
    };
    run_loop(&plan, &mut nav, &mut opt, &mut state, iterate, || {})?;
    let base_dir = out.join("base");
    let mut heldout = None;
    if state.step == cfg.steps {
        nav.save(&base_dir)?;
        if source.has_heldout() {
            let score = score_heldout(&mut nav, cfg, source, &device)?;
            write_atomic(
                &out.join("heldout.json"),
                serde_json::to_string_pretty(&score)?.as_bytes(),
            )?;
            heldout = Some(score);
        }
    }
    Ok(PretrainReport {
        steps: state.step,
        initial_loss: state.initial_loss.unwrap_or(f64::NAN),
        final_loss: state.last_loss.unwrap_or(f64::NAN),
        base_dir,
        heldout,
    })
}
