//! The FantasyVLN policy network, shared by the trainer and the policy agent: Qwen2.5-VL with
//! the FantasyVLN vocabulary (new rows trainable), LoRA on the language model, a frozen vision
//! tower whose per-frame embeddings are cached, and the chat encoding of the one prompt builder.
//!
//! A checkpoint directory holds `nav_model.json` (the [`ModelSpec`]: which base, image size) and
//! the adapter in the PEFT layout (`adapter_config.json` + `adapter_model.safetensors`).
//!
//! One job a file: `spec` (the [`ModelSpec`] and its typed fields), `tiny` (the built-in
//! preset's architecture), `base` (the base model, the tokenizer a saved directory holds, the
//! domain base merged in), `batch` (batches of encoded sequences), `wise` (WiSE-FT: a tuned
//! policy moved back towards its start); this file is the network
//! itself (build, load, save, embed frames, encode, logits).

use std::collections::HashMap;
use std::hash::{Hash, Hasher};
use std::path::Path;

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor, Var};
use image::RgbImage;
use qwen25vl::chat::{self, ChatOptions, Encoded, Message, Part, Role};
use qwen25vl::lora::apply_lora;
use qwen25vl::peft::{read_adapter, save_model_adapter, PeftLayout};
use qwen25vl::preprocess::ImageProcessor;
use qwen25vl::tokenizer::QwenTokenizer;
use qwen25vl::trainable::Trainable;
use qwen25vl::vocab::ExtendedVocab;
use qwen25vl::{ForwardInput, ForwardMode, Grid, Qwen25VL};

use crate::prompt::IMAGE_PLACEHOLDER;
pub use crate::tiny_tokenizer::{tiny_tokenizer, TINY_VOCAB};
use crate::train::loss::Logits;
use crate::vocab::{extend_tokenizer, FantasyTokens};

mod base;
mod batch;
use base::base_model;
mod spec;
mod tiny;
mod wise;

pub use batch::{build_batch, build_batch_as, BatchLayout, SeqBatch, SeqInput};
pub use spec::{Init, ModelDtype, ModelSpec, Preset, MAX_IMAGE_SIDE};
pub use tiny::{tiny_config, TINY_CONFIG};
pub use wise::write_wise_checkpoint;

/// The spec file of a checkpoint directory.
pub const SPEC_FILE: &str = "nav_model.json";

/// The tokenizer of a checkpoint directory (extended by the FantasyVLN tokens): loading uses it
/// instead of training or reading the preset's, so a saved run keeps its ids.
pub const TOKENIZER_FILE: &str = "tokenizer.json";

/// The `tiny` base architecture (`config.json` layout) of a checkpoint directory.
pub const BASE_CONFIG_FILE: &str = "base_config.json";

