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

/// The policy's decoding settings from `--temperature` (checked: finite, >= 0), `--stop-bias`
/// (finite) and the seed.
pub fn policy_options(
    temperature: f64,
    stop_bias: f32,
    seed: u64,
) -> anyhow::Result<PolicyOptions> {
    let opts = PolicyOptions {
        temperature,
        stop_bias,
        seed,
        ..PolicyOptions::default()
    };
    opts.validate().context("--temperature / --stop-bias")?;
    Ok(opts)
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
