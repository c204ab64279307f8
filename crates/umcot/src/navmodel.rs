//! The FantasyVLN policy network, shared by the trainer and the policy agent: Qwen2.5-VL with
//! the FantasyVLN vocabulary (new rows trainable), LoRA on the language model, a frozen vision
//! tower whose per-frame embeddings are cached, and the chat encoding of the one prompt builder.
//!
//! A checkpoint directory holds `nav_model.json` (the [`ModelSpec`]: which base, image size) and
//! the adapter in the PEFT layout (`adapter_config.json` + `adapter_model.safetensors`).

use std::collections::HashMap;
use std::hash::{Hash, Hasher};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor, Var};
use image::RgbImage;
use qwen25vl::attention::AttnSpans;
use qwen25vl::chat::{self, ChatOptions, Encoded, Message, Part, Role};
use qwen25vl::lora::{apply_lora, LoraConfig};
use qwen25vl::peft::{read_adapter, save_model_adapter, PeftLayout};
use qwen25vl::preprocess::ImageProcessor;
use qwen25vl::tokenizer::QwenTokenizer;
use qwen25vl::trainable::Trainable;
use qwen25vl::vocab::ExtendedVocab;
use qwen25vl::weights::RandomInit;
use qwen25vl::{Config, ForwardInput, ForwardMode, Grid, Qwen25VL};
use serde::{Deserialize, Serialize};

use crate::prompt::IMAGE_PLACEHOLDER;
pub use crate::tiny_tokenizer::{tiny_tokenizer, TINY_VOCAB};
use crate::vocab::{extend_tokenizer, FantasyTokens};

/// The built-in tiny architecture (random init, trains on a CPU).
pub const TINY_CONFIG: &str = include_str!("presets/tiny.json");

/// The spec file of a checkpoint directory.
pub const SPEC_FILE: &str = "nav_model.json";

/// The tokenizer of a checkpoint directory (extended by the FantasyVLN tokens): loading uses it
/// instead of training or reading the preset's, so a saved run keeps its ids.
pub const TOKENIZER_FILE: &str = "tokenizer.json";

/// The `tiny` base architecture (`config.json` layout) of a checkpoint directory.
pub const BASE_CONFIG_FILE: &str = "base_config.json";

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

/// The policy network and everything needed to feed it.
pub struct NavModel {
    /// What it was built from.
    pub spec: ModelSpec,
    /// The Qwen2.5-VL model (adapters attached, vocabulary extended).
    pub model: Qwen25VL,
    /// The extended `embed_tokens` / `lm_head` with their trainable new rows.
    pub vocab: ExtendedVocab,
    /// Ids of the FantasyVLN tokens.
    pub tokens: FantasyTokens,
    /// The extended tokenizer.
    pub tokenizer: QwenTokenizer,
    /// Image preprocessing (sized by `spec.image_side`).
    pub processor: ImageProcessor,
    /// The `tiny` base architecture (saved as [`BASE_CONFIG_FILE`]).
    base_config: Option<serde_json::Value>,
    cache: HashMap<u64, (Tensor, Grid)>,
}

/// The most frames the embedding cache holds before it is cleared.
const MAX_CACHED_FRAMES: usize = 200_000;

/// The `tiny` preset's architecture with the ids of the built-in tokenizer.
pub fn tiny_config() -> Result<Config> {
    tiny_config_for(&tiny_tokenizer()?)
}

fn tiny_config_for(tok: &QwenTokenizer) -> Result<Config> {
    Config::from_value(&tiny_config_value(tok)?).context("the built-in tiny config")
}

/// The `tiny` architecture as `config.json` text, with the ids of `tok`.
fn tiny_config_value(tok: &QwenTokenizer) -> Result<serde_json::Value> {
    let mut v: serde_json::Value =
        serde_json::from_str(TINY_CONFIG).context("the built-in tiny config")?;
    let sp = tok.specials();
    v["vocab_size"] = tok.vocab_size().into();
    v["image_token_id"] = sp.image_pad.into();
    v["video_token_id"] = sp.video_pad.into();
    v["vision_start_token_id"] = sp.vision_start.into();
    v["vision_end_token_id"] = sp.vision_end.into();
    Ok(v)
}

