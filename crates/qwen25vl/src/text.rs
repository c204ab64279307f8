//! The Qwen2 decoder with GQA and M-RoPE (`Qwen2_5_VLTextModel`, checkpoint prefix `model.`),
//! with a per-layer KV cache for incremental decoding (`kv_cache`).

use crate::attention::{self, AttnSpans};
use crate::config::TextConfig;
pub use crate::kv_cache::KvCache;
use crate::lora::{linear, LoraLinear};
use crate::ops::{self, ForwardMode};
use crate::rope::RopeTables;
use anyhow::{bail, Result};
use candle_core::{DType, Tensor};
use candle_nn::VarBuilder;

/// Query rows per chunk of the chunked causal attention of long inference prompts (used when
/// the prompt has at least twice as many positions).
pub const CAUSAL_CHUNK: usize = 256;

/// Self-attention of one decoder layer (`model.layers.{i}.self_attn`).
#[derive(Debug, Clone)]
pub struct Attention {
    /// `q_proj` (bias).
    pub q_proj: LoraLinear,
    /// `k_proj` (bias).
    pub k_proj: LoraLinear,
    /// `v_proj` (bias).
    pub v_proj: LoraLinear,
    /// `o_proj` (no bias).
    pub o_proj: LoraLinear,
    num_heads: usize,
    num_kv_heads: usize,
    head_dim: usize,
}

/// SwiGLU MLP without bias (`model.layers.{i}.mlp`).
#[derive(Debug, Clone)]
pub struct Mlp {
    /// `gate_proj`.
    pub gate_proj: LoraLinear,
    /// `up_proj`.
    pub up_proj: LoraLinear,
    /// `down_proj`.
    pub down_proj: LoraLinear,
}

/// One decoder layer.
#[derive(Debug, Clone)]
pub struct DecoderLayer {
    /// `input_layernorm.weight`.
    pub input_layernorm: Tensor,
    /// `post_attention_layernorm.weight`.
    pub post_attention_layernorm: Tensor,
    /// `self_attn`.
    pub self_attn: Attention,
    /// `mlp`.
    pub mlp: Mlp,
}

/// The decoder stack.
#[derive(Debug, Clone)]
pub struct TextModel {
    /// `embed_tokens.weight` `[vocab, hidden]`.
    pub embed_tokens: Tensor,
    /// `layers.{i}`.
    pub layers: Vec<DecoderLayer>,
    /// `norm.weight`.
    pub norm: Tensor,
    cfg: TextConfig,
}

impl TextModel {
    /// Loads the decoder from `vb` at the checkpoint's `model` prefix (`embed_tokens`,
    /// `layers.{i}.*`, `norm`).
    pub fn load(vb: &VarBuilder, cfg: &TextConfig) -> Result<Self> {
        let h = cfg.hidden_size;
        let hd = cfg.head_dim();
        let (nh, nkv, inter) = (
            cfg.num_attention_heads,
            cfg.num_key_value_heads,
            cfg.intermediate_size,
        );
        let embed_tokens = vb.pp("embed_tokens").get((cfg.vocab_size, h), "weight")?;
        let mut layers = Vec::with_capacity(cfg.num_hidden_layers);
        for i in 0..cfg.num_hidden_layers {
            let l = vb.pp("layers").pp(i);
            let (attn, mlp) = (l.pp("self_attn"), l.pp("mlp"));
            layers.push(DecoderLayer {
                input_layernorm: l.pp("input_layernorm").get(h, "weight")?,
                post_attention_layernorm: l.pp("post_attention_layernorm").get(h, "weight")?,
                self_attn: Attention {
                    q_proj: linear(&attn.pp("q_proj"), nh * hd, h, true)?,
                    k_proj: linear(&attn.pp("k_proj"), nkv * hd, h, true)?,
                    v_proj: linear(&attn.pp("v_proj"), nkv * hd, h, true)?,
                    o_proj: linear(&attn.pp("o_proj"), h, nh * hd, false)?,
                    num_heads: nh,
                    num_kv_heads: nkv,
                    head_dim: hd,
                },
                mlp: Mlp {
                    gate_proj: linear(&mlp.pp("gate_proj"), inter, h, false)?,
                    up_proj: linear(&mlp.pp("up_proj"), inter, h, false)?,
                    down_proj: linear(&mlp.pp("down_proj"), h, inter, false)?,
                },
            });
        }
        let norm = vb.pp("norm").get(h, "weight")?;
        Ok(Self {
            embed_tokens,
            layers,
            norm,
            cfg: cfg.clone(),
        })
    }

