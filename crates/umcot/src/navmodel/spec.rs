//! What a policy network is built from: the [`ModelSpec`] (`nav_model.json` of a checkpoint) and
//! its typed fields (preset, dtype, init), with their ranges.

use std::path::PathBuf;

use anyhow::Result;
use candle_core::DType;
use qwen25vl::lora::LoraConfig;
use qwen25vl::weights::RandomInit;
use serde::{Deserialize, Serialize};

/// Which base a [`ModelSpec`] builds on (`tiny` / `dir` on disk).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// The built-in random-init architecture with the small BPE tokenizer.
    Tiny,
    /// A hub checkpoint directory (`model_dir`), e.g. Qwen2.5-VL-3B/7B-Instruct.
    Dir,
}

/// The computation dtype of a [`ModelSpec`] (`f32` / `bf16` / `f16` on disk).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelDtype {
    /// 32-bit float.
    F32,
    /// bfloat16.
    Bf16,
    /// IEEE half.
    F16,
}

impl ModelDtype {
    /// The candle dtype.
    pub fn candle(self) -> DType {
        match self {
            ModelDtype::F32 => DType::F32,
            ModelDtype::Bf16 => DType::BF16,
            ModelDtype::F16 => DType::F16,
        }
    }
}

/// The spread of the `tiny` preset's random weights (`fan_in` / `hf` on disk).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Init {
    /// Std `1/sqrt(fan_in)` per matrix.
    FanIn,
    /// Std 0.02 (transformers' `initializer_range`).
    Hf,
}

impl Init {
    /// The random-init rule of the weights.
    pub fn random_init(self) -> RandomInit {
        match self {
            Init::FanIn => RandomInit::FanIn,
            Init::Hf => RandomInit::Std(0.02),
        }
    }
}

macro_rules! on_disk_name {
    ($($t:ty),*) => {$(
        impl std::fmt::Display for $t {
            /// The name as written in config and spec files.
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                let v = serde_json::to_value(self).map_err(|_| std::fmt::Error)?;
                f.write_str(v.as_str().unwrap_or_default())
            }
        }
    )*};
}
on_disk_name!(Preset, ModelDtype, Init);

/// Which base model, how images are sized, and the LoRA settings.
///
/// In TOML every key but `preset` may be left out; a missing key takes the preset's default
/// ([`ModelSpec::tiny`] or [`ModelSpec::dir`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "PartialModelSpec")]
pub struct ModelSpec {
    /// `tiny` (the built-in random-init architecture with the small BPE tokenizer) or `dir`
    /// (a hub checkpoint directory, e.g. Qwen2.5-VL-3B/7B-Instruct).
    pub preset: Preset,
    /// The checkpoint directory of the `dir` preset.
    pub model_dir: Option<PathBuf>,
    /// Seed of the random base weights (`tiny`) and of the LoRA init.
    pub seed: u64,
    /// Images are resized to at most `image_side²` pixels (multiples of 28) before the vision
    /// tower: 112 gives 16 merged tokens per view.
    pub image_side: usize,
    /// LoRA rank.
    pub lora_r: usize,
    /// LoRA alpha.
    pub lora_alpha: f64,
    /// LoRA dropout (candle's dropout is not seeded: keep 0 for bit-exact resume).
    pub lora_dropout: f64,
    /// Computation dtype: `f32`, `bf16` or `f16`.
    pub dtype: ModelDtype,
    /// Std of seeded Gaussian noise added to the new token rows after their mean init. A
    /// random-init base (`tiny`) needs it: with identical rows the four gating pairs are
    /// indistinguishable until training separates them. 0 keeps the plain mean init.
    pub new_rows_noise: f64,
    /// LoRA on the vision tower too (patch embedding, blocks, merger). The paper keeps a
    /// pretrained tower frozen (LoRA on the merger optional); a random-init base (`tiny`) has no
    /// useful frozen features, so it learns them through these adapters. Training then encodes
    /// the frames in the graph of every step instead of once.
    pub lora_vision: bool,
    /// A domain-pretrained base: the directory `fantasyvln pretrain` writes (`RUN/base`, or the
    /// shipped `assets/tiny_domain`). Its adapter is merged into the base weights (for `tiny`,
    /// the random-init weights of the seed it was pretrained on) before the vocabulary is
    /// extended and fresh LoRA adapters are attached, so fine-tuning starts from a model that
    /// already sees, as the paper's does from Qwen2.5-VL. A relative path is relative to the
    /// working directory.
    pub base_adapter: Option<PathBuf>,
    /// Spread of the `tiny` preset's random weights: `fan_in` (std `1/sqrt(fan_in)` per matrix,
    /// the default) or `hf` (std 0.02, transformers' `initializer_range`, under which a 64-wide
    /// model starts with uniform attention that LoRA hardly leaves; the setting of the runs
    /// before 2026-12-17).
    pub init: Init,
}

/// A `[model]` table as written: any key but `preset` may be missing.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PartialModelSpec {
    preset: Preset,
    model_dir: Option<PathBuf>,
    seed: Option<u64>,
    image_side: Option<usize>,
    lora_r: Option<usize>,
    lora_alpha: Option<f64>,
    lora_dropout: Option<f64>,
    dtype: Option<ModelDtype>,
    new_rows_noise: Option<f64>,
    lora_vision: Option<bool>,
    base_adapter: Option<PathBuf>,
    init: Option<Init>,
}

