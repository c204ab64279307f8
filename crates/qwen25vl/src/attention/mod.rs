//! Fused scaled-dot-product attention for CPU f32, forward and backward, that never
//! materialises the `L x Lk` score matrix.
//!
//! Which keys a query row sees is given by [`AttnSpans`]: two half-open key ranges per query
//! position. That covers the causal mask (with a cached past), right padding, packed batches
//! (block-diagonal causal: one sample's tokens see only that sample's earlier tokens) and the
//! vision tower's window attention. The forward keeps the log-sum-exp of every row, and the
//! backward recomputes the probabilities from it (as flash attention does), so the autograd
//! graph holds `O(L * head_dim)` per layer instead of `O(L * Lk)`.
//!
//! Other devices and dtypes use [`attention_composed`]: the same spans turned into an additive
//! mask over candle ops that have a backward (the CUDA build's path until a kernel exists).

mod backward;
mod forward;
mod tile;

#[cfg(test)]
mod tests;

use candle_core::{CpuStorage, DType, Device, Layout, Result, Tensor};
use std::sync::Arc;

/// Key ranges per query position: row `t` of batch item `b` attends to the keys in
/// `[a0, b0) ∪ [a1, b1)` (indices into the key axis, cached past included).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AttnSpans {
    batch: usize,
    rows: usize,
    keys: usize,
    spans: Arc<Vec<[u32; 4]>>,
}

impl AttnSpans {
    /// Spans from explicit ranges, `spans[b * rows + t] = [a0, b0, a1, b1]`; checks that every
    /// range lies inside `0..keys` and is not reversed.
    pub fn new(batch: usize, rows: usize, keys: usize, spans: Vec<[u32; 4]>) -> Result<Self> {
        if spans.len() != batch * rows {
            candle_core::bail!(
                "attention spans: {} entries for {batch} x {rows} query rows",
                spans.len()
            );
        }
        for (i, s) in spans.iter().enumerate() {
            if s[0] > s[1] || s[2] > s[3] || s[1] as usize > keys || s[3] as usize > keys {
                candle_core::bail!("attention spans: row {i} has ranges {s:?} outside 0..{keys}");
            }
        }
        Ok(Self {
            batch,
            rows,
            keys,
            spans: Arc::new(spans),
        })
    }

    /// The causal mask of `rows` new queries after `past` cached keys, the same for every item.
    pub fn causal(batch: usize, rows: usize, past: usize) -> Self {
        let spans = (0..batch)
            .flat_map(|_| (0..rows).map(move |t| [0, 0, 0, (past + t + 1) as u32]))
            .collect();
        Self {
            batch,
            rows,
            keys: past + rows,
            spans: Arc::new(spans),
        }
    }

    /// Block-diagonal causal attention over sequences of `lengths` packed back to back into one
    /// row of `sum(lengths)` positions (batch 1): a token sees its own sequence's earlier tokens.
    pub fn packed(lengths: &[usize]) -> Self {
        Self::blocks(lengths, true)
    }

    /// Non-causal attention inside consecutive windows of `lengths` (the vision tower's
    /// `cu_seqlens`), batch 1.
    pub fn windows(lengths: &[usize]) -> Self {
        Self::blocks(lengths, false)
    }

    /// Consecutive blocks of `lengths` positions (batch 1), each attending within itself:
    /// causally or to the whole block.
    fn blocks(lengths: &[usize], causal: bool) -> Self {
        let total: usize = lengths.iter().sum();
        let mut spans = Vec::with_capacity(total);
        let mut start = 0u32;
        for &n in lengths {
            let end = start + n as u32;
            spans.extend(
                (0..n as u32).map(|t| [0, 0, start, if causal { start + t + 1 } else { end }]),
            );
            start = end;
        }
        Self {
            batch: 1,
            rows: total,
            keys: total,
            spans: Arc::new(spans),
        }
    }