/// The tokenizer and, for `tiny`, the base architecture a directory written by
/// [`NavModel::save`] holds; `None` for a directory from before they were saved.
fn saved_base(
    dir: &Path,
    spec: &ModelSpec,
) -> Result<Option<(QwenTokenizer, Option<serde_json::Value>)>> {
    let tok_path = dir.join(TOKENIZER_FILE);
    if !tok_path.is_file() {
        return Ok(None);
    }
    let tok = QwenTokenizer::from_file(&tok_path)?;
    let cfg = if spec.preset == Preset::Tiny {
        let path = dir.join(BASE_CONFIG_FILE);
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!(
                "reading {} (saved beside {})",
                path.display(),
                tok_path.display()
            )
        })?;
        Some(serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?)
    } else {
        None
    };
    Ok(Some((tok, cfg)))
}

/// The base model of `spec`, its tokenizer and processor, and (for `tiny`) the architecture it
/// was built from. The tokenizer and architecture come from `saved` when that directory holds
/// them (a checkpoint, a domain base), else from the preset (for `tiny`, the tokenizer trained
/// in-process).
fn base_model(
    spec: &ModelSpec,
    device: &Device,
    saved: Option<&Path>,
) -> Result<(
    Qwen25VL,
    QwenTokenizer,
    ImageProcessor,
    Option<serde_json::Value>,
)> {
    let dtype = spec.dtype.candle();
    let base = match &spec.base_adapter {
        Some(dir) => Some(base_spec(dir, spec)?),
        None => None,
    };
    let saved = match saved {
        Some(dir) => saved_base(dir, spec)?,
        None => None,
    };
    let (model, tokenizer, mut processor, base_config) = match spec.preset {
        Preset::Tiny => {
            let (tok, cfg_value) = match saved {
                Some((tok, Some(v))) => (tok, v),
                _ => {
                    let tok = tiny_tokenizer()?;
                    let v = tiny_config_value(&tok)?;
                    (tok, v)
                }
            };
            let cfg = Config::from_value(&cfg_value).context("the tiny base config")?;
            // A domain base was pretrained from the random weights of its own seed and init.
            let (seed, init) = match &base {
                Some(b) => (b.seed, b.init),
                None => (spec.seed, spec.init),
            };
            let model = Qwen25VL::random_init(&cfg, seed, init.random_init(), dtype, device)?;
            (model, tok, ImageProcessor::default(), Some(cfg_value))
        }
        Preset::Dir => {
            let dir = spec
                .model_dir
                .as_ref()
                .context("preset `dir` needs model_dir")?;
            let model = Qwen25VL::load(dir, dtype, device)?;
            let tok = match saved {
                Some((tok, _)) => tok,
                None => QwenTokenizer::from_model_dir(dir)?,
            };
            let pp = dir.join("preprocessor_config.json");
            let proc = if pp.exists() {
                ImageProcessor::from_json_file(&pp)?
            } else {
                ImageProcessor::default()
            };
            (model, tok, proc, None)
        }
    };
    let mut model = model;
    if let Some(dir) = &spec.base_adapter {
        merge_base_adapter(&mut model, dir)?;
    }
    let factor = processor.patch_size * processor.merge_size;
    if spec.image_side < factor || !spec.image_side.is_multiple_of(factor) {
        bail!(
            "image_side {} must be a positive multiple of {factor}",
            spec.image_side
        );
    }
    processor.max_pixels = spec.image_side * spec.image_side;
    processor.min_pixels = processor.min_pixels.min(processor.max_pixels);
    Ok((model, tokenizer, processor, base_config))
}