impl TryFrom<PartialModelSpec> for ModelSpec {
    type Error = String;
    fn try_from(p: PartialModelSpec) -> std::result::Result<ModelSpec, String> {
        let base = match p.preset {
            Preset::Tiny => ModelSpec::tiny(0),
            Preset::Dir => ModelSpec::dir(PathBuf::new(), 0),
        };
        ModelSpec {
            preset: p.preset,
            model_dir: p.model_dir,
            seed: p.seed.unwrap_or(base.seed),
            image_side: p.image_side.unwrap_or(base.image_side),
            lora_r: p.lora_r.unwrap_or(base.lora_r),
            lora_alpha: p.lora_alpha.unwrap_or(base.lora_alpha),
            lora_dropout: p.lora_dropout.unwrap_or(base.lora_dropout),
            dtype: p.dtype.unwrap_or(base.dtype),
            new_rows_noise: p.new_rows_noise.unwrap_or(base.new_rows_noise),
            lora_vision: p.lora_vision.unwrap_or(base.lora_vision),
            base_adapter: p.base_adapter,
            init: p.init.unwrap_or(base.init),
        }
        .checked()
    }
}

/// Largest `image_side` accepted (a 4096 px view is already 21 000 vision tokens).
pub const MAX_IMAGE_SIDE: usize = 4096;

impl ModelSpec {
    /// Checks the ranges of the numbers (what a config or checkpoint file may hold); the error
    /// names the field and the value.
    pub fn validate(&self) -> Result<()> {
        self.clone()
            .checked()
            .map(|_| ())
            .map_err(anyhow::Error::msg)
    }

    fn checked(self) -> std::result::Result<ModelSpec, String> {
        if !(1..=MAX_IMAGE_SIDE).contains(&self.image_side) {
            return Err(format!(
                "model.image_side = {} is out of range (1..={MAX_IMAGE_SIDE})",
                self.image_side
            ));
        }
        if !(1..=1024).contains(&self.lora_r) {
            return Err(format!(
                "model.lora_r = {} is out of range (1..=1024)",
                self.lora_r
            ));
        }
        if !(self.lora_alpha.is_finite() && self.lora_alpha > 0.0) {
            return Err(format!(
                "model.lora_alpha = {} must be a finite number > 0",
                self.lora_alpha
            ));
        }
        if !(0.0..1.0).contains(&self.lora_dropout) {
            return Err(format!(
                "model.lora_dropout = {} must be in [0, 1)",
                self.lora_dropout
            ));
        }
        if !(0.0..=10.0).contains(&self.new_rows_noise) {
            return Err(format!(
                "model.new_rows_noise = {} must be in [0, 10]",
                self.new_rows_noise
            ));
        }
        Ok(self)
    }

    /// The `tiny` preset: 112-pixel views, LoRA rank 32 / alpha 64, no dropout.
    pub fn tiny(seed: u64) -> ModelSpec {
        ModelSpec {
            preset: Preset::Tiny,
            model_dir: None,
            seed,
            image_side: 112,
            lora_r: 32,
            lora_alpha: 64.0,
            lora_dropout: 0.0,
            dtype: ModelDtype::F32,
            new_rows_noise: 0.02,
            lora_vision: false,
            base_adapter: None,
            init: Init::FanIn,
        }
    }

    /// A hub checkpoint directory (the paper's setting: rank 32, alpha 64, dropout 0.05,
    /// 448-pixel views).
    pub fn dir(model_dir: PathBuf, seed: u64) -> ModelSpec {
        ModelSpec {
            preset: Preset::Dir,
            model_dir: Some(model_dir),
            image_side: 448,
            lora_dropout: 0.05,
            new_rows_noise: 0.0,
            ..ModelSpec::tiny(seed)
        }
    }

    /// Whether `other` builds the same model: equal, with `base_adapter` compared as the folder
    /// it names (a relative path resolved against the working directory), so that a run
    /// recorded with a relative path resumes under the absolute one.
    pub fn same_model(&self, other: &ModelSpec) -> bool {
        fn resolved(s: &ModelSpec) -> ModelSpec {
            let mut s = s.clone();
            s.base_adapter = s.base_adapter.map(|p| std::path::absolute(&p).unwrap_or(p));
            s
        }
        resolved(self) == resolved(other)
    }

    /// The LoRA configuration: all linear layers of the language model (and, with
    /// `lora_vision`, every linear layer of the vision tower: patch embedding, attention,
    /// MLPs, merger, i.e. PEFT's `all-linear`).
    pub fn lora(&self) -> LoraConfig {
        let base = LoraConfig::default();
        LoraConfig {
            r: self.lora_r,
            alpha: self.lora_alpha,
            dropout: self.lora_dropout,
            include_vision: self.lora_vision,
            target_modules: if self.lora_vision {
                vec!["all-linear".into()]
            } else {
                base.target_modules.clone()
            },
            ..base
        }
    }
}