    /// The decoder's config.
    pub fn config(&self) -> &TextConfig {
        &self.cfg
    }

    /// All linear layers with hub key paths (`model.layers.0.self_attn.q_proj`, ...).
    pub fn linears_mut(&mut self) -> Vec<(String, &mut LoraLinear)> {
        let mut v: Vec<(String, &mut LoraLinear)> = Vec::new();
        for (i, l) in self.layers.iter_mut().enumerate() {
            let p = format!("model.layers.{i}");
            v.push((format!("{p}.self_attn.q_proj"), &mut l.self_attn.q_proj));
            v.push((format!("{p}.self_attn.k_proj"), &mut l.self_attn.k_proj));
            v.push((format!("{p}.self_attn.v_proj"), &mut l.self_attn.v_proj));
            v.push((format!("{p}.self_attn.o_proj"), &mut l.self_attn.o_proj));
            v.push((format!("{p}.mlp.gate_proj"), &mut l.mlp.gate_proj));
            v.push((format!("{p}.mlp.up_proj"), &mut l.mlp.up_proj));
            v.push((format!("{p}.mlp.down_proj"), &mut l.mlp.down_proj));
        }
        v
    }

    /// Token embeddings `[B, L, hidden]` of `input_ids` `[B, L]` (differentiable w.r.t. the table).
    pub fn embed(&self, input_ids: &Tensor) -> Result<Tensor> {
        let (b, l) = input_ids.dims2()?;
        let flat = input_ids.flatten_all()?;
        Ok(self
            .embed_tokens
            .index_select(&flat, 0)?
            .reshape((b, l, self.cfg.hidden_size))?)
    }

    /// Runs the decoder on `x` `[B, L, hidden]`; returns the final-norm hidden states.
    /// `pad_mask` `[B, Lk]` (1 keep, 0 padding, over cached + new positions) is optional.
    /// `spans` replaces the causal mask by explicit key ranges per query (packed batches; no
    /// padding mask or cache with it). A `cache` appends keys/values (inference only).
    ///
    /// Training on CPU f32 runs the fused attention ([`attention::attention`]), which never
    /// materialises the score matrix; so does every forward given `spans`.
    pub fn forward(
        &self,
        x: &Tensor,
        rope: &RopeTables,
        pad_mask: Option<&Tensor>,
        spans: Option<&AttnSpans>,
        mut cache: Option<&mut KvCache>,
        mode: ForwardMode,
    ) -> Result<Tensor> {
        if cache.is_some() && mode == ForwardMode::Differentiable {
            bail!("the KV cache is inference-only; use ForwardMode::Inference with a cache");
        }
        let (b, l, _) = x.dims3()?;
        if spans.is_some() && (pad_mask.is_some() || cache.is_some()) {
            bail!("attention spans cannot be combined with a padding mask or a KV cache");
        }
        let fusable = pad_mask.is_none()
            && x.device().is_cpu()
            && x.dtype() == DType::F32
            && !crate::runtime::composed_attention_forced();
        let fused_causal = mode == ForwardMode::Differentiable && cache.is_none() && fusable;
        // Inference without padding (prefill and decode, with or without a cache): the fused
        // op over causal spans after the cached keys, no mask or score matrix materialised.
        let fused_cached = mode == ForwardMode::Inference && fusable;
        let causal;
        let spans = match spans {
            Some(s) => Some(s),
            None if fused_causal => {
                causal = AttnSpans::causal(b, l, 0);
                Some(&causal)
            }
            None => None,
        };
        if let Some(s) = spans {
            let mut h = x.clone();
            for layer in &self.layers {
                h = layer.forward_spans(&h, rope, s, self.cfg.rms_norm_eps, mode)?;
            }
            return ops::rms_norm(&h, &self.norm, self.cfg.rms_norm_eps, mode).map_err(Into::into);
        }
        let past = cache.as_ref().map(|c| c.len()).unwrap_or(0);
        // Long causal prompts without padding: attention in query chunks that skip the masked
        // upper triangle (inference only; same numbers, about half the attention work).
        let chunk = (mode == ForwardMode::Inference
            && pad_mask.is_none()
            && !fused_cached
            && l >= 2 * CAUSAL_CHUNK)
            .then_some(CAUSAL_CHUNK);
        let causal_spans = fused_cached.then(|| AttnSpans::causal(b, l, past));
        let mut mask = if l > 1 && chunk.is_none() && causal_spans.is_none() {
            Some(ops::causal_mask(
                l,
                past,
                ops::upcast(x.dtype()),
                x.device(),
            )?)
        } else {
            None
        };
        if let Some(pm) = pad_mask {
            let pm = pm.to_dtype(ops::upcast(x.dtype()))?;
            let (pb, pk) = pm.dims2()?;
            if pb != b || pk != past + l {
                bail!(
                    "padding mask has shape {:?}, expected ({b}, {})",
                    pm.dims(),
                    past + l
                );
            }
            // 0 -> -inf, 1 -> 0 ; shape (B, 1, Lk)
            let add = ((pm - 1.0)? * 1e30)?
                .clamp(f32::MIN as f64, 0.0)?
                .reshape((b, 1, pk))?;
            mask = Some(match mask {
                Some(m) => m.unsqueeze(0)?.broadcast_add(&add)?,
                None => add.broadcast_as((b, l, pk))?.contiguous()?,
            });
        }
        let mut h = x.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            h = layer.forward(
                &h,
                rope,
                LayerMask {
                    mask: mask.as_ref(),
                    chunk,
                    spans: causal_spans.as_ref(),
                },
                i,
                cache.as_deref_mut(),
                self.cfg.rms_norm_eps,
                mode,
            )?;
        }
        if let Some(c) = cache {
            c.len = past + l;
        }
        ops::rms_norm(&h, &self.norm, self.cfg.rms_norm_eps, mode).map_err(Into::into)
    }
}

