//! The teacher-forced scores of a pretrained model on the source's held-out samples, per
//! question kind, beside the majority baselines.

use anyhow::Result;
use candle_core::Device;
use serde::{Deserialize, Serialize};

use super::qa::{qa_set, score_batch};
use super::{Kind, PerceptionSource, PretrainConfig};
use crate::navmodel::NavModel;

/// Teacher-forced scores on the held-out samples (`OUT/heldout.json`).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct HeldoutScore {
    /// Questions scored.
    pub questions: usize,
    /// Mean answer-token cross-entropy.
    pub loss: f64,
    /// Answer-token accuracy.
    pub token_acc: f64,
    /// Share of "where is" answers with every token right.
    pub locate_exact: f64,
    /// Share of "where is" answers whose first token (the view, or "not") is right.
    pub locate_side: f64,
    /// The share of [`HeldoutScore::locate_side`] answering with the most frequent first token
    /// of the held-out answers (the majority baseline).
    pub locate_side_majority: f64,
    /// Share of descriptions with every token right.
    pub describe_exact: f64,
    /// Share of [`Kind::Act`] answers whose first action is right
    /// ([`LocateForm::Act`](super::LocateForm::Act) runs).
    #[serde(default)]
    pub act_first: f64,
    /// The share of [`HeldoutScore::act_first`] answering with the most frequent first action.
    #[serde(default)]
    pub act_first_majority: f64,
    /// Share of [`Kind::Act`] answers with every action right.
    #[serde(default)]
    pub act_exact: f64,
}

/// Teacher-forced scores of `nav` on the source's held-out samples.
pub fn score_heldout(
    nav: &mut NavModel,
    cfg: &PretrainConfig,
    source: &dyn PerceptionSource,
    device: &Device,
) -> Result<HeldoutScore> {
    let set = qa_set(nav, source.samples(true)?, cfg.seed ^ 1, cfg.locate_form)?;
    let (mut loss, mut correct, mut tokens) = (0.0, 0, 0);
    // Per kind (Describe, Locate, Act): answers all right, deciding token right, answers.
    let mut tally = [(0usize, 0usize, 0usize); 3];
    let all: Vec<usize> = (0..set.items.len()).collect();
    for chunk in all.chunks(cfg.batch_size.max(1)) {
        let s = score_batch(nav, &set, chunk, false, device)?;
        loss += s.loss.to_scalar::<f32>()? as f64 * s.tokens as f64;
        correct += s.correct_tokens;
        tokens += s.tokens;
        for ((&k, ok), key) in chunk.iter().zip(s.exact).zip(s.key_right) {
            let t = &mut tally[set.items[k].kind as usize];
            t.0 += usize::from(ok);
            t.1 += usize::from(key);
            t.2 += 1;
        }
    }
    let majority = |kind: Kind| {
        let mut keys = std::collections::HashMap::<u32, usize>::new();
        for it in set.items.iter().filter(|i| i.kind == kind) {
            *keys.entry(it.targets[it.key]).or_default() += 1;
        }
        keys.values().copied().max().unwrap_or(0)
    };
    let share = |a: usize, n: usize| a as f64 / n.max(1) as f64;
    let [describe, locate, act] = tally;
    Ok(HeldoutScore {
        questions: set.items.len(),
        loss: loss / tokens.max(1) as f64,
        token_acc: correct as f64 / tokens.max(1) as f64,
        describe_exact: share(describe.0, describe.2),
        locate_exact: share(locate.0, locate.2),
        locate_side: share(locate.1, locate.2),
        locate_side_majority: share(majority(Kind::Locate), locate.2),
        act_first: share(act.1, act.2),
        act_first_majority: share(majority(Kind::Act), act.2),
        act_exact: share(act.0, act.2),
    })
}
