//! A perception source's samples with their questions encoded for the model, and the teacher-
//! forced scoring of a batch of them (the training step's loss, the held-out answers).

use anyhow::{ensure, Context, Result};
use candle_core::{Device, Tensor};
use image::RgbImage;
use qwen25vl::Grid;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::questions::{questions, Kind};
use super::{LocateForm, ViewSample};
use crate::navmodel::{build_batch, NavModel, SeqInput};
use crate::train::loss::{masked_ce, Logits};

/// One encoded question: which sample's views, ids, the rows that carry loss and their targets.
pub(super) struct Item {
    pub(super) sample: usize,
    pub(super) kind: Kind,
    pub(super) ids: Vec<u32>,
    pub(super) rows: Vec<usize>,
    pub(super) targets: Vec<u32>,
    /// The target that carries the answer's decision: the first (the view, or "not"), or in an
    /// [`Kind::Act`] answer the first action.
    pub(super) key: usize,
}

/// The samples of a source and their questions, encoded.
pub(super) struct QaSet {
    pub(super) samples: Vec<ViewSample>,
    pub(super) items: Vec<Item>,
    pub(super) grids: Vec<Grid>,
}

pub(super) fn qa_set(
    nav: &NavModel,
    samples: Vec<ViewSample>,
    seed: u64,
    form: LocateForm,
) -> Result<QaSet> {
    ensure!(!samples.is_empty(), "the perception source gave no samples");
    // Every view has the same size, hence the same grid.
    let (w0, h0) = samples[0].views[0].dimensions();
    ensure!(
        samples
            .iter()
            .flat_map(|s| &s.views)
            .all(|v| v.dimensions() == (w0, h0)),
        "the perception views are not all {w0}x{h0}"
    );
    let (h, w) = nav.processor.smart_resize(h0 as usize, w0 as usize)?;
    let p = nav.processor.patch_size;
    let grids = vec![[1, h / p, w / p]; 3];
    let mut categories: Vec<String> = samples
        .iter()
        .flat_map(|s| s.seen.iter().flatten().map(|o| o.category.clone()))
        .collect();
    categories.sort();
    categories.dedup();
    ensure!(
        !categories.is_empty(),
        "no view of the {} samples shows an object: nothing to ask about",
        samples.len()
    );
    let actions = nav.action_ids();
    let mut items = Vec::with_capacity(2 * samples.len());
    for (i, s) in samples.iter().enumerate() {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ (i as u64).wrapping_mul(0x9E37_79B9));
        for q in questions(s, &categories, form, &mut rng) {
            let enc = nav.encode(&q.prompt, &grids, Some(&q.answer))?;
            let (mut rows, mut targets) = (Vec::new(), Vec::new());
            for t in 0..enc.input_ids.len().saturating_sub(1) {
                if enc.answer_mask[t + 1] {
                    rows.push(t);
                    targets.push(enc.input_ids[t + 1]);
                }
            }
            let key = match q.kind {
                Kind::Act => targets
                    .iter()
                    .position(|t| actions.contains(t))
                    .context("an action answer without an action token")?,
                Kind::Describe | Kind::Locate => 0,
            };
            items.push(Item {
                sample: i,
                kind: q.kind,
                ids: enc.input_ids,
                rows,
                targets,
                key,
            });
        }
    }
    Ok(QaSet {
        samples,
        items,
        grids,
    })
}

/// Loss, token accuracy and answer accuracy (every answer token right) of a batch of items.
pub(super) struct BatchScore {
    pub(super) loss: Tensor,
    pub(super) correct_tokens: usize,
    pub(super) tokens: usize,
    /// Per item: every answer token right (evaluation batches only).
    pub(super) exact: Vec<bool>,
    /// Per item: the deciding answer token ([`Item::key`]) right (evaluation batches only).
    pub(super) key_right: Vec<bool>,
}

pub(super) fn score_batch(
    nav: &mut NavModel,
    set: &QaSet,
    picks: &[usize],
    grad: bool,
    device: &Device,
) -> Result<BatchScore> {
    let mut pixels = Vec::with_capacity(picks.len());
    for &k in picks {
        let views: Vec<RgbImage> = set.samples[set.items[k].sample].views.to_vec();
        let (px, _) = nav.processor.preprocess_batch(&views, device)?;
        pixels.push(px);
    }
    let inputs: Vec<SeqInput> = picks
        .iter()
        .zip(&pixels)
        .map(|(&k, px)| SeqInput {
            ids: &set.items[k].ids,
            grids: &set.grids,
            image_embeds: None,
            pixels: Some(px),
            rows: &set.items[k].rows,
        })
        .collect();
    let batch = build_batch(nav, &inputs)?;
    let logits = nav.gathered_logits(&batch, grad)?;
    let targets: Vec<u32> = picks
        .iter()
        .flat_map(|&k| set.items[k].targets.iter().copied())
        .collect();
    let n = targets.len();
    // Per-answer scores are for evaluation; a training step needs only the loss.
    let (mut exact, mut key_right) = (Vec::new(), Vec::new());
    if !grad {
        let pred: Vec<u32> = logits.argmax(1)?.to_vec1()?;
        let mut off = 0;
        for &k in picks {
            let (m, key) = (set.items[k].targets.len(), set.items[k].key);
            exact.push(pred[off..off + m] == targets[off..off + m]);
            key_right.push(key < m && pred[off + key] == targets[off + key]);
            off += m;
        }
    }
    let ce = masked_ce(
        &Logits::Full(logits.unsqueeze(0)?),
        &Tensor::from_vec(targets, (1, n), device)?,
        &Tensor::ones((1, n), candle_core::DType::F32, device)?,
    )?;
    Ok(BatchScore {
        loss: ce.loss,
        correct_tokens: ce.correct,
        tokens: ce.count,
        exact,
        key_right,
    })
}