/// How a layer's attention (with or without a cache) restricts its keys: an additive `mask`,
/// query chunks of a causal prompt (`chunk`), or causal `spans` for the fused op (which then
/// replace both).
#[derive(Clone, Copy)]
struct LayerMask<'a> {
    mask: Option<&'a Tensor>,
    chunk: Option<usize>,
    spans: Option<&'a AttnSpans>,
}

impl DecoderLayer {
    /// The layer with attention restricted to `spans` (no cache).
    fn forward_spans(
        &self,
        x: &Tensor,
        rope: &RopeTables,
        spans: &AttnSpans,
        eps: f64,
        mode: ForwardMode,
    ) -> Result<Tensor> {
        let n = ops::rms_norm(x, &self.input_layernorm, eps, mode)?;
        let x = self.self_attn.forward_spans(&n, x, rope, spans, mode)?;
        self.mlp_residual(&x, eps, mode)
    }

    fn mlp_residual(&self, x: &Tensor, eps: f64, mode: ForwardMode) -> Result<Tensor> {
        let n = ops::rms_norm(x, &self.post_attention_layernorm, eps, mode)?;
        let gu = ops::swiglu(&self.mlp.gate_proj, &self.mlp.up_proj, &n, mode, |l| {
            lin(l, &n, None, mode)
        })?;
        lin(&self.mlp.down_proj, &gu, Some(x), mode)
    }

    #[allow(clippy::too_many_arguments)]
    fn forward(
        &self,
        x: &Tensor,
        rope: &RopeTables,
        mask: LayerMask,
        idx: usize,
        cache: Option<&mut KvCache>,
        eps: f64,
        mode: ForwardMode,
    ) -> Result<Tensor> {
        let n = ops::rms_norm(x, &self.input_layernorm, eps, mode)?;
        let x = self
            .self_attn
            .forward(&n, x, rope, mask, idx, cache, mode)?;
        self.mlp_residual(&x, eps, mode)
    }
}

/// `residual + l(x)` (or `l(x)`): the bias and residual fused into the product in inference
/// on CPU f32 ([`crate::kernels::linear_infer`]), [`ops::linear_in`] elsewhere.
fn lin(l: &LoraLinear, x: &Tensor, residual: Option<&Tensor>, mode: ForwardMode) -> Result<Tensor> {
    Ok(crate::kernels::linear_residual(
        l,
        x,
        residual,
        mode,
        || ops::linear_in(l, x, mode),
    )?)
}

