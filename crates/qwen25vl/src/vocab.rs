//! Vocabulary extension by given tokens, and the extended `embed_tokens` / `lm_head` matrices
//! whose new rows are the only trainable part.
//!
//! [`extend_tokenizer`] adds a list of special tokens (a method's own vocabulary, e.g.
//! FantasyVLN's action, gating and VAR tokens, which `umcot::vocab` owns) at consecutive ids
//! starting at `len(tokenizer)`; [`ExtendedVocab::extend`] grows the model's token matrices to
//! match, the new rows initialised to the mean of the old ones.

use anyhow::{bail, Context};
use candle_core::{DType, Result, Tensor, Var, D};

use crate::tokenizer::QwenTokenizer;

/// The outcome of [`extend_tokenizer`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VocabExtension {
    /// First id of the added range (`len(tokenizer)` before extension).
    pub first_new_id: usize,
    /// Number of ids of the extended tokenizer (`first_new_id + tokens.len()` for a fresh
    /// tokenizer).
    pub tokenizer_len: usize,
}

impl VocabExtension {
    /// Rows the embedding matrices need: `max(old_rows, tokenizer_len)`.
    pub fn embedding_rows(&self, old_rows: usize) -> usize {
        old_rows.max(self.tokenizer_len)
    }
}

/// Adds `tokens` to `tok` as special tokens (idempotent: already present tokens keep their
/// ids) and checks that they form one contiguous id range, in the order given.
pub fn extend_tokenizer(
    tok: &mut QwenTokenizer,
    tokens: &[String],
) -> anyhow::Result<VocabExtension> {
    if tokens.is_empty() {
        bail!("no tokens to add");
    }
    let before = tok.vocab_size();
    let ids = tok.add_special_tokens(tokens)?;
    let first = ids[0] as usize;
    for (k, (&id, name)) in ids.iter().zip(tokens).enumerate() {
        if id as usize != first + k {
            bail!(
                "added token {name} got id {id}, expected {} (ids must be contiguous)",
                first + k
            );
        }
    }
    if first != before && first + tokens.len() > before {
        bail!("the added tokens are partly present: first id {first}, tokenizer had {before} ids");
    }
    Ok(VocabExtension {
        first_new_id: first,
        tokenizer_len: tok.vocab_size(),
    })
}

/// A `[rows, hidden]` token matrix (`embed_tokens` or `lm_head`) split into frozen base rows
/// `[0, n_base)` and trainable rows `[n_base, rows)` held in a [`Var`], so gradients reach only
/// the new token rows.
#[derive(Debug, Clone)]
pub struct TokenRows {
    /// Frozen rows `[n_base, hidden]`.
    pub base: Tensor,
    /// Trainable rows `[rows - n_base, hidden]` (f32), or `None` when nothing was added.
    pub extra: Option<Var>,
}

impl TokenRows {
    /// Wraps a plain frozen matrix.
    pub fn frozen(weight: Tensor) -> Self {
        Self {
            base: weight,
            extra: None,
        }
    }

    /// Splits `weight [old_rows, hidden]` at `first_new_id` and grows it to `new_rows`: rows
    /// `[first_new_id, new_rows)` become trainable and are initialised to the mean of the rows
    /// `[0, first_new_id)` (the tokens the tokenizer had before extension), computed in f32.
    pub fn extend(weight: &Tensor, first_new_id: usize, new_rows: usize) -> anyhow::Result<Self> {
        let (old_rows, hidden) = weight.dims2().context("token matrix must be 2-D")?;
        if first_new_id == 0 || first_new_id > old_rows {
            bail!("first new token id {first_new_id} outside the matrix of {old_rows} rows");
        }
        if new_rows <= first_new_id {
            bail!("new row count {new_rows} must exceed the first new id {first_new_id}");
        }
        let base = weight.narrow(0, 0, first_new_id)?;
        let mean = base.to_dtype(DType::F32)?.mean_keepdim(0)?;
        let extra = mean
            .broadcast_as((new_rows - first_new_id, hidden))?
            .contiguous()?;
        Ok(Self {
            base,
            extra: Some(Var::from_tensor(&extra)?),
        })
    }

    /// Splits a full matrix at `n_base` with the rows from `n_base` on trainable (for loading a
    /// saved extended matrix).
    pub fn split(weight: &Tensor, n_base: usize) -> anyhow::Result<Self> {
        let (rows, _) = weight.dims2().context("token matrix must be 2-D")?;
        if n_base == 0 || n_base >= rows {
            bail!("split point {n_base} outside 1..{rows}");
        }
        let base = weight.narrow(0, 0, n_base)?;
        let extra = weight
            .narrow(0, n_base, rows - n_base)?
            .to_dtype(DType::F32)?;
        Ok(Self {
            base,
            extra: Some(Var::from_tensor(&extra)?),
        })
    }

    /// Number of frozen rows.
    pub fn n_base(&self) -> usize {
        self.base.dim(0).unwrap_or(0)
    }

    /// Total rows.
    pub fn rows(&self) -> usize {
        self.n_base()
            + self
                .extra
                .as_ref()
                .map(|v| v.as_tensor().dim(0).unwrap_or(0))
                .unwrap_or(0)
    }

    /// Hidden size.
    pub fn hidden(&self) -> usize {
        self.base.dim(1).unwrap_or(0)
    }

    /// The full matrix `[rows, hidden]` in the base dtype (a concatenation; differentiable).
    pub fn weight(&self) -> Result<Tensor> {
        match &self.extra {
            None => Ok(self.base.clone()),
            Some(v) => Tensor::cat(
                &[&self.base, &v.as_tensor().to_dtype(self.base.dtype())?],
                0,
            ),
        }
    }

