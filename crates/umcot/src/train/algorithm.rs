//! Cross-Mode Aligned Joint Training (Algorithm 1 of the FantasyVLN paper) and the ablation
//! variants, independent of the model: a [`BranchModel`] turns one mode's batch into logits.
//!
//! One iteration with `alignment = paper`:
//! 1. non-CoT forward, CE on its answer tokens, optimizer step;
//! 2. non-CoT forward again without gradient: soft action distributions `P` (over the action
//!    tokens) at every action position;
//! 3. T-CoT, V-CoT and MM-CoT forwards: CE of each branch's reasoning tokens against the ground
//!    truth plus soft CE of each branch's action distributions against `P`; the branch losses
//!    are averaged (so the step size does not grow with the number of enabled modes);
//! 4. a second optimizer step.
//!
//! `mean` is the official release's objective: one step on the average of the four modes'
//! answer-token CE. `none` keeps the two steps of the paper but trains the CoT branches on their
//! ground-truth actions (hard CE) instead of the non-CoT soft targets; the soft CE to the non-CoT
//! targets is still measured (one more forward without gradient), so the two can be compared.

use anyhow::{Context, Result};
use candle_core::Tensor;

use super::loss::{action_log_probs, masked_ce, soft_ce, Logits};
use super::optim::{AdamW, Grads};
use crate::Mode;

/// Which objective couples the modes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Alignment {
    /// The paper's Algorithm 1: two steps per iteration, CoT actions aligned to non-CoT.
    #[default]
    Paper,
    /// The official release: one step on the mean of the modes' losses.
    Mean,
    /// Two steps as the paper, CoT actions trained on the ground truth (no alignment).
    None,
}

/// One mode's targets for a batch, aligned with the logits the model returns for it.
#[derive(Debug, Clone)]
pub struct BranchTargets {
    /// Target token ids `[B, T]` (u32): position `t` of the logits predicts `targets[b, t]`.
    pub targets: Tensor,
    /// 1 on every answer token (reasoning, tags and actions), `[B, T]` f32.
    pub answer_mask: Tensor,
    /// 1 on reasoning tokens only (inside `<think>` and `<var>`, with their tags), `[B, T]`.
    pub reasoning_mask: Tensor,
    /// `(b, t)` of every action token, in answer order; identical action sequences across modes
    /// of the same slice, so row `i` of two modes refers to the same action.
    pub action_positions: Vec<(usize, usize)>,
}

/// A model that can run any mode's batch.
pub trait BranchModel {
    /// The model-specific inputs of one mode's batch (token ids, images, ...).
    type Input;
    /// Logits `[B, T, V]` (or the hidden rows and head they come from); `grad` selects the
    /// differentiable path (else no graph is needed).
    fn logits(&mut self, mode: Mode, input: &Self::Input, grad: bool) -> Result<Logits>;
}

/// One mode's batch: inputs plus targets.
pub struct ModeBatch<I> {
    /// Which mode the prompt's gating tokens select.
    pub mode: Mode,
    /// What the model consumes.
    pub input: I,
    /// What the loss compares with.
    pub targets: BranchTargets,
}

/// The figures of one mode in one iteration.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct ModeStats {
    /// The loss that was optimised for this mode.
    pub loss: f64,
    /// Answer-token accuracy (argmax), before the update of this phase.
    pub token_acc: f64,
    /// Action-token accuracy.
    pub action_acc: f64,
    /// Share of the `stop` action targets predicted as `stop` (argmax over the four actions):
    /// the decision the LH-VLN success metrics hinge on, and a rare token (a majority-action
    /// model scores 0 here at a fine `action_acc`). `None` when the iteration had no `stop`.
    #[serde(default)]
    pub stop_recall: Option<f64>,
    /// `stop` action targets seen in the iteration.
    #[serde(default)]
    pub stop_targets: usize,
    /// How many of them were predicted `stop` (summed over micro-batches; `stop_recall` is
    /// derived from it when the iteration ends).
    #[serde(skip)]
    stop_hits: usize,
    /// Soft CE of the branch's actions against the non-CoT targets (CoT branches; optimised with
    /// `paper`, only measured with `none`).
    pub align: Option<f64>,
    /// The same as a divergence: soft CE minus the targets' entropy, `KL(P || Q)` (0 when the
    /// branch's action distributions equal the non-CoT ones).
    #[serde(default)]
    pub align_kl: Option<f64>,
}

/// The figures of one iteration.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct IterationStats {
    /// Per mode, by mode name.
    pub modes: std::collections::BTreeMap<String, ModeStats>,
    /// The total objective (sum of the phases' losses).
    pub loss: f64,
    /// Mean alignment term over CoT branches (optimised with `paper`, measured with `none`).
    pub align: Option<f64>,
    /// Mean `KL(P || Q)` of the CoT branches' action distributions to the non-CoT targets.
    pub align_kl: Option<f64>,
    /// Optimizer steps taken.
    pub optimizer_steps: usize,
    /// Pre-clip gradient norms of the steps.
    pub grad_norms: Vec<f64>,
}