/// The spec a domain base was pretrained with; its preset must be `spec`'s.
fn base_spec(dir: &Path, spec: &ModelSpec) -> Result<ModelSpec> {
    let path = dir.join(SPEC_FILE);
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "model.base_adapter: reading {} (a `fantasyvln pretrain` output directory)",
            path.display()
        )
    })?;
    let base: ModelSpec =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    if base.preset != spec.preset {
        bail!(
            "model.base_adapter {} was pretrained on preset {}, not {}",
            dir.display(),
            base.preset,
            spec.preset
        );
    }
    if base.base_adapter.is_some() {
        bail!(
            "model.base_adapter {}: a base built on another base is not supported",
            dir.display()
        );
    }
    if base.image_side != spec.image_side {
        tracing::warn!(
            "model.base_adapter {} was pretrained on {}-pixel views, this model uses {}",
            dir.display(),
            base.image_side,
            spec.image_side
        );
    }
    Ok(base)
}

/// Folds the domain base in `dir` into `model`: its LoRA factors are merged into the weights
/// and its trained `lm_head` rows (PEFT trainable tokens covering the base vocabulary, see
/// [`crate::pretrain`]) replace the base rows. Its rows for the FantasyVLN tokens are not used:
/// the vocabulary is extended afresh.
fn merge_base_adapter(model: &mut Qwen25VL, dir: &Path) -> Result<()> {
    let what = || format!("model.base_adapter {}", dir.display());
    let adapter = read_adapter(dir, model.device()).with_context(what)?;
    adapter.apply(model.linears_mut()).with_context(what)?;
    for (_, layer) in model.linears_mut() {
        layer.take_adapter(true)?;
    }
    let head = model.lm_head().weight.clone();
    let n_vocab = head.dim(0)?;
    if let Some(rows) = adapter.token_rows("lm_head", &head).with_context(what)? {
        if rows.n_base() < n_vocab {
            let w = rows.weight()?;
            if w.dim(0)? < n_vocab {
                bail!(
                    "{}: its lm_head rows end before the vocabulary's {n_vocab}",
                    what()
                );
            }
            model.lm_head_mut().weight = w.narrow(0, 0, n_vocab)?.contiguous()?;
        }
    }
    Ok(())
}

fn add_row_noise(vocab: &ExtendedVocab, std: f64, seed: u64) -> Result<()> {
    use rand::SeedableRng;
    use rand_distr::Distribution;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x6e65_775f_726f_7773);
    let normal = rand_distr::Normal::new(0.0f32, std as f32)?;
    for rows in [Some(&vocab.embed_tokens), vocab.lm_head.as_ref()]
        .into_iter()
        .flatten()
    {
        if let Some(v) = &rows.extra {
            let t = v.as_tensor();
            let noise: Vec<f32> = (0..t.elem_count())
                .map(|_| normal.sample(&mut rng))
                .collect();
            let noise = Tensor::from_vec(noise, t.shape(), t.device())?.to_dtype(t.dtype())?;
            v.set(&(t + noise)?)?;
        }
    }
    Ok(())
}

impl NavModel {
    /// A fresh policy: the base model, the vocabulary extended (new rows at the mean of the old
    /// ones) and fresh LoRA adapters on the language model.
    ///
    /// A domain base (`spec.base_adapter`) that holds its tokenizer lends it to the new model.
    pub fn new(spec: &ModelSpec, device: &Device) -> Result<NavModel> {
        let (mut model, mut tokenizer, processor, base_config) =
            base_model(spec, device, spec.base_adapter.as_deref())?;
        let (ext, tokens) = extend_tokenizer(&mut tokenizer)?;
        let vocab = ExtendedVocab::extend(&mut model, &ext)?;
        if spec.new_rows_noise > 0.0 {
            add_row_noise(&vocab, spec.new_rows_noise, spec.seed)?;
            vocab.install(&mut model)?;
        }
        // Per-layer seeds: the language-model adapters do not depend on `lora_vision`.
        apply_lora(model.linears_mut(), &spec.lora(), spec.seed)?;
        Ok(NavModel {
            spec: spec.clone(),
            model,
            vocab,
            tokens,
            tokenizer,
            processor,
            base_config,
            cache: HashMap::new(),
        })
    }

