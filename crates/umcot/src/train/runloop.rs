//! What every run loop (training, perception pretraining) shares: the state that makes a run
//! resumable, how a run is driven, the seeded order of samples, the progress bar and the
//! metrics file cut back to a checkpoint.

use std::path::Path;

use anyhow::Result;
use indicatif::{ProgressBar, ProgressStyle};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use super::checkpoint::write_atomic;

/// The state that makes a run resumable (`state.json` of a checkpoint).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RunState {
    /// Iterations done.
    pub step: usize,
    /// Samples consumed so far (position in the seeded stream of epochs).
    pub cursor: usize,
    /// Loss of the first iteration.
    pub initial_loss: Option<f64>,
    /// Loss of the last iteration.
    pub last_loss: Option<f64>,
}

/// How a run is driven (not part of the config: the same config resumes).
#[derive(Debug, Clone, Copy, Default)]
pub struct RunOptions {
    /// Continue from the newest checkpoint under `train.out`.
    pub resume: bool,
    /// Show progress bars.
    pub progress: bool,
    /// Stop after this many iterations of this process (as if interrupted), e.g. for tests.
    pub stop_after: Option<usize>,
    /// Let `resume` continue a run recorded with another config or sample store.
    pub allow_config_change: bool,
}

/// A bar of `len` steps with `template`, or a hidden one.
pub(crate) fn progress_bar(
    show: bool,
    len: usize,
    prefix: &'static str,
    template: &str,
) -> ProgressBar {
    let bar = if show {
        ProgressBar::new(len as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template(template).unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_prefix(prefix);
    bar
}

/// The seeded stream of sample indices: epoch `e` is a permutation seeded by `(seed, e)`.
pub(crate) struct EpochOrder {
    pub(crate) n: usize,
    pub(crate) seed: u64,
}

impl EpochOrder {
    pub(crate) fn at(&self, k: usize) -> usize {
        let (epoch, i) = (k / self.n, k % self.n);
        let mut perm: Vec<usize> = (0..self.n).collect();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
            self.seed ^ (epoch as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
        );
        perm.shuffle(&mut rng);
        perm[i]
    }
}

/// The `step` field of a metrics line (trainer or pretraining).
#[derive(Deserialize)]
struct StepOnly {
    step: usize,
}

/// Drops metric lines of steps after `step` (written after the checkpoint a resume starts from).
pub(crate) fn truncate_metrics(path: &Path, step: usize) -> Result<()> {
    if !path.exists() {
        return Ok(());
    }
    let text = std::fs::read_to_string(path)?;
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<StepOnly>(l)
                .map(|r| r.step <= step)
                .unwrap_or(false)
        })
        .collect();
    let mut out = kept.join("\n");
    if !out.is_empty() {
        out.push('\n');
    }
    write_atomic(path, out.as_bytes())
}