/// Settings of one iteration.
#[derive(Debug, Clone, Copy)]
pub struct StepSettings {
    /// Coupling of the modes.
    pub alignment: Alignment,
    /// Learning rate for this iteration's steps.
    pub lr: f64,
    /// Global-norm clip (0 disables).
    pub max_grad_norm: f64,
}

/// Derives every mode's stop recall from its summed counts (`None` without `stop` targets).
fn finish_stop_recall(mut stats: IterationStats) -> IterationStats {
    for e in stats.modes.values_mut() {
        e.stop_recall = (e.stop_targets > 0).then(|| e.stop_hits as f64 / e.stop_targets as f64);
    }
    stats
}

/// Argmax hits over the four actions at a batch's action positions.
#[derive(Debug, Clone, Copy, Default)]
struct ActionHits {
    /// Hit rate over all action positions.
    acc: f64,
    /// Positions whose target is `stop`, and how many of them were predicted `stop`.
    stops: usize,
    stop_hits: usize,
}

fn action_accuracy(logits: &Logits, t: &BranchTargets, action_ids: &Tensor) -> Result<ActionHits> {
    if t.action_positions.is_empty() {
        return Ok(ActionHits::default());
    }
    let logq = action_log_probs(logits, &t.action_positions, action_ids)?;
    let pred = logq.argmax(1)?.to_vec1::<u32>()?;
    let ids = action_ids.to_vec1::<u32>()?;
    let tgt = t.targets.to_vec2::<u32>()?;
    // `ids` is in `Action::id` order: stop first.
    let (mut hits, mut stops, mut stop_hits) = (0, 0, 0);
    for (&(b, p), &k) in t.action_positions.iter().zip(&pred) {
        let hit = tgt[b][p] == ids[k as usize];
        hits += usize::from(hit);
        if tgt[b][p] == ids[0] {
            stops += 1;
            stop_hits += usize::from(hit);
        }
    }
    Ok(ActionHits {
        acc: hits as f64 / t.action_positions.len() as f64,
        stops,
        stop_hits,
    })
}