    /// Loads a checkpoint directory written by [`NavModel::save`]: its tokenizer and base
    /// architecture when it holds them (older directories: the preset's).
    pub fn load(dir: &Path, device: &Device) -> Result<NavModel> {
        let spec_path = dir.join(SPEC_FILE);
        let text = std::fs::read_to_string(&spec_path)
            .with_context(|| format!("reading {}", spec_path.display()))?;
        let spec: ModelSpec = serde_json::from_str(&text)
            .with_context(|| format!("parsing {}", spec_path.display()))?;
        let (mut model, mut tokenizer, processor, base_config) =
            base_model(&spec, device, Some(dir))?;
        let (_, tokens) = extend_tokenizer(&mut tokenizer)?;
        let adapter =
            read_adapter(dir, device).with_context(|| format!("adapter in {}", dir.display()))?;
        let vocab = adapter.load_into(&mut model)?.with_context(|| {
            format!("{}: the adapter has no trainable token rows", dir.display())
        })?;
        let mut nav = NavModel {
            spec,
            model,
            vocab,
            tokens,
            tokenizer,
            processor,
            base_config,
            cache: HashMap::new(),
        };
        // A diverged run's weights must not be trained on or evaluated.
        let what = format!(
            "the adapter {}",
            dir.join(qwen25vl::peft::ADAPTER_WEIGHTS).display()
        );
        crate::train::guard::ensure_finite_params(&nav.trainable(), &what)?;
        Ok(nav)
    }

    /// Writes the spec, the adapter (PEFT layout), the tokenizer and (for `tiny`) the base
    /// architecture into `dir` (created if needed): everything [`NavModel::load`] needs.
    pub fn save(&mut self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let base = match &self.spec.model_dir {
            Some(d) => d.display().to_string(),
            None => format!("fantasyvln-tiny-seed{}", self.spec.seed),
        };
        let lora = self.spec.lora();
        save_model_adapter(
            dir,
            &mut self.model,
            &lora,
            Some(&self.vocab),
            &base,
            PeftLayout::Nested,
        )?;
        self.tokenizer.save(dir.join(TOKENIZER_FILE))?;
        if let Some(cfg) = &self.base_config {
            crate::store::write_atomic(
                &dir.join(BASE_CONFIG_FILE),
                serde_json::to_string_pretty(cfg)?.as_bytes(),
            )?;
        }
        crate::store::write_atomic(
            &dir.join(SPEC_FILE),
            serde_json::to_string_pretty(&self.spec)?.as_bytes(),
        )
    }

    /// The trainable parameters (LoRA factors and new token rows) by stable name.
    pub fn trainable(&mut self) -> Vec<(String, Var)> {
        Trainable::from_model(&mut self.model, Some(&self.vocab))
            .params
            .into_iter()
            .map(|p| (p.name, p.var))
            .collect()
    }

    /// Switches LoRA dropout on (training) or off.
    pub fn set_training(&mut self, on: bool) {
        for (_, l) in self.model.model.linears_mut() {
            l.set_training(on);
        }
    }

    /// Re-installs the token matrices from their variables (after an optimiser step).
    pub fn sync_vocab(&mut self) -> Result<()> {
        self.vocab.install(&mut self.model)
    }

    /// The ids of the four action tokens in [`lhvln::Action::id`] order (stop, left, forward,
    /// right).
    pub fn action_ids(&self) -> [u32; 4] {
        let t = &self.tokens;
        [t.stop, t.left, t.forward, t.right]
    }

    /// The training forward's logits of the first action in `sample`'s `mode` answer,
    /// teacher-forced on the prompt (its images loaded as `frames`, in
    /// [`crate::store::Sample::images`] order): the four action logits in
    /// [`NavModel::action_ids`] order, and the index there of the answer's own first action.
    pub fn first_action_logits(
        &mut self,
        sample: &crate::store::Sample,
        frames: &[&RgbImage],
        mode: crate::Mode,
    ) -> Result<(usize, [f32; 4])> {
        let actions = self.action_ids();
        let (embeds, grids) = self.embed_frames(frames)?;
        let enc = self.encode(&sample.prompt(mode), &grids, Some(&sample.answer(mode)?))?;
        // The logits at t predict token t + 1: the first answer token that is an action.
        let t = (0..enc.input_ids.len().saturating_sub(1))
            .find(|&t| enc.answer_mask[t + 1] && actions.contains(&enc.input_ids[t + 1]))
            .with_context(|| {
                format!("sample {}: no action token in the answer", sample.slice_id)
            })?;
        let truth = actions
            .iter()
            .position(|&a| a == enc.input_ids[t + 1])
            .context("an action id")?;
        let batch = build_batch(
            self,
            &[SeqInput {
                ids: &enc.input_ids,
                grids: &grids,
                image_embeds: Some(&embeds),
                pixels: None,
                rows: &[t],
            }],
        )?;
        let logits = self.gathered_logits(&batch, false)?.to_vec2::<f32>()?;
        Ok((truth, actions.map(|a| logits[0][a as usize])))
    }

