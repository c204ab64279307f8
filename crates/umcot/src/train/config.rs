//! The training configuration (`train.toml`): the `[model]`, `[data]` and `[train]` tables,
//! their defaults and their validation, and the device a config names.

use std::path::{Path, PathBuf};

use anyhow::{ensure, Context, Result};
use candle_core::Device;
use serde::{Deserialize, Serialize};

use super::algorithm::Alignment;
use crate::navmodel::ModelSpec;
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
    /// Weight of a `stop` action target in the answer loss, relative to every other answer
    /// token (1: the paper's plain mean). `stop` is about one action in twenty, and a policy
    /// that never learns it cannot finish a subtask.
    pub stop_weight: f64,
    /// Probability that a sample of an iteration without the CoT branches is seen in the
    /// mirror image of its house ([`crate::mirror`]: views flipped, left and right swapped,
    /// turns swapped); 0 (the paper) never. The CoT iterations keep every sample as stored,
    /// since their reasoning describes the unmirrored house.
    pub mirror: f64,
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
            stop_weight: 1.0,
            mirror: 0.0,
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
            self.train.stop_weight.is_finite() && self.train.stop_weight > 0.0,
            "train.stop_weight = {} must be a finite number > 0 (1: the plain mean)",
            self.train.stop_weight
        );
        ensure!(
            (0.0..=1.0).contains(&self.train.mirror),
            "train.mirror = {} must be a probability in [0, 1]",
            self.train.mirror
        );
        ensure!(
            self.train.mirror == 0.0 || modes.contains(&Mode::NonCot),
            "train.mirror = {} needs non_cot in data.modes (mirrored samples train it alone)",
            self.train.mirror
        );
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