/// Runs one training iteration over the micro-batches `micro` (each holds one batch per
/// enabled mode; the non-CoT batch must be present unless `alignment` is `mean`), accumulating
/// gradients over the micro-batches of each phase before stepping.
pub fn train_iteration<M: BranchModel>(
    model: &mut M,
    opt: &mut AdamW,
    micro: &[Vec<ModeBatch<M::Input>>],
    action_ids: &Tensor,
    s: StepSettings,
) -> Result<IterationStats> {
    let mut stats = IterationStats::default();
    let n_micro = micro.len();
    let scale = 1.0 / n_micro.max(1) as f64;
    let record = |stats: &mut IterationStats,
                  mode: Mode,
                  loss: f64,
                  acc: f64,
                  aacc: ActionHits,
                  al: Option<f64>| {
        let e = stats.modes.entry(mode.name().to_string()).or_default();
        e.loss += loss * scale;
        e.token_acc += acc * scale;
        e.action_acc += aacc.acc * scale;
        e.stop_targets += aacc.stops;
        e.stop_hits += aacc.stop_hits;
        if let Some(a) = al {
            *e.align.get_or_insert(0.0) += a * scale;
        }
    };

    if s.alignment == Alignment::Mean {
        let mut grads = Grads::new();
        for batches in micro {
            let mut total: Option<Tensor> = None;
            for b in batches {
                let logits = model.logits(b.mode, &b.input, true)?;
                let ce = masked_ce(&logits, &b.targets.targets, &b.targets.answer_mask)?;
                let aacc = action_accuracy(&logits, &b.targets, action_ids)?;
                record(
                    &mut stats,
                    b.mode,
                    ce.loss.to_scalar::<f32>()? as f64,
                    ce.accuracy(),
                    aacc,
                    None,
                );
                total = Some(match total {
                    Some(t) => (t + ce.loss)?,
                    None => ce.loss,
                });
            }
            let total = (total.context("empty micro-batch")? / batches.len() as f64)?;
            stats.loss += total.to_scalar::<f32>()? as f64 * scale;
            opt.accumulate(&mut grads, &total.backward()?)?;
        }
        stats
            .grad_norms
            .push(opt.clipped_step(&grads, s.lr, s.max_grad_norm, n_micro)?);
        stats.optimizer_steps = 1;
        return Ok(finish_stop_recall(stats));
    }

    // Phase 1: the non-CoT step.
    let mut grads = Grads::new();
    let mut has_non_cot = false;
    for batches in micro {
        for b in batches.iter().filter(|b| b.mode == Mode::NonCot) {
            has_non_cot = true;
            let logits = model.logits(b.mode, &b.input, true)?;
            let ce = masked_ce(&logits, &b.targets.targets, &b.targets.answer_mask)?;
            let aacc = action_accuracy(&logits, &b.targets, action_ids)?;
            let l = ce.loss.to_scalar::<f32>()? as f64;
            record(&mut stats, b.mode, l, ce.accuracy(), aacc, None);
            stats.loss += l * scale;
            opt.accumulate(&mut grads, &ce.loss.backward()?)?;
        }
    }
    anyhow::ensure!(
        has_non_cot,
        "alignment {:?} needs the non_cot mode",
        s.alignment
    );
    stats
        .grad_norms
        .push(opt.clipped_step(&grads, s.lr, s.max_grad_norm, n_micro)?);
    stats.optimizer_steps = 1;

    // Phases 2-3: the CoT branches.
    let mut grads = Grads::new();
    let mut any_cot = false;
    let mut align_sum = 0.0;
    let mut kl_sum = 0.0;
    let mut align_n = 0usize;
    for batches in micro {
        // The non-CoT soft targets: trained towards with `paper`, only measured with `none`.
        let soft = match batches.iter().find(|b| b.mode == Mode::NonCot) {
            Some(nb) if !nb.targets.action_positions.is_empty() => {
                let logits = model.logits(nb.mode, &nb.input, false)?.detach();
                Some(action_log_probs(&logits, &nb.targets.action_positions, action_ids)?.exp()?)
            }
            _ => None,
        };
        let entropy = match &soft {
            Some(p) => {
                let rows = p.to_vec2::<f32>()?;
                let h: f64 = rows
                    .iter()
                    .flatten()
                    .map(|&x| {
                        if x > 0.0 {
                            -(x as f64) * (x as f64).ln()
                        } else {
                            0.0
                        }
                    })
                    .sum();
                h / rows.len().max(1) as f64
            }
            None => 0.0,
        };
        let cot: Vec<_> = batches.iter().filter(|b| b.mode != Mode::NonCot).collect();
        if cot.is_empty() {
            continue;
        }
        any_cot = true;
        let mut total: Option<Tensor> = None;
        for b in &cot {
            let logits = model.logits(b.mode, &b.input, true)?;
            let t = &b.targets;
            let aacc = action_accuracy(&logits, t, action_ids)?;
            let align = match &soft {
                Some(p) => {
                    anyhow::ensure!(
                        t.action_positions.len() == p.dim(0)?,
                        "mode {} has {} action positions, non_cot {}",
                        b.mode.name(),
                        t.action_positions.len(),
                        p.dim(0)?
                    );
                    let logq = action_log_probs(&logits, &t.action_positions, action_ids)?;
                    Some(soft_ce(&logq, p)?)
                }
                None => None,
            };
            let (loss, acc, align) = match (s.alignment, align) {
                (Alignment::Paper, Some(align)) => {
                    let reason = masked_ce(&logits, &t.targets, &t.reasoning_mask)?;
                    let a = align.to_scalar::<f32>()? as f64;
                    let acc = reason.accuracy();
                    ((reason.loss + align)?, acc, Some(a))
                }
                (_, align) => {
                    let ce = masked_ce(&logits, &t.targets, &t.answer_mask)?;
                    let acc = ce.accuracy();
                    let a = align.map(|x| x.to_scalar::<f32>()).transpose()?;
                    (ce.loss, acc, a.map(f64::from))
                }
            };
            if let Some(a) = align {
                align_sum += a;
                kl_sum += a - entropy;
                align_n += 1;
                let e = stats.modes.entry(b.mode.name().to_string()).or_default();
                *e.align_kl.get_or_insert(0.0) += (a - entropy) * scale;
            }
            record(
                &mut stats,
                b.mode,
                loss.to_scalar::<f32>()? as f64,
                acc,
                aacc,
                align,
            );
            total = Some(match total {
                Some(x) => (x + loss)?,
                None => loss,
            });
        }
        let total = (total.expect("non-empty") / cot.len() as f64)?;
        stats.loss += total.to_scalar::<f32>()? as f64 * scale;
        opt.accumulate(&mut grads, &total.backward()?)?;
    }
    if any_cot {
        stats
            .grad_norms
            .push(opt.clipped_step(&grads, s.lr, s.max_grad_norm, n_micro)?);
        stats.optimizer_steps += 1;
    }
    if align_n > 0 {
        stats.align = Some(align_sum / align_n as f64);
        stats.align_kl = Some(kl_sum / align_n as f64);
    }
    Ok(finish_stop_recall(stats))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::optim::AdamWConfig;
    use candle_core::{DType, Device, Var};

    /// A toy language model: logits[t] = W[mode] + U[token[t]] — enough to show that the
    /// alignment term pulls the CoT branches' action distributions to the non-CoT targets.
    struct Toy {
        mode_bias: Var,
        tok: Var,
    }

    impl BranchModel for Toy {
        type Input = Tensor; // [B, T] token ids
        fn logits(&mut self, mode: Mode, input: &Tensor, _grad: bool) -> Result<Logits> {
            let (b, t) = input.dims2()?;
            let m = Tensor::new(&[mode as u32], input.device())?;
            let bias = self.mode_bias.as_tensor().index_select(&m, 0)?; // [1, V]
            let e = self
                .tok
                .as_tensor()
                .index_select(&input.flatten_all()?, 0)?; // [B*T, V]
            let v = e.dim(1)?;
            Ok(Logits::Full(e.broadcast_add(&bias)?.reshape((b, t, v))?))
        }
    }

    fn batch(mode: Mode, dev: &Device) -> Result<ModeBatch<Tensor>> {
        // Vocab 8: 0..4 actions, 4..8 reasoning tokens. Sequence: reasoning then 2 actions.
        let input = Tensor::new(&[[4u32, 5, 6]], dev)?;
        let targets = Tensor::new(&[[7u32, 0, 2]], dev)?;
        let cot = mode != Mode::NonCot;
        let reasoning = Tensor::new(&[[if cot { 1f32 } else { 0.0 }, 0.0, 0.0]], dev)?;
        let answer = Tensor::new(&[[if cot { 1f32 } else { 0.0 }, 1.0, 1.0]], dev)?;
        Ok(ModeBatch {
            mode,
            input,
            targets: BranchTargets {
                targets,
                answer_mask: answer,
                reasoning_mask: reasoning,
                action_positions: vec![(0, 1), (0, 2)],
            },
        })
    }

    #[test]
    fn paper_alignment_term_falls_and_mean_takes_one_step() -> Result<()> {
        let dev = Device::Cpu;
        let modes = [Mode::NonCot, Mode::TCot, Mode::VCot, Mode::MmCot];
        // Seeded N(0, 1) mode biases (candle's `Tensor::randn` is unseeded).
        let init = {
            use rand::SeedableRng;
            use rand_distr::Distribution;
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
            let v: Vec<f32> = (0..4 * 8)
                .map(|_| rand_distr::StandardNormal.sample(&mut rng))
                .collect();
            Tensor::from_vec(v, (4, 8), &dev)?
        };
        let toy = || -> Result<Toy> {
            Ok(Toy {
                mode_bias: Var::from_tensor(&init)?,
                tok: Var::zeros((8, 8), DType::F32, &dev)?,
            })
        };
        let mut model = toy()?;
        let params = vec![
            ("m".to_string(), model.mode_bias.clone()),
            ("t".to_string(), model.tok.clone()),
        ];
        let mut opt = AdamW::new(
            params,
            AdamWConfig {
                lr: 0.05,
                weight_decay: 0.0,
                ..Default::default()
            },
        )?;
        let ids = Tensor::new(&[0u32, 1, 2, 3], &dev)?;
        let micro = vec![modes
            .iter()
            .map(|&m| batch(m, &dev))
            .collect::<Result<Vec<_>>>()?];
        let s = StepSettings {
            alignment: Alignment::Paper,
            lr: 0.05,
            max_grad_norm: 1.0,
        };
        let first = train_iteration(&mut model, &mut opt, &micro, &ids, s)?;
        let mut last = first.clone();
        for _ in 0..40 {
            last = train_iteration(&mut model, &mut opt, &micro, &ids, s)?;
        }
        assert_eq!(first.optimizer_steps, 2);
        let (a0, a1) = (first.align.unwrap(), last.align.unwrap());
        assert!(a1 < a0 * 0.7, "alignment did not fall: {a0} -> {a1}");
        assert!(last.modes["non_cot"].loss < first.modes["non_cot"].loss);
        // One `stop` target per mode (position 1); the trained non-CoT branch predicts it.
        assert_eq!(first.modes["non_cot"].stop_targets, 1);
        assert_eq!(last.modes["non_cot"].stop_recall, Some(1.0));

        let mut model = toy()?;
        let params = vec![
            ("m".to_string(), model.mode_bias.clone()),
            ("t".to_string(), model.tok.clone()),
        ];
        let mut opt = AdamW::new(params, AdamWConfig::default())?;
        let s = StepSettings {
            alignment: Alignment::Mean,
            ..s
        };
        let st = train_iteration(&mut model, &mut opt, &micro, &ids, s)?;
        assert_eq!(st.optimizer_steps, 1);
        assert!(st.align.is_none());
        assert_eq!(st.modes.len(), 4);
        Ok(())
    }
}