    /// Number of merged vision tokens of one view.
    pub fn tokens_per_view(&self, width: usize, height: usize) -> Result<usize> {
        let (h, w) = self.processor.smart_resize(height, width)?;
        Ok(h * w
            / (self.processor.patch_size
                * self.processor.patch_size
                * self.processor.merge_size.pow(2)))
    }

    /// Merged embeddings of the frames (concatenated in order) and their grids; frames seen before
    /// come from the cache (the vision tower is frozen), the others are encoded in one batch.
    pub fn embed_frames(&mut self, frames: &[&RgbImage]) -> Result<(Tensor, Vec<Grid>)> {
        let keys: Vec<u64> = frames.iter().map(|f| frame_key(f)).collect();
        let mut missing: Vec<usize> = Vec::new();
        for (i, k) in keys.iter().enumerate() {
            if !self.cache.contains_key(k) && !missing.iter().any(|&j| keys[j] == *k) {
                missing.push(i);
            }
        }
        if !missing.is_empty() {
            if self.cache.len() + missing.len() > MAX_CACHED_FRAMES {
                self.cache.clear();
            }
            let imgs: Vec<RgbImage> = missing.iter().map(|&i| frames[i].clone()).collect();
            let (pixels, grids) = self
                .processor
                .preprocess_batch(&imgs, self.model.device())?;
            let pixels = pixels.to_dtype(self.model.dtype())?;
            let embeds = self
                .model
                .encode_images(&pixels, &grids, ForwardMode::Inference)?;
            let merge = self.model.config().vision.merge_unit();
            let parts = qwen25vl::vision::split_per_image(&embeds, &grids, merge)?;
            for ((&i, e), g) in missing.iter().zip(parts).zip(grids) {
                self.cache.insert(keys[i], (e.contiguous()?, g));
            }
        }
        if frames.is_empty() {
            return Ok((
                Tensor::zeros(
                    (0, self.model.config().text.hidden_size),
                    self.model.dtype(),
                    self.model.device(),
                )?,
                vec![],
            ));
        }
        let mut embeds = Vec::with_capacity(frames.len());
        let mut grids = Vec::with_capacity(frames.len());
        for k in &keys {
            let (e, g) = &self.cache[k];
            embeds.push(e.clone());
            grids.push(*g);
        }
        Ok((Tensor::cat(&embeds, 0)?, grids))
    }

    /// Number of frames in the embedding cache.
    pub fn cached_frames(&self) -> usize {
        self.cache.len()
    }

    /// Drops the embedding cache.
    pub fn clear_cache(&mut self) {
        self.cache.clear();
    }

    /// Encodes a user prompt (with one `<image>` placeholder per grid) and, for training, the
    /// assistant answer, through the Qwen2.5-VL chat template. Without an answer the generation
    /// prompt (`<|im_start|>assistant\n`) is appended.
    pub fn encode(&self, prompt: &str, grids: &[Grid], answer: Option<&str>) -> Result<Encoded> {
        let pieces: Vec<&str> = prompt.split(IMAGE_PLACEHOLDER).collect();
        if pieces.len() != grids.len() + 1 {
            bail!(
                "the prompt has {} image placeholders but {} images were given",
                pieces.len() - 1,
                grids.len()
            );
        }
        let merge = self.processor.merge_size;
        let mut parts = Vec::with_capacity(2 * pieces.len());
        for (i, text) in pieces.iter().enumerate() {
            if !text.is_empty() {
                parts.push(Part::text(*text));
            }
            if let Some(g) = grids.get(i) {
                parts.push(Part::image_from_grid(*g, merge)?);
            }
        }
        let user = vec![Message::new(Role::User, parts)];
        let opts = ChatOptions::default();
        match answer {
            Some(a) => chat::encode_sample(&self.tokenizer, &user, a, &opts),
            None => {
                let ids = chat::encode_prompt(&self.tokenizer, &user, &opts)?;
                let n = ids.len();
                Ok(Encoded {
                    input_ids: ids,
                    answer_mask: vec![false; n],
                })
            }
        }
    }

