//! `Qwen2_5_VLForConditionalGeneration`: vision tower + splice of image embeddings into the
//! token embeddings + M-RoPE decoder + `lm_head`.

use crate::attention::AttnSpans;
use crate::config::Config;
use crate::lora::{linear, LoraLinear};
use crate::ops::{self, ForwardMode};
use crate::rope::{self, MRope, RopeIndex};
use crate::text::{KvCache, TextModel};
use crate::vision::{Grid, VisionModel};
use crate::weights::Weights;
use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use std::path::Path;

/// Inputs of one forward pass.
#[derive(Debug, Clone, Copy)]
pub struct ForwardInput<'a> {
    /// Token ids `[B, L]` (u32).
    pub input_ids: &'a Tensor,
    /// Merged image embeddings `[N, hidden]` for the `N` image tokens, in order; `None` if none.
    pub image_embeds: Option<&'a Tensor>,
    /// M-RoPE position ids `(3, B, L)` (integer).
    pub position_ids: &'a Tensor,
    /// Padding mask `[B, L]` (1 keep, 0 pad); `None` = no padding.
    pub attention_mask: Option<&'a Tensor>,
}

/// The full Qwen2.5-VL model.
#[derive(Debug, Clone)]
pub struct Qwen25VL {
    /// `visual`.
    pub visual: VisionModel,
    /// `model` (the decoder).
    pub model: TextModel,
    /// `lm_head` (shares `embed_tokens` when tied).
    pub lm_head: LoraLinear,
    config: Config,
    mrope: MRope,
    tied: bool,
}

impl Qwen25VL {
    /// Loads `config.json` and the safetensors of checkpoint directory `dir`.
    pub fn load(dir: &Path, dtype: DType, device: &Device) -> Result<Self> {
        let cfg = Config::from_path(dir)?;
        let w = Weights::from_dir(dir, dtype, device)?;
        Self::from_weights(&cfg, w).with_context(|| format!("loading model from {}", dir.display()))
    }

    /// Seeded random weights (std 0.02) for benchmarks and tests.
    pub fn random(cfg: &Config, seed: u64, dtype: DType, device: &Device) -> Result<Self> {
        Self::from_weights(cfg, Weights::random(seed, 0.02, dtype, device))
    }

    /// Seeded random weights with the spread `init`.
    pub fn random_init(
        cfg: &Config,
        seed: u64,
        init: crate::weights::RandomInit,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        Self::from_weights(cfg, Weights::random_init(seed, init, dtype, device))
    }

    /// Builds the model from a weight store.
    pub fn from_weights(cfg: &Config, w: Weights) -> Result<Self> {
        Self::from_var_builder(cfg, &w.into_var_builder())
    }