impl Attention {
    /// `q`, `k`, `v` `(b, heads, l, hd)` with the rotary embedding applied to `q` and `k`.
    fn project(
        &self,
        x: &Tensor,
        rope: &RopeTables,
        mode: ForwardMode,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let (b, l, _) = x.dims3()?;
        let (nh, nkv, hd) = (self.num_heads, self.num_kv_heads, self.head_dim);
        if mode == ForwardMode::Inference && crate::fused::enabled(x) {
            if let Some(qkv) = self.project_infer(x, rope)? {
                return Ok(qkv);
            }
        }
        if crate::fused::enabled(x) {
            // One node each: the projection, then rotation and transpose to (b, heads, l, hd)
            // (in inference too: no temporaries for the rotation's halves).
            let q = lin(&self.q_proj, x, None, mode)?;
            let k = lin(&self.k_proj, x, None, mode)?;
            let v = lin(&self.v_proj, x, None, mode)?;
            return Ok((
                crate::fused::rope_heads(&q, nh, &rope.cos, &rope.sin)?,
                crate::fused::rope_heads(&k, nkv, &rope.cos, &rope.sin)?,
                crate::fused::split_heads(&v, nkv)?,
            ));
        }
        let q = ops::linear(&self.q_proj, x)?
            .reshape((b, l, nh, hd))?
            .transpose(1, 2)?
            .contiguous()?;
        let k = ops::linear(&self.k_proj, x)?
            .reshape((b, l, nkv, hd))?
            .transpose(1, 2)?
            .contiguous()?;
        let v = ops::linear(&self.v_proj, x)?
            .reshape((b, l, nkv, hd))?
            .transpose(1, 2)?;
        let (q, k) = match mode {
            ForwardMode::Inference => (
                candle_nn::rotary_emb::rope(&q, &rope.cos_half, &rope.sin_half)?,
                candle_nn::rotary_emb::rope(&k, &rope.cos_half, &rope.sin_half)?,
            ),
            ForwardMode::Differentiable => {
                let cos = rope.cos.unsqueeze(1)?;
                let sin = rope.sin.unsqueeze(1)?;
                (
                    ops::apply_rotary(&q, &cos, &sin)?,
                    ops::apply_rotary(&k, &cos, &sin)?,
                )
            }
        };
        Ok((q, k, v))
    }

    /// [`Attention::project`] in inference on CPU f32: each product written without its
    /// bias, which the pass to rotated heads adds (no bias-filled destinations, no zeroed head
    /// buffers, no copies of the rotary tables). `None` where the products do not apply.
    fn project_infer(
        &self,
        x: &Tensor,
        rope: &RopeTables,
    ) -> Result<Option<(Tensor, Tensor, Tensor)>> {
        use crate::kernels::{heads_infer, linear_infer_unbiased};
        let (nh, nkv) = (self.num_heads, self.num_kv_heads);
        let rot = Some((&rope.cos, &rope.sin));
        let part = |l: &LoraLinear,
                    heads: usize,
                    rot: Option<(&Tensor, &Tensor)>|
         -> Result<Option<Tensor>> {
            Ok(match linear_infer_unbiased(l, x)? {
                Some(y) => Some(heads_infer(&y, l.bias.as_ref(), heads, rot)?),
                None => None,
            })
        };
        let (Some(q), Some(k), Some(v)) = (
            part(&self.q_proj, nh, rot)?,
            part(&self.k_proj, nkv, rot)?,
            part(&self.v_proj, nkv, None)?,
        ) else {
            return Ok(None);
        };
        Ok(Some((q, k, v)))
    }

    /// `residual` plus the attention restricted to `spans`, through the fused op where the
    /// device allows.
    fn forward_spans(
        &self,
        x: &Tensor,
        residual: &Tensor,
        rope: &RopeTables,
        spans: &AttnSpans,
        mode: ForwardMode,
    ) -> Result<Tensor> {
        let (q, k, v) = self.project(x, rope, mode)?;
        let scale = 1.0 / (self.head_dim as f64).sqrt();
        let o = attention::attention_merged(&q, &k, &v, spans, scale)?;
        lin(&self.o_proj, &o, Some(residual), mode)
    }