    /// Hidden states of a right-padded batch, gathered at `rows` (flat `b * L + t` indices), then
    /// projected to logits `[rows.len(), vocab]`. `grad` selects the differentiable forward.
    pub fn gathered_logits(&mut self, batch: &SeqBatch, grad: bool) -> Result<Tensor> {
        self.sync_vocab()?;
        let mode = if grad {
            ForwardMode::Differentiable
        } else {
            ForwardMode::Inference
        };
        self.set_training(grad);
        let encoded = match &batch.pixels {
            Some(p) if batch.image_embeds.is_none() => Some(self.model.encode_images(
                &p.to_dtype(self.model.dtype())?,
                &batch.grids,
                mode,
            )?),
            _ => None,
        };
        let inp = ForwardInput {
            input_ids: &batch.input_ids,
            image_embeds: batch.image_embeds.as_ref().or(encoded.as_ref()),
            position_ids: &batch.position_ids,
            attention_mask: None,
        };
        let hidden = match &batch.spans {
            Some(spans) => self.model.forward_hidden_spans(&inp, spans, mode)?,
            None => self.model.forward_hidden(&inp, mode)?,
        };
        let (b, l, h) = hidden.dims3()?;
        let flat = hidden.reshape((b * l, h))?;
        let picked = flat.index_select(&batch.rows, 0)?;
        self.model.logits(&picked)
    }
}

/// A right-padded batch of encoded sequences ready for [`NavModel::gathered_logits`].
pub struct SeqBatch {
    /// `[B, L]` u32 token ids (padding: the end-of-text id).
    pub input_ids: Tensor,
    /// `(3, B, L)` M-RoPE positions (padding continues the text positions).
    pub position_ids: Tensor,
    /// Image embeddings of all sequences, in order.
    pub image_embeds: Option<Tensor>,
    /// Or the images' patches (`[N, patch_dim]`, all sequences in order), encoded by the vision
    /// tower inside the forward (trainable vision adapters).
    pub pixels: Option<Tensor>,
    /// Grids of all images of the batch, in order.
    pub grids: Vec<Grid>,
    /// Flat indices `b * L + t` of the positions whose logits are needed.
    pub rows: Tensor,
    /// The packed layout's attention spans (`None`: right-padded rows, causal attention).
    pub spans: Option<AttnSpans>,
}

/// One sequence for [`build_batch`]: ids, the grids of its images and their embeddings.
pub struct SeqInput<'a> {
    /// Token ids (image tokens expanded).
    pub ids: &'a [u32],
    /// Grids of the images, in order.
    pub grids: &'a [Grid],
    /// `[N, hidden]` merged embeddings of the images.
    pub image_embeds: Option<&'a Tensor>,
    /// Or their patches `[n_patches, patch_dim]` (see [`SeqBatch::pixels`]).
    pub pixels: Option<&'a Tensor>,
    /// Positions `t` whose logits are needed.
    pub rows: &'a [usize],
}

/// How [`build_batch`] lays out its sequences.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BatchLayout {
    /// One row per sequence, right-padded to the longest. Padding sits after every real token,
    /// so causal attention never lets a real token see it and no attention mask is needed.
    Padded,
    /// All sequences back to back in one row, each attending only to itself
    /// ([`AttnSpans::packed`]): no compute goes to padding. Needs the fused attention (CPU f32)
    /// to pay; elsewhere it falls back to a `(total x total)` mask.
    Packed,
}