    /// Batch items.
    pub fn batch(&self) -> usize {
        self.batch
    }

    /// Query positions per item.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Key positions per item.
    pub fn keys(&self) -> usize {
        self.keys
    }

    /// The additive mask `(B, rows, keys)` (0 where allowed, -inf elsewhere) for the composed
    /// path.
    pub fn to_mask(&self, dtype: DType, device: &Device) -> Result<Tensor> {
        let (r, k) = (self.rows, self.keys);
        let mut m = vec![f32::NEG_INFINITY; self.batch * r * k];
        for (i, s) in self.spans.iter().enumerate() {
            let row = &mut m[i * k..(i + 1) * k];
            row[s[0] as usize..s[1] as usize].fill(0.0);
            row[s[2] as usize..s[3] as usize].fill(0.0);
        }
        Tensor::from_vec(m, (self.batch, r, k), device)?.to_dtype(dtype)
    }

    fn ranges(&self, b: usize, t: usize) -> [std::ops::Range<usize>; 2] {
        let s = self.spans[b * self.rows + t];
        [s[0] as usize..s[1] as usize, s[2] as usize..s[3] as usize]
    }
}

/// Attention of `q` `(B, H, L, D)` over `k`, `v` `(B, Hkv, Lk, D)` (grouped-query: query head
/// `h` reads kv head `h / (H / Hkv)`), softmax in f32, rows restricted to `spans`. Returns
/// `(B, H, L, D)`. Differentiable on every path; fused on CPU f32.
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    spans: &AttnSpans,
    scale: f64,
) -> Result<Tensor> {
    let d = q.dim(3)?;
    match fused_rows(q, k, v, spans, scale)? {
        // The op's last column carries each row's log-sum-exp for the backward.
        Some(out) => out.narrow(3, 0, d),
        None => attention_composed(q, k, v, spans, scale),
    }
}

/// [`attention`] with the heads merged back into rows: `(B, L, H * D)`, the input of the
/// output projection (one fused node for the merge on CPU f32).
pub fn attention_merged(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    spans: &AttnSpans,
    scale: f64,
) -> Result<Tensor> {
    let (b, h, l, d) = q.dims4()?;
    match fused_rows(q, k, v, spans, scale)? {
        Some(out) if crate::fused::enabled(&out) => crate::fused::merge_heads(&out, d),
        Some(out) => out.narrow(3, 0, d)?.transpose(1, 2)?.reshape((b, l, h * d)),
        None => attention_composed(q, k, v, spans, scale)?
            .transpose(1, 2)?
            .reshape((b, l, h * d)),
    }
}

/// The fused op's output rows `(B, H, L, D + 1)` (output, log-sum-exp), or `None` where the
/// tensors are not CPU f32 (after checking that the shapes fit).
fn fused_rows(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    spans: &AttnSpans,
    scale: f64,
) -> Result<Option<Tensor>> {
    check_shapes(q, k, v, spans)?;
    if !fusable(q, k, v) {
        return Ok(None);
    }
    let op = FusedAttention::new(spans, scale, false);
    Ok(Some(q.contiguous()?.apply_op3(
        &row_blocks(k)?,
        &row_blocks(v)?,
        op,
    )?))
}

/// Whether the fused op takes these tensors: all CPU f32.
fn fusable(q: &Tensor, k: &Tensor, v: &Tensor) -> bool {
    q.device().is_cpu() && [q, k, v].iter().all(|t| t.dtype() == DType::F32)
}

/// [`attention_merged`] for inference: on CPU f32 the fused op writes each tile's rows
/// straight into the merged `(B, L, H * D)` output (no log-sum-exp column, no zeroed output
/// and no separate merge pass); no gradient flows through it. Elsewhere [`attention_merged`].
pub fn attention_merged_infer(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    spans: &AttnSpans,
    scale: f64,
) -> Result<Tensor> {
    if !(crate::fused::enabled(q) && fusable(q, k, v)) {
        return attention_merged(q, k, v, spans, scale);
    }
    // The shape checks of the training op.
    check_shapes(q, k, v, spans)?;
    let op = FusedAttention::new(spans, scale, true);
    q.contiguous()?
        .apply_op3_no_bwd(&row_blocks(k)?, &row_blocks(v)?, &op)
}

