//! What the quickstart's flags give the training and the policy: the alignment, the decoding
//! settings and the training config of the `tiny` preset.

use std::path::{Path, PathBuf};

use anyhow::Context;
use umcot::navmodel::ModelSpec;
use umcot::policy::PolicyOptions;
use umcot::train::{Alignment, DataConfig, TrainConfig, TrainSettings};

/// Parses an alignment name (`paper`, `mean`, `none`).
pub fn alignment(name: &str) -> anyhow::Result<Alignment> {
    Ok(match name {
        "paper" => Alignment::Paper,
        "mean" => Alignment::Mean,
        "none" => Alignment::None,
        other => anyhow::bail!("--alignment {other:?} is not one of paper, mean, none"),
    })
}

/// The quickstart's and the ablation's `--stop-bias` default.
pub const STOP_BIAS: f32 = 0.0;

/// The quickstart's and the ablation's `--actions-per-call` default: actions of each decided
/// chunk executed before the policy is called again (5, the paper: the whole chunk open loop).
pub const ACTIONS_PER_CALL: usize = 5;

/// The quickstart's and the ablation's `--wise` default: the evaluated policy is the trained
/// one moved halfway back to its start (WiSE-FT), chosen on three validation datasets over
/// three training runs (docs/EXPERIMENTS.md, thirteenth session).
pub const WISE: f64 = 0.5;

/// The trained policy's flags of the quickstart and the ablation: which weights are evaluated
/// and how they decode.
#[derive(clap::Args, Clone, Copy)]
pub struct DecodingArgs {
    /// WiSE-FT (Wortsman et al., 2022): the evaluated policy is the trained one moved back
    /// towards the policy it started from, `start + WISE * (trained - start)` on the LoRA B
    /// factors and the new token rows, written to `RUN/wise-WISE` (1: the policy as trained,
    /// the paper; 0.5, the default, was chosen on validation: fine-tuning on one dataset's
    /// houses overwrites part of what the base learnt in many)
    #[arg(long, default_value_t = WISE)]
    pub wise: f64,
    /// Decoding temperature of the trained policy (0: arg-max).
    #[arg(long, default_value_t = 0.0, value_parser = crate::cmd::flags::non_negative)]
    pub temperature: f64,
    /// Added to the trained policy's `stop` logit when it decodes (0: plain arg-max, the
    /// paper's decoding).
    #[arg(long, default_value_t = STOP_BIAS, allow_hyphen_values = true)]
    pub stop_bias: f32,
    /// Actions of each decided chunk the policy executes before it is called again, 1 to 5
    /// (5: the paper, the whole chunk open loop; 1 re-plans from fresh views after every
    /// action, at up to five times the calls).
    #[arg(long, default_value_t = ACTIONS_PER_CALL)]
    pub actions_per_call: usize,
}

impl DecodingArgs {
    /// The policy's decoding settings (checked: a finite temperature >= 0, a finite stop bias,
    /// 1 to 5 actions per call), sampling seeded by `seed`.
    pub fn options(&self, seed: u64) -> anyhow::Result<PolicyOptions> {
        let opts = PolicyOptions {
            temperature: self.temperature,
            stop_bias: self.stop_bias,
            actions_per_call: self.actions_per_call,
            seed,
            ..PolicyOptions::default()
        };
        opts.validate()
            .context("--temperature / --stop-bias / --actions-per-call")?;
        anyhow::ensure!(
            (0.0..=1.0).contains(&self.wise),
            "--wise {} must lie in [0, 1] (1: the policy as trained)",
            self.wise
        );
        Ok(opts)
    }

    /// The checkpoint to evaluate: `model_dir` itself at `--wise 1`, else its WiSE-FT policy,
    /// written to `dir` (atomically; rewritten each time, it costs a model build).
    pub fn policy_dir(&self, model_dir: &Path, dir: &Path) -> anyhow::Result<PathBuf> {
        if self.wise >= 1.0 {
            return Ok(model_dir.to_path_buf());
        }
        umcot::navmodel::write_wise_checkpoint(model_dir, self.wise, dir)
            .with_context(|| format!("--wise {} of {}", self.wise, model_dir.display()))?;
        Ok(dir.to_path_buf())
    }

    /// Where the WiSE-FT policy of a run in `run_dir` goes.
    pub fn wise_dir(&self, run_dir: &Path) -> PathBuf {
        run_dir.join(format!("wise-{}", self.wise))
    }
}

/// The quickstart's and the ablation's `--ranks` default.
pub const RANKS: usize = 2;

/// How the quickstart's and the ablation's training uses the machine's cores.
#[derive(clap::Args, Clone, Copy)]
pub struct RanksArgs {
    /// Data-parallel ranks each training runs as: threads of this process, each on its own
    /// share of the cores, gradients summed over loopback TCP before every step. Each takes
    /// its share of the iteration's 8 samples (1, 2, 4 or 8 ranks), so the steps are those of
    /// 8 samples in `ranks` micro-batches whatever the machine. 2 by default: the tiny
    /// model's products are too small to share between cores, and two ranks of one thread
    /// train about twice as fast on 2 cores as one process on both
    #[arg(long, default_value_t = RANKS)]
    pub ranks: usize,
}

impl RanksArgs {
    /// Splits `cfg`'s batch between the ranks (checked: they divide it).
    pub fn apply(&self, cfg: &mut TrainConfig) -> anyhow::Result<()> {
        let b = cfg.train.batch_size;
        anyhow::ensure!(
            self.ranks >= 1 && b.is_multiple_of(self.ranks),
            "--ranks {} must divide the iteration's {b} samples (1, 2, 4 or 8)",
            self.ranks
        );
        cfg.train.batch_size = b / self.ranks;
        Ok(())
    }

    /// Trains `cfg` (already [`apply`](Self::apply)'d) on the ranks.
    pub fn train(
        &self,
        cfg: &TrainConfig,
        run: umcot::train::RunOptions,
    ) -> anyhow::Result<umcot::train::TrainReport> {
        umcot::train::dist::train_local(cfg, self.ranks, run)
    }
}

/// The quickstart's training config: the `tiny` preset on 56-pixel views (from the domain base
/// `base`, or random init), all four modes.
pub fn quickstart_config(
    samples: &Path,
    out: &Path,
    steps: usize,
    alignment: Alignment,
    base: Option<PathBuf>,
) -> TrainConfig {
    TrainConfig {
        model: ModelSpec {
            image_side: 56,
            base_adapter: base,
            ..ModelSpec::tiny(0)
        },
        data: DataConfig {
            samples: samples.to_path_buf(),
            modes: umcot::Mode::ALL
                .iter()
                .map(|m| m.name().to_string())
                .collect(),
        },
        train: TrainSettings {
            out: out.to_path_buf(),
            steps,
            batch_size: 8,
            grad_accum: 1,
            lr: 2e-3,
            weight_decay: 0.1,
            warmup_ratio: 0.05,
            max_grad_norm: 1.0,
            alignment,
            cot_every: 1,
            seed: 0,
            checkpoint_every: 100,
            keep_checkpoints: 2,
            device: "cpu".into(),
            ..TrainSettings::default()
        },
    }
}