    /// Builds the model from `vb`, whose paths are the hub key names (`visual.*`, `model.*`,
    /// `lm_head.weight`), as candle-transformers' models do.
    pub fn from_var_builder(cfg: &Config, vb: &VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let visual = VisionModel::load(&vb.pp("visual"), &cfg.vision)?;
        let model = TextModel::load(&vb.pp("model"), &cfg.text)?;
        let t = &cfg.text;
        let (lm_head, tied) = if t.tie_word_embeddings {
            (LoraLinear::new(model.embed_tokens.clone(), None), true)
        } else if vb.contains_tensor("lm_head.weight") {
            (
                linear(&vb.pp("lm_head"), t.vocab_size, t.hidden_size, false)?,
                false,
            )
        } else {
            bail!("checkpoint has no `lm_head.weight` and tie_word_embeddings is false");
        };
        Ok(Self {
            visual,
            model,
            lm_head,
            config: cfg.clone(),
            mrope: MRope::new(t),
            tied,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The activation dtype.
    pub fn dtype(&self) -> DType {
        self.model.embed_tokens.dtype()
    }

    /// The device.
    pub fn device(&self) -> &Device {
        self.model.embed_tokens.device()
    }

    /// Whether `lm_head` is tied to `embed_tokens`.
    pub fn is_tied(&self) -> bool {
        self.tied
    }

    /// Every linear layer with its hub key path: `visual.blocks.0.attn.qkv`, ...,
    /// `model.layers.0.self_attn.q_proj`, ..., and `lm_head` (absent when tied).
    pub fn linears_mut(&mut self) -> Vec<(String, &mut LoraLinear)> {
        let mut v = self.visual.linears_mut();
        v.extend(self.model.linears_mut());
        if !self.tied {
            v.push(("lm_head".into(), &mut self.lm_head));
        }
        v
    }

    /// `model.embed_tokens.weight` `[vocab, hidden]`.
    pub fn embed_tokens(&self) -> &Tensor {
        &self.model.embed_tokens
    }

    /// Replaces `embed_tokens` (e.g. after a vocabulary resize, or by a `Var`'s tensor for
    /// training). When tied, `lm_head` follows.
    pub fn set_embed_tokens(&mut self, t: Tensor) -> Result<()> {
        let (_, h) = t.dims2().context("embed_tokens must be 2-D")?;
        if h != self.config.text.hidden_size {
            bail!(
                "embed_tokens width {h} != hidden_size {}",
                self.config.text.hidden_size
            );
        }
        self.config.text.vocab_size = t.dim(0)?;
        if self.tied {
            self.lm_head.weight = t.clone();
        }
        self.model.embed_tokens = t;
        Ok(())
    }

    /// `lm_head`.
    pub fn lm_head(&self) -> &LoraLinear {
        &self.lm_head
    }

    /// `lm_head`, mutable (e.g. for a vocabulary resize of an untied head).
    pub fn lm_head_mut(&mut self) -> &mut LoraLinear {
        &mut self.lm_head
    }

    /// Encodes one image into merged embeddings `[t*h*w/4, hidden]` (cacheable per frame).
    pub fn encode_image(&self, pixel_values: &Tensor, grid: Grid) -> Result<Tensor> {
        self.visual
            .encode_image(pixel_values, grid, ForwardMode::Inference)
    }

    /// Encodes several images at once; the embeddings of all images concatenated.
    pub fn encode_images(
        &self,
        pixel_values: &Tensor,
        grids: &[Grid],
        mode: ForwardMode,
    ) -> Result<Tensor> {
        self.visual.forward(pixel_values, grids, mode)
    }

    /// `get_rope_index` for one sequence.
    pub fn rope_index(
        &self,
        ids: &[u32],
        mask: Option<&[u32]>,
        grids: &[Grid],
    ) -> Result<RopeIndex> {
        rope::get_rope_index(ids, mask, grids, &self.config)
    }

    /// `(3, 1, L)` position ids for one sequence.
    pub fn position_ids(&self, ids: &[u32], grids: &[Grid]) -> Result<(Tensor, i64)> {
        let r = self.rope_index(ids, None, grids)?;
        Ok((
            rope::batch_position_ids(std::slice::from_ref(&r), self.device())?,
            r.rope_delta,
        ))
    }

    /// Token embeddings with the k-th image token replaced by the k-th row of `image_embeds`
    /// (HF `masked_scatter`; differentiable).
    pub fn splice(&self, input_ids: &Tensor, image_embeds: Option<&Tensor>) -> Result<Tensor> {
        let (b, l) = input_ids.dims2().context("input_ids must be [B, L]")?;
        let input_ids = &input_ids.to_dtype(DType::U32)?;
        let ids: Vec<u32> = input_ids.flatten_all()?.to_vec1()?;
        let text = self.model.embed(input_ids)?;
        let n_img = ids
            .iter()
            .filter(|&&t| t == self.config.image_token_id)
            .count();
        let rows = image_embeds.map(|e| e.dim(0)).transpose()?.unwrap_or(0);
        if n_img != rows {
            bail!("input_ids has {n_img} image tokens but {rows} image embeddings were given");
        }
        let Some(img) = image_embeds else {
            return Ok(text);
        };
        if n_img == 0 {
            return Ok(text);
        }
        let h = self.config.text.hidden_size;
        let img = img.to_dtype(text.dtype())?;
        let all = Tensor::cat(&[&text.reshape((b * l, h))?, &img], 0)?;
        let mut k = 0u32;
        let idx: Vec<u32> = ids
            .iter()
            .enumerate()
            .map(|(i, &t)| {
                if t == self.config.image_token_id {
                    k += 1;
                    (b * l) as u32 + k - 1
                } else {
                    i as u32
                }
            })
            .collect();
        let idx = Tensor::from_vec(idx, b * l, self.device())?;
        Ok(all.index_select(&idx, 0)?.reshape((b, l, h))?)
    }

    /// Final-norm hidden states `[B, L, hidden]` of a forward without cache.
    pub fn forward_hidden(&self, inp: &ForwardInput, mode: ForwardMode) -> Result<Tensor> {
        let x = self.splice(inp.input_ids, inp.image_embeds)?;
        let tables = self
            .mrope
            .tables_from_tensor(inp.position_ids, self.dtype())?;
        self.model
            .forward(&x, &tables, inp.attention_mask, None, None, mode)
    }

    /// [`Qwen25VL::forward_hidden`] with attention restricted to `spans` (e.g. a packed batch:
    /// several sequences back to back in one row, see [`AttnSpans::packed`]). The
    /// input's `attention_mask` must be `None`.
    pub fn forward_hidden_spans(
        &self,
        inp: &ForwardInput,
        spans: &AttnSpans,
        mode: ForwardMode,
    ) -> Result<Tensor> {
        let x = self.splice(inp.input_ids, inp.image_embeds)?;
        let tables = self
            .mrope
            .tables_from_tensor(inp.position_ids, self.dtype())?;
        self.model
            .forward(&x, &tables, inp.attention_mask, Some(spans), None, mode)
    }

    /// Logits `[B, L, vocab]` of a forward without cache.
    pub fn forward(&self, inp: &ForwardInput, mode: ForwardMode) -> Result<Tensor> {
        let h = self.forward_hidden(inp, mode)?;
        Ok(ops::linear(&self.lm_head, &h)?)
    }

    /// Runs new positions through the decoder with a KV cache (inference). `embeds` `[1, L, hidden]`,
    /// `pos[axis]` the positions of the new tokens. Returns the logits of the last position `[vocab]`.
    pub fn forward_cached(
        &self,
        embeds: &Tensor,
        pos: [&[i64]; 3],
        cache: &mut KvCache,
    ) -> Result<Tensor> {
        let tables = self.mrope.tables(&[pos], self.dtype(), self.device())?;
        let h = self.model.forward(
            embeds,
            &tables,
            None,
            None,
            Some(cache),
            ForwardMode::Inference,
        )?;
        let l = h.dim(1)?;
        let last = h.narrow(1, l - 1, 1)?.squeeze(1)?;
        // One row over the whole vocabulary: a memory-bound product, split over the threads
        // by column blocks on CPU f32.
        let logits = crate::kernels::linear_residual(
            &self.lm_head,
            &last,
            None,
            ForwardMode::Inference,
            || self.lm_head.forward(&last),
        )?;
        Ok(logits.squeeze(0)?)
    }

    /// Logits `[vocab]` from hidden states of one position.
    pub fn logits(&self, hidden: &Tensor) -> Result<Tensor> {
        Ok(ops::linear(&self.lm_head, hidden)?)
    }
}
