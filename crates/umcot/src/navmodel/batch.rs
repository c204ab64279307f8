//! Batches of encoded sequences for [`NavModel::gathered_logits`]: right-padded rows or one
//! packed row with block-diagonal attention.

use anyhow::{Context, Result};
use candle_core::Tensor;
use qwen25vl::attention::AttnSpans;
use qwen25vl::Grid;

use super::NavModel;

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
