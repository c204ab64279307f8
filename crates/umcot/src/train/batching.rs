//! Samples rendered in every mode (token ids, the rows that carry loss, the targets) and the
//! per-mode batches of an iteration.

use std::collections::HashMap;

use anyhow::{ensure, Context, Result};
use candle_core::{Device, Tensor};
use qwen25vl::Grid;

use super::algorithm::{BranchTargets, ModeBatch};
use super::frames::Frames;
use crate::navmodel::{build_batch, NavModel, SeqBatch, SeqInput};
use crate::store::{Sample, SampleStore};
use crate::Mode;

/// One sample rendered in one mode: token ids, which rows carry loss, targets.
pub(super) struct Rendered {
    ids: Vec<u32>,
    images: Vec<String>,
    rows: Vec<usize>,
    targets: Vec<u32>,
    reasoning: Vec<f32>,
    actions: Vec<usize>,
}

/// Every usable sample rendered in every mode of `modes`.
pub(super) fn render_all(
    nav: &NavModel,
    store: &SampleStore,
    usable: &[usize],
    modes: &[Mode],
    embeds: &HashMap<String, (Tensor, Grid)>,
) -> Result<Vec<Vec<Rendered>>> {
    usable
        .iter()
        .map(|&i| render_sample(nav, &store.samples()[i], modes, embeds))
        .collect()
}

/// One sample rendered in every mode of `modes`; its frames must be in `embeds`.
pub(super) fn render_sample(
    nav: &NavModel,
    sample: &Sample,
    modes: &[Mode],
    embeds: &HashMap<String, (Tensor, Grid)>,
) -> Result<Vec<Rendered>> {
    let action_set = nav.action_ids();
    let answer_tok = nav.tokens.answer_start;
    let images: Vec<String> = sample.images().map(|r| r.hash.clone()).collect();
    let grids: Vec<Grid> = images.iter().map(|h| embeds[h].1).collect();
    modes
        .iter()
        .map(|&mode| {
            let enc = nav.encode(&sample.prompt(mode), &grids, Some(&sample.answer(mode)?))?;
            let (mut rows, mut targets, mut reasoning, mut actions) =
                (vec![], vec![], vec![], vec![]);
            let mut in_answer = false;
            for t in 0..enc.input_ids.len().saturating_sub(1) {
                let next = enc.input_ids[t + 1];
                if !enc.answer_mask[t + 1] {
                    continue;
                }
                let is_action = in_answer && action_set.contains(&next);
                if next == answer_tok {
                    in_answer = true;
                }
                if is_action {
                    actions.push(rows.len());
                }
                rows.push(t);
                targets.push(next);
                reasoning.push(if is_action { 0.0 } else { 1.0 });
            }
            ensure!(
                actions.len() == sample.actions.len(),
                "slice {} mode {mode}: {} action tokens in the answer, {} actions",
                sample.slice_id,
                actions.len(),
                sample.actions.len()
            );
            Ok(Rendered {
                ids: enc.input_ids,
                images: images.clone(),
                rows,
                targets,
                reasoning,
                actions,
            })
        })
        .collect::<Result<Vec<_>>>()
        .with_context(|| format!("slice {}", sample.slice_id))
}

/// One mode's batch of `seqs`; `stop_weight` weighs the answer's `stop` targets in the loss.
pub(super) fn mode_batch(
    nav: &NavModel,
    mode: Mode,
    seqs: &[&Rendered],
    frames: &Frames,
    stop_weight: f32,
    device: &Device,
) -> Result<ModeBatch<SeqBatch>> {
    let embeds = &frames.by_hash;
    let mut grids: Vec<Vec<Grid>> = Vec::with_capacity(seqs.len());
    let mut img: Vec<Option<Tensor>> = Vec::with_capacity(seqs.len());
    for r in seqs {
        grids.push(r.images.iter().map(|h| embeds[h].1).collect());
        let parts: Vec<Tensor> = r.images.iter().map(|h| embeds[h].0.clone()).collect();
        img.push(if parts.is_empty() {
            None
        } else {
            Some(Tensor::cat(&parts, 0)?)
        });
    }
    let inputs: Vec<SeqInput> = seqs
        .iter()
        .zip(&grids)
        .zip(&img)
        .map(|((r, g), e)| SeqInput {
            ids: &r.ids,
            grids: g,
            image_embeds: e.as_ref().filter(|_| !frames.pixels),
            pixels: e.as_ref().filter(|_| frames.pixels),
            rows: &r.rows,
        })
        .collect();
    let input = build_batch(nav, &inputs)?;
    let (mut targets, mut reasoning, mut positions) = (vec![], vec![], vec![]);
    for r in seqs {
        let base = targets.len();
        targets.extend_from_slice(&r.targets);
        reasoning.extend_from_slice(&r.reasoning);
        positions.extend(r.actions.iter().map(|&k| (0usize, base + k)));
    }
    let n = targets.len();
    let stop = nav.tokens.stop;
    let weights: Vec<f32> = targets
        .iter()
        .zip(&reasoning)
        .map(|(&t, &r)| {
            if t == stop && r == 0.0 {
                stop_weight
            } else {
                1.0
            }
        })
        .collect();
    Ok(ModeBatch {
        mode,
        input,
        targets: BranchTargets {
            targets: Tensor::from_vec(targets, (1, n), device)?,
            answer_mask: Tensor::from_vec(weights, (1, n), device)?,
            reasoning_mask: Tensor::from_vec(reasoning, (1, n), device)?,
            action_positions: positions,
        },
    })
}
