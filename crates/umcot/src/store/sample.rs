//! One stored sample (a slice or an augmented copy of one) and the images it refers to, with
//! the prompt, answer and modes it renders.

use anyhow::{Context, Result};
use lhvln::Action;
use serde::{Deserialize, Serialize};

use crate::prompt::{build_answer, build_user_prompt, Mode, PromptInput, WINDOW_SIZE};

/// One image used by a sample: its content hash (the stored file) and its source path relative
/// to the dataset root.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ImageRef {
    /// SHA-256 (hex) of the source view's pixels; names the stored file.
    pub hash: String,
    /// Source path relative to the dataset root.
    pub src: String,
}

/// One training sample (a slice or an augmented copy of one), as stored in `samples.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    /// Unique id; augmented copies append `-a1`, `-a2` to their base slice's id.
    pub slice_id: String,
    /// Id of the base slice (itself for a base slice); T-CoT annotations are keyed by it.
    pub base_id: String,
    /// Split the task belongs to.
    pub split: String,
    /// Task folder relative to the dataset root (`task/batch_N/<n>/<instruction>`).
    pub task_dir: String,
    /// Scene id.
    pub scene: String,
    /// The LH instruction.
    pub instruction: String,
    /// Window offset (0 plain, 1..4 shifted).
    pub offset: usize,
    /// 0 for a base slice, n for the n-th augmented copy.
    pub aug: usize,
    /// History front views, oldest first.
    pub history: Vec<ImageRef>,
    /// The current left, front, right views.
    pub current: Vec<ImageRef>,
    /// The front view after each action.
    pub future: Vec<ImageRef>,
    /// The chunk's actions.
    #[serde(with = "action_names")]
    pub actions: Vec<Action>,
    /// `stop` actions before this chunk.
    pub stop_count: usize,
    /// Step folder of the current observation.
    pub current_folder: String,
    /// Step folder of the chunk's last action.
    pub end_folder: String,
    /// T-CoT text (inside `<think>`), when annotated.
    pub tcot: Option<String>,
    /// Why the T-CoT annotation failed, when it did.
    pub tcot_error: Option<String>,
    /// VAR tokens of each future view (kept scales concatenated).
    pub vcot: Option<Vec<Vec<u32>>>,
}

mod action_names {
    use lhvln::Action;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(a: &[Action], s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(a.iter().map(|x| x.name()))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Action>, D::Error> {
        let names = Vec::<String>::deserialize(d)?;
        names
            .iter()
            .map(|n| Action::from_name(n).map_err(serde::de::Error::custom))
            .collect()
    }
}

impl Sample {
    /// Whether the sample can be rendered in `mode` (textual modes need a T-CoT text, visual
    /// modes VAR tokens).
    pub fn has_mode(&self, mode: Mode) -> bool {
        (!mode.textual() || self.tcot.is_some()) && (!mode.visual() || self.vcot.is_some())
    }

    /// The modes this sample can be rendered in.
    pub fn modes(&self) -> Vec<Mode> {
        Mode::ALL
            .into_iter()
            .filter(|m| self.has_mode(*m))
            .collect()
    }

    /// The user prompt of `mode`, built by the one prompt builder shared with inference.
    pub fn prompt(&self, mode: Mode) -> String {
        build_user_prompt(
            mode,
            &PromptInput {
                instruction: &self.instruction,
                history_count: self.history.len(),
                stop_count: self.stop_count,
                window_size: WINDOW_SIZE,
            },
        )
    }

    /// The assistant answer of `mode`; an error when the mode's reasoning part is missing.
    pub fn answer(&self, mode: Mode) -> Result<String> {
        build_answer(
            mode,
            self.tcot.as_deref(),
            self.vcot.as_deref(),
            &self.actions,
        )
        .with_context(|| format!("slice {}", self.slice_id))
    }

    /// The prompt's images in placeholder order: history, then left, front, right.
    pub fn images(&self) -> impl Iterator<Item = &ImageRef> {
        self.history.iter().chain(self.current.iter())
    }
}