/// The first action of a sample's answer beside the network's pick ([`NavModel::first_action`]),
/// as indices in [`NavModel::action_ids`] order (0 stop, 1 left, 2 forward, 3 right).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FirstAction {
    /// The answer's own first action.
    pub truth: usize,
    /// The action of the largest logit (the last of equal ones, as [`Iterator::max_by`]).
    pub best: usize,
    /// The four action logits, teacher-forced on the prompt.
    pub logits: [f32; 4],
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
    /// ones, plus `spec.new_rows_noise`) and fresh LoRA adapters on the language model.
    ///
    /// A domain base (`spec.base_adapter`) that holds its tokenizer lends it to the new model,
    /// and its rows for the new tokens, when it has them, replace the mean (no noise): with the
    /// adapters' zero delta the fresh policy computes what the base computes. The base is
    /// recorded by its absolute path, so the policy's checkpoints load from any working
    /// directory.
    pub fn new(spec: &ModelSpec, device: &Device) -> Result<NavModel> {
        let mut spec = spec.clone();
        if let Some(dir) = &spec.base_adapter {
            spec.base_adapter = Some(
                std::path::absolute(dir)
                    .with_context(|| format!("model.base_adapter {}", dir.display()))?,
            );
        }
        let spec = &spec;
        Self::build(
            spec.clone(),
            device,
            spec.base_adapter.as_deref(),
            |model, ext| {
                let vocab = ExtendedVocab::extend(model, ext)?;
                let from_base = match spec.base_adapter.as_deref() {
                    Some(dir) => base::base_token_rows(dir, &vocab)?,
                    None => None,
                };
                if let Some(rows) = from_base {
                    let targets = [Some(&vocab.embed_tokens), vocab.lm_head.as_ref()];
                    for (target, value) in targets.into_iter().flatten().zip(&rows) {
                        if let Some(extra) = &target.extra {
                            extra.set(value)?;
                        }
                    }
                    vocab.install(model)?;
                } else if spec.new_rows_noise > 0.0 {
                    add_row_noise(&vocab, spec.new_rows_noise, spec.seed)?;
                    vocab.install(model)?;
                }
                // Per-layer seeds: the language-model adapters do not depend on `lora_vision`.
                apply_lora(model.linears_mut(), &spec.lora(), spec.seed)?;
                Ok(vocab)
            },
        )
    }

    /// The base of `spec` (tokenizer and architecture from `saved` when it holds them), its
    /// tokenizer extended by the FantasyVLN tokens, and the vocabulary rows and adapters that
    /// `rows` puts on the model.
    fn build(
        spec: ModelSpec,
        device: &Device,
        saved: Option<&Path>,
        rows: impl FnOnce(&mut Qwen25VL, &qwen25vl::vocab::VocabExtension) -> Result<ExtendedVocab>,
    ) -> Result<NavModel> {
        let (mut model, mut tokenizer, processor, base_config) = base_model(&spec, device, saved)?;
        let (ext, tokens) = extend_tokenizer(&mut tokenizer)?;
        let vocab = rows(&mut model, &ext)?;
        Ok(NavModel {
            spec,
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
        let mut nav = Self::build(spec, device, Some(dir), |model, _| {
            let adapter = read_adapter(dir, device)
                .with_context(|| format!("adapter in {}", dir.display()))?;
            adapter.load_into(model)?.with_context(|| {
                format!("{}: the adapter has no trainable token rows", dir.display())
            })
        })?;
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
        let logits = self
            .logits_at(&enc.input_ids, &grids, &embeds, &[t])?
            .to_vec2::<f32>()?;
        Ok((truth, actions.map(|a| logits[0][a as usize])))
    }

    /// [`NavModel::first_action_logits`] of a sample of `store` (its images read from there),
    /// with the action the logits rank first.
    pub fn first_action(
        &mut self,
        store: &crate::store::SampleStore,
        sample: &crate::store::Sample,
        mode: crate::Mode,
    ) -> Result<FirstAction> {
        let frames = store.load_images(sample)?;
        let refs: Vec<&RgbImage> = frames.iter().collect();
        let (truth, logits) = self.first_action_logits(sample, &refs, mode)?;
        let best = (0..4)
            .max_by(|&a, &b| logits[a].total_cmp(&logits[b]))
            .unwrap_or(0);
        Ok(FirstAction {
            truth,
            best,
            logits,
        })
    }

    /// The logits `[rows.len(), vocab]` of one encoded sequence at positions `rows`, without
    /// gradient; `embeds` are its images' merged embeddings ([`NavModel::embed_frames`]).
    pub fn logits_at(
        &mut self,
        ids: &[u32],
        grids: &[Grid],
        embeds: &Tensor,
        rows: &[usize],
    ) -> Result<Tensor> {
        let batch = build_batch(
            self,
            &[SeqInput {
                ids,
                grids,
                image_embeds: Some(embeds),
                pixels: None,
                rows,
            }],
        )?;
        self.gathered_logits(&batch, false)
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
        let picked = self.gathered_hidden(batch, grad)?;
        self.model.logits(&picked)
    }

    /// [`NavModel::gathered_logits`] as the training loss takes them: the gathered rows as one
    /// sequence, kept as hidden rows and the head ([`Logits::Head`], so that the cross-entropy
    /// need not materialise `rows x vocab`) where the head allows.
    pub fn gathered_head(&mut self, batch: &SeqBatch, grad: bool) -> Result<Logits> {
        let picked = self.gathered_hidden(batch, grad)?;
        Logits::of_head(self.model.lm_head(), picked)
    }

    /// The hidden states of the batch's gathered rows `[rows, hidden]` (see
    /// [`NavModel::gathered_logits`]).
    fn gathered_hidden(&mut self, batch: &SeqBatch, grad: bool) -> Result<Tensor> {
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
        Ok(flat.index_select(&batch.rows, 0)?)
    }
}

fn frame_key(img: &RgbImage) -> u64 {
    let mut h = std::collections::hash_map::DefaultHasher::new();
    img.dimensions().hash(&mut h);
    img.as_raw().hash(&mut h);
    h.finish()
}