    /// Embedding lookup of `ids` (u32, any shape) → `[..., hidden]`, without materialising the
    /// full matrix: base and new rows are gathered separately and selected per id.
    pub fn embed(&self, ids: &Tensor) -> Result<Tensor> {
        let extra = match &self.extra {
            None => {
                return self
                    .base
                    .embedding(&ids.flatten_all()?)?
                    .reshape(out_shape(ids, self.hidden()))
            }
            Some(v) => v.as_tensor().to_dtype(self.base.dtype())?,
        };
        let n_base = self.n_base() as u32;
        let n_extra = extra.dim(0)? as u32;
        let flat = ids.flatten_all()?.to_dtype(DType::U32)?;
        let host: Vec<u32> = flat.to_vec1()?;
        if let Some(&bad) = host.iter().find(|&&i| i >= n_base + n_extra) {
            candle_core::bail!("token id {bad} out of range for {} rows", n_base + n_extra);
        }
        let dev = self.base.device();
        let is_new: Vec<u8> = host.iter().map(|&i| u8::from(i >= n_base)).collect();
        let out = if is_new.iter().all(|&b| b == 0) {
            self.base.embedding(&flat)?
        } else {
            let base_ids: Vec<u32> = host.iter().map(|&i| i.min(n_base - 1)).collect();
            let new_ids: Vec<u32> = host.iter().map(|&i| i.saturating_sub(n_base)).collect();
            let n = host.len();
            let eb = self.base.embedding(&Tensor::from_vec(base_ids, n, dev)?)?;
            let en = extra.embedding(&Tensor::from_vec(new_ids, n, dev)?)?;
            let mask = Tensor::from_vec(is_new, (n, 1), dev)?.broadcast_as(eb.shape())?;
            mask.where_cond(&en, &eb)?
        };
        out.reshape(out_shape(ids, self.hidden()))
    }

    /// Output projection `x [..., hidden] → [..., rows]` (as `lm_head`): `x W^T` computed as
    /// the concatenation of the base and new-row products (differentiable w.r.t. the new rows).
    pub fn project(&self, x: &Tensor) -> Result<Tensor> {
        let yb = x.broadcast_matmul(&self.base.t()?)?;
        match &self.extra {
            None => Ok(yb),
            Some(v) => {
                let w = v.as_tensor().to_dtype(x.dtype())?;
                let yn = x.broadcast_matmul(&w.t()?)?;
                Tensor::cat(&[&yb, &yn], D::Minus1)
            }
        }
    }

    /// Folds the trainable rows into one frozen matrix (for serving).
    pub fn freeze(&mut self) -> Result<()> {
        self.base = self.weight()?;
        self.extra = None;
        Ok(())
    }
}

fn out_shape(ids: &Tensor, hidden: usize) -> Vec<usize> {
    let mut s = ids.dims().to_vec();
    s.push(hidden);
    s
}

/// The extended token matrices of a model: `embed_tokens` and, when untied, `lm_head`.
#[derive(Debug, Clone)]
pub struct ExtendedVocab {
    /// `model.embed_tokens` split into frozen and new rows.
    pub embed_tokens: TokenRows,
    /// `lm_head` split likewise (`None` when tied to `embed_tokens`).
    pub lm_head: Option<TokenRows>,
}

impl ExtendedVocab {
    /// Grows `model`'s `embed_tokens` and `lm_head` for a tokenizer extended by `ext`: rows
    /// `[ext.first_new_id, rows)` become trainable, initialised to the mean of the rows before
    /// `first_new_id`, and the model gets the concatenated matrices.
    pub fn extend(
        model: &mut crate::model::Qwen25VL,
        ext: &VocabExtension,
    ) -> anyhow::Result<Self> {
        let old = model.embed_tokens().dim(0)?;
        let rows = ext.embedding_rows(old);
        let embed_tokens = TokenRows::extend(model.embed_tokens(), ext.first_new_id, rows)
            .context("embed_tokens")?;
        let lm_head = if model.is_tied() {
            None
        } else {
            let w = model.lm_head().weight.clone();
            if model.lm_head().adapter.is_some() {
                bail!("extend the vocabulary before attaching a LoRA adapter to lm_head");
            }
            Some(TokenRows::extend(&w, ext.first_new_id, rows).context("lm_head")?)
        };
        let v = Self {
            embed_tokens,
            lm_head,
        };
        v.install(model)?;
        Ok(v)
    }

    /// Writes the current matrices into the model. Call after every optimiser step (the model
    /// holds a concatenated copy; gradients flow through it to the new-row `Var`s).
    pub fn install(&self, model: &mut crate::model::Qwen25VL) -> anyhow::Result<()> {
        model.set_embed_tokens(self.embed_tokens.weight()?)?;
        if let Some(lm) = &self.lm_head {
            if model.is_tied() {
                bail!("the model ties lm_head to embed_tokens but an untied lm_head was extended");
            }
            model.lm_head_mut().weight = lm.weight()?;
        }
        Ok(())
    }

    /// The rows as a [`crate::peft::TokenRowsRef`] for saving with an adapter.
    pub fn rows_ref(&self) -> crate::peft::TokenRowsRef<'_> {
        crate::peft::TokenRowsRef {
            embed_tokens: Some(&self.embed_tokens),
            lm_head: self.lm_head.as_ref(),
        }
    }
}