impl BatchLayout {
    /// Packed where the fused attention runs (CPU f32), padded elsewhere.
    pub fn auto(nav: &NavModel) -> BatchLayout {
        if nav.model.device().is_cpu()
            && nav.model.dtype() == candle_core::DType::F32
            && !qwen25vl::runtime::composed_attention_forced()
        {
            BatchLayout::Packed
        } else {
            BatchLayout::Padded
        }
    }
}

/// Lays sequences out as one batch in the layout [`BatchLayout::auto`] picks.
pub fn build_batch(nav: &NavModel, seqs: &[SeqInput<'_>]) -> Result<SeqBatch> {
    build_batch_as(nav, seqs, BatchLayout::auto(nav))
}

/// Lays sequences out as one batch in `layout`; the logits at the requested rows do not depend
/// on the layout (up to float summation order).
pub fn build_batch_as(
    nav: &NavModel,
    seqs: &[SeqInput<'_>],
    layout: BatchLayout,
) -> Result<SeqBatch> {
    let dev = nav.model.device();
    let longest = seqs
        .iter()
        .map(|s| s.ids.len())
        .max()
        .context("empty batch")?;
    let lengths: Vec<usize> = seqs.iter().map(|s| s.ids.len()).collect();
    let total: usize = lengths.iter().sum();
    // Row width and where each sequence starts in the flat `row * width + t` index.
    let (n_rows, width) = match layout {
        BatchLayout::Padded => (seqs.len(), longest),
        BatchLayout::Packed => (1, total),
    };
    let pad = nav.tokenizer.specials().endoftext;
    let mut ids = Vec::with_capacity(n_rows * width);
    let mut ropes = Vec::with_capacity(seqs.len());
    let mut rows = Vec::new();
    let mut embeds = Vec::new();
    let mut pixels = Vec::new();
    let mut grids = Vec::new();
    let mut start = 0usize;
    for s in seqs.iter() {
        let mut r = nav.model.rope_index(s.ids, None, s.grids)?;
        let fill = match layout {
            BatchLayout::Padded => longest - s.ids.len(),
            BatchLayout::Packed => 0,
        };
        let next = r
            .pos
            .iter()
            .map(|p| p.last().copied().unwrap_or(-1))
            .max()
            .unwrap_or(-1)
            + 1;
        for ax in 0..3 {
            r.pos[ax].extend((0..fill as i64).map(|k| next + k));
        }
        ropes.push(r);
        ids.extend_from_slice(s.ids);
        ids.extend(std::iter::repeat_n(pad, fill));
        rows.extend(s.rows.iter().map(|&t| (start + t) as u32));
        start += s.ids.len() + fill;
        if let Some(e) = s.image_embeds {
            embeds.push(e.clone());
        }
        if let Some(p) = s.pixels {
            pixels.push(p.clone());
        }
        grids.extend_from_slice(s.grids);
    }
    let cat = |xs: Vec<Tensor>| -> Result<Option<Tensor>> {
        Ok(if xs.is_empty() {
            None
        } else {
            Some(Tensor::cat(&xs, 0)?)
        })
    };
    let position_ids = match layout {
        BatchLayout::Padded => qwen25vl::rope::batch_position_ids(&ropes, dev)?,
        BatchLayout::Packed => {
            // One row: each axis is the sequences' positions one after the other.
            let mut flat = Vec::with_capacity(3 * total);
            for ax in 0..3 {
                for r in &ropes {
                    flat.extend_from_slice(&r.pos[ax]);
                }
            }
            Tensor::from_vec(flat, (3, 1, total), dev)?
        }
    };
    let n = rows.len();
    Ok(SeqBatch {
        input_ids: Tensor::from_vec(ids, (n_rows, width), dev)?,
        position_ids,
        image_embeds: cat(embeds)?,
        pixels: cat(pixels)?,
        grids,
        rows: Tensor::from_vec(rows, n, dev)?,
        spans: (layout == BatchLayout::Packed).then(|| AttnSpans::packed(&lengths)),
    })
}

fn frame_key(img: &RgbImage) -> u64 {
    let mut h = std::collections::hash_map::DefaultHasher::new();
    img.dimensions().hash(&mut h);
    img.as_raw().hash(&mut h);
    h.finish()
}
