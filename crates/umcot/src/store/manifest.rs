//! The store's `manifest.json`: the settings a store was prepared with, its counts, and the
//! check that a resumed run asks for the same settings.

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

use super::STORE_VERSION;
use crate::prompt::WINDOW_SIZE;

/// Counts written into the manifest.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counts {
    /// Trajectories sliced.
    pub trajectories: usize,
    /// Trajectories skipped because of bad input (see `failures.jsonl`).
    pub bad_trajectories: usize,
    /// Sample records (base slices plus augmented copies).
    pub samples: usize,
    /// Base slices (plain and shifted windows).
    pub slices: usize,
    /// Augmented copies (history perturbation).
    pub augmented: usize,
    /// Samples with a T-CoT text.
    pub tcot: usize,
    /// Samples whose T-CoT annotation failed (usable in the non-textual modes only).
    pub tcot_failed: usize,
    /// Distinct stored images.
    pub images: usize,
}

/// The store's `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Layout version ([`STORE_VERSION`]).
    pub version: u32,
    /// Absolute path of the source dataset root.
    pub source: String,
    /// Split name (`train`, `val`, `test`, `all`).
    pub split: String,
    /// VAR scales kept (1-based).
    pub var_scales: Vec<usize>,
    /// Tokens per future image.
    pub var_tokens_per_image: usize,
    /// The VAR tokenizer used.
    pub var_tokenizer: String,
    /// Side of the stored (resized) images; 0 = source size.
    pub image_size: u32,
    /// The T-CoT annotator (`template`, `openai:<model>`).
    pub annotator: String,
    /// History perturbation on.
    pub history_augment: bool,
    /// Shifted-window variant on.
    pub shifted_windows: bool,
    /// Augmentation seed.
    pub seed: u64,
    /// Actions per chunk.
    pub window: usize,
    /// History views kept.
    pub max_history: usize,
    /// How text lengths are counted in `stats` (tokenizer description).
    pub tokenizer: String,
    /// Counts.
    pub counts: Counts,
    /// Whether the last `prepare` run finished.
    pub complete: bool,
}

impl Manifest {
    /// The manifest of a store written in code rather than by `prepare` (tests, probes):
    /// `source`, `annotator` and tokenizer names say so, views of `image_size` pixels, no
    /// augmentation, the prompt's window and history limits, 16 V-CoT tokens per image.
    pub fn synthetic(image_size: u32, seed: u64) -> Manifest {
        Manifest {
            version: STORE_VERSION,
            source: "synthetic".into(),
            split: "train".into(),
            var_scales: vec![4],
            var_tokens_per_image: 16,
            var_tokenizer: "synthetic".into(),
            image_size,
            annotator: "synthetic".into(),
            history_augment: false,
            shifted_windows: false,
            seed,
            window: WINDOW_SIZE,
            max_history: crate::prompt::MAX_HISTORY,
            tokenizer: "tiny".into(),
            counts: Default::default(),
            complete: false,
        }
    }

    /// Whether a resumed run with `other` settings may append to a store written with `self`.
    pub fn compatible(&self, other: &Manifest) -> Result<()> {
        let checks: [(&str, String, String); 8] = [
            ("source", self.source.clone(), other.source.clone()),
            ("split", self.split.clone(), other.split.clone()),
            (
                "var_scales",
                format!("{:?}", self.var_scales),
                format!("{:?}", other.var_scales),
            ),
            (
                "image_size",
                self.image_size.to_string(),
                other.image_size.to_string(),
            ),
            ("annotator", self.annotator.clone(), other.annotator.clone()),
            (
                "history_augment",
                self.history_augment.to_string(),
                other.history_augment.to_string(),
            ),
            (
                "shifted_windows",
                self.shifted_windows.to_string(),
                other.shifted_windows.to_string(),
            ),
            ("seed", self.seed.to_string(), other.seed.to_string()),
        ];
        for (field, a, b) in checks {
            if a != b {
                bail!(
                    "the store was prepared with {field} = {a}, this run asks for {b}; use a fresh --out directory"
                );
            }
        }
        Ok(())
    }
}