    /// Causal attention of `q` `(b, nh, l, hd)` over `k`, `v` `(b, nkv, past + l, hd)` in query
    /// chunks of `chunk` rows; each chunk only sees the keys up to its last position.
    #[allow(clippy::too_many_arguments)]
    fn chunked_causal(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        chunk: usize,
        scale: f64,
        dtype: DType,
    ) -> Result<Tensor> {
        let (b, nh, l, hd) = q.dims4()?;
        let nkv = self.num_kv_heads;
        let rep = nh / nkv;
        let past = k.dim(2)? - l;
        let up = ops::upcast(dtype);
        let q5 = q.reshape((b, nkv, rep, l, hd))?;
        let mut outs = Vec::with_capacity(l.div_ceil(chunk));
        let mut s = 0;
        while s < l {
            let n = chunk.min(l - s);
            let keys = past + s + n;
            let qc = q5
                .narrow(3, s, n)?
                .contiguous()?
                .reshape((b, nkv, rep * n, hd))?;
            let kc = k.narrow(2, 0, keys)?;
            let vc = v.narrow(2, 0, keys)?;
            let att = (qc.matmul(&kc.t()?)? * scale)?.to_dtype(up)?;
            let m = ops::causal_mask(n, past + s, up, q.device())?.reshape((1, 1, 1, n, keys))?;
            let att = att
                .reshape((b, nkv, rep, n, keys))?
                .broadcast_add(&m)?
                .reshape((b, nkv, rep * n, keys))?;
            let att = ops::softmax_last(&att, ForwardMode::Inference)?.to_dtype(dtype)?;
            outs.push(att.matmul(&vc)?.reshape((b, nkv, rep, n, hd))?);
            s += n;
        }
        Ok(Tensor::cat(&outs, 3)?.reshape((b, nh, l, hd))?)
    }

    /// `residual` plus the attention of `x` (after the cached keys, if any).
    #[allow(clippy::too_many_arguments)]
    fn forward(
        &self,
        x: &Tensor,
        residual: &Tensor,
        rope: &RopeTables,
        mask: LayerMask,
        idx: usize,
        cache: Option<&mut KvCache>,
        mode: ForwardMode,
    ) -> Result<Tensor> {
        let (b, l, _) = x.dims3()?;
        let (nh, nkv, hd) = (self.num_heads, self.num_kv_heads, self.head_dim);
        let (q, k, v) = self.project(x, rope, mode)?;
        let (k, v) = match cache {
            Some(c) => c.append(idx, &k, &v)?,
            None => (k, v.contiguous()?),
        };
        if let Some(spans) = mask.spans {
            let scale = 1.0 / (hd as f64).sqrt();
            // The inference op has no backward: a differentiable forward keeps the training op.
            let o = match mode {
                ForwardMode::Inference => {
                    attention::attention_merged_infer(&q, &k, &v, spans, scale)?
                }
                _ => attention::attention_merged(&q, &k, &v, spans, scale)?,
            };
            return lin(&self.o_proj, &o, Some(residual), mode);
        }
        let (mask, chunk) = (mask.mask, mask.chunk);
        let lk = k.dim(2)?;
        let rep = nh / nkv;
        if let Some(c) = chunk {
            let o = self.chunked_causal(&q, &k, &v, c, 1.0 / (hd as f64).sqrt(), x.dtype())?;
            let o = o.transpose(1, 2)?.reshape((b, l, nh * hd))?;
            return Ok((residual + ops::linear(&self.o_proj, &o)?)?);
        }
        // GQA without repeat_kv: fold the query heads of one kv group into the row dimension.
        let qg = q.reshape((b, nkv, rep * l, hd))?;
        let scale = 1.0 / (hd as f64).sqrt();
        let att = (qg.matmul(&k.t()?)? * scale)?;
        let att = att.to_dtype(ops::upcast(x.dtype()))?;
        let att = match mask {
            Some(m) => {
                let m = if m.rank() == 2 {
                    m.reshape((1, 1, 1, l, lk))?
                } else {
                    m.reshape((b, 1, 1, l, lk))?
                };
                att.reshape((b, nkv, rep, l, lk))?
                    .broadcast_add(&m)?
                    .reshape((b, nkv, rep * l, lk))?
            }
            None => att,
        };
        let att = ops::softmax_last(&att, mode)?.to_dtype(x.dtype())?;
        let o = att.matmul(&v)?; // (b, nkv, rep*l, hd)
        let o = o
            .reshape((b, nh, l, hd))?
            .transpose(1, 2)?
            .reshape((b, l, nh * hd))?;
        Ok((residual + ops::linear_in(&self.o_proj, &o, mode)?)?)
    }
}