/// Checks that `q` `(B, H, L, D)`, `k`, `v` `(B, Hkv, Lk, D)` and `spans` fit together.
fn check_shapes(q: &Tensor, k: &Tensor, v: &Tensor, spans: &AttnSpans) -> Result<()> {
    let (b, h, l, d) = q.dims4()?;
    let (kb, hkv, lk, kd) = k.dims4()?;
    if kb != b || kd != d || v.dims() != k.dims() || hkv == 0 || h % hkv != 0 {
        candle_core::bail!(
            "attention: q {:?}, k {:?}, v {:?} do not fit together",
            q.dims(),
            k.dims(),
            v.dims()
        );
    }
    if spans.batch != b || spans.rows != l || spans.keys != lk {
        candle_core::bail!(
            "attention: spans for ({}, {}, {}) but q has {b} x {l} rows over {lk} keys",
            spans.batch,
            spans.rows,
            spans.keys
        );
    }
    Ok(())
}

/// `t` `(B, Hkv, Lk, D)` as the fused forward reads it: every `(item, head)` block a run of
/// contiguous rows of `D`, the blocks at any stride. A KV cache narrowed to its filled
/// positions already is one, so decoding does not copy the whole cache every step.
fn row_blocks(t: &Tensor) -> Result<Tensor> {
    let (_, _, lk, d) = t.dims4()?;
    let st = t.stride();
    if (st[3] == 1 || d == 1) && (st[2] == d || lk == 1) {
        Ok(t.clone())
    } else {
        t.contiguous()
    }
}

/// The storage of a [`row_blocks`] tensor from its start, with the strides of its item and
/// head axes: block `(bi, h)` starts at `bi * strides[0] + h * strides[1]`.
fn blocks_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<(&'a [f32], [usize; 2])> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!("{what}: expected f32");
    };
    let st = l.stride();
    Ok((&v[l.start_offset()..], [st[0], st[1]]))
}

/// [`attention`] composed of candle ops (the fallback for non-CPU or non-f32 tensors, and the
/// reference of the fused op's tests).
pub fn attention_composed(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    spans: &AttnSpans,
    scale: f64,
) -> Result<Tensor> {
    let (b, h, l, d) = q.dims4()?;
    let (_, hkv, lk, _) = k.dims4()?;
    let rep = h / hkv;
    let up = crate::ops::upcast(q.dtype());
    let qg = q.contiguous()?.reshape((b, hkv, rep * l, d))?;
    let att = (qg.matmul(&k.contiguous()?.t()?)? * scale)?.to_dtype(up)?;
    let mask = spans.to_mask(up, q.device())?.reshape((b, 1, 1, l, lk))?;
    let att = att
        .reshape((b, hkv, rep, l, lk))?
        .broadcast_add(&mask)?
        .reshape((b, hkv, rep * l, lk))?;
    let att = crate::ops::softmax_last(&att, crate::ops::ForwardMode::Differentiable)?
        .to_dtype(q.dtype())?;
    att.matmul(&v.contiguous()?)?.reshape((b, h, l, d))
}

#[derive(Debug, Clone)]
struct FusedAttention {
    spans: AttnSpans,
    scale: f32,
    /// Inference: the output `(B, L, H * D)` with the heads merged, no log-sum-exp column
    /// (so no backward).
    merged: bool,
}

impl FusedAttention {
    fn new(spans: &AttnSpans, scale: f64, merged: bool) -> Self {
        Self {
            spans: spans.clone(),
            scale: scale as f32,
            merged,
        }
    }
}
