//! Domain pretraining of the `tiny` base, so that navigation fine-tuning starts from a model
//! that already sees, as the paper's starts from Qwen2.5-VL.
//!
//! The data are perception questions about views: "What do you see?" (each view's objects with
//! their distance) and "Where is the bed?" (the view that shows it most and how far, or that none
//! does), or, with [`LocateForm::Act`], the navigation prompt answered with the expert's first
//! actions towards the current target, in houses the fine-tuning never sees. The views and what they show come from a
//! [`PerceptionSource`] (the `pretrain` crate draws them from simulator houses); this module is
//! the method: the questions, the run loop, the held-out scores.
//! LoRA covers every linear layer of the language model and of the vision tower, and the
//! `lm_head` rows are trained in full; the result (`OUT/base`, the PEFT layout with the head
//! rows as trainable tokens) is what [`ModelSpec::base_adapter`] merges into the random-init
//! weights it was trained from. The run is resumable like `fantasyvln train` (atomic
//! checkpoints, `--resume`, `metrics.jsonl`).
//!
//! The files: `questions` (the questions of a pose and their answers), `qa` (a source's
//! samples with their questions encoded, scored in batches), `run` (the resumable run) and
//! `heldout` (the held-out scores); this one holds the data types, the settings and the record.

use anyhow::{ensure, Context, Result};
use image::RgbImage;
use lhvln::Action;
use serde::{Deserialize, Serialize};

use crate::navmodel::ModelSpec;

mod heldout;
mod qa;
mod questions;
mod run;

pub use heldout::{score_heldout, HeldoutScore};
pub use questions::{questions, Kind, Question};
pub use run::{pretrain, PretrainRecord, PretrainReport};

/// The question prefix: the navigation prompt's own line for the three current views, so the
/// routing learnt here is the one fine-tuning needs.
pub const VIEWS_LINE: &str =
    "# Your current observations are left side: <image>, front side: <image>, right side: <image>";

/// One object a view shows.
#[derive(Debug, Clone, PartialEq)]
pub struct Seen {
    /// Its category (the word the answers use).
    pub category: String,
    /// Pixels it covers in the view (the view that shows an object most is where it is).
    pub pixels: u32,
    /// Nearest visible distance (m).
    pub distance: f32,
}

/// The three views at one pose and what each shows: one unit of perception data.
#[derive(Debug, Clone)]
pub struct ViewSample {
    /// Left, front, right views (all of one size).
    pub views: [RgbImage; 3],
    /// Per view, the objects it shows, most pixels first.
    pub seen: [Vec<Seen>; 3],
    /// The expert's first actions from this pose towards each category it can reach (empty
    /// where the source has no expert: then [`LocateForm::Act`] asks no question of the sample).
    pub expert: Vec<ExpertChunk>,
}

/// The expert's first actions from a sample's pose towards one target category.
#[derive(Debug, Clone, PartialEq)]
pub struct ExpertChunk {
    /// The target category (the word the mission uses).
    pub category: String,
    /// Up to [`crate::prompt::WINDOW_SIZE`] actions, ending at the first `stop`.
    pub actions: Vec<Action>,
}

/// Where the views of a pretraining run come from (a simulator, a labelled image set).
pub trait PerceptionSource {
    /// The training samples, or (`heldout`) samples of other scenes to score on at the end.
    /// The result must depend only on the source's settings.
    fn samples(&self, heldout: bool) -> Result<Vec<ViewSample>>;
    /// Whether there are held-out samples to score on at the end.
    fn has_heldout(&self) -> bool;
    /// The source's settings: a JSON object written beside the method's
    /// ([`PretrainConfig`]) into the run's `pretrain.json`, that a resume must match.
    fn settings(&self) -> Result<serde_json::Value>;
}

/// The run record of `pretrain.json`: the method's settings and the source's, in one object.
pub fn run_record(
    cfg: &PretrainConfig,
    source: &dyn PerceptionSource,
) -> Result<serde_json::Value> {
    let mut record = serde_json::to_value(cfg)?;
    let map = record
        .as_object_mut()
        .context("the pretraining config is an object")?;
    let settings = source.settings()?;
    let extra = settings
        .as_object()
        .context("a perception source's settings must be a JSON object")?;
    for (k, v) in extra {
        ensure!(
            map.insert(k.clone(), v.clone()).is_none(),
            "the perception source's setting {k:?} is also a method setting"
        );
    }
    Ok(record)
}

/// The method's settings of a pretraining run (what the data are is the source's business).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PretrainConfig {
    /// The network (`tiny`; `lora_vision` on, no `base_adapter`).
    pub model: ModelSpec,
    /// Seed of the questions and data order.
    pub seed: u64,
    /// Iterations.
    pub steps: usize,
    /// Questions per iteration.
    pub batch_size: usize,
    /// Peak learning rate (cosine schedule with warmup).
    pub lr: f64,
    /// Warmup share of the steps.
    pub warmup_ratio: f64,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// Global gradient-norm clip (0 disables).
    pub max_grad_norm: f64,
    /// Steps between checkpoints (0: only at the end).
    pub checkpoint_every: usize,
    /// `cpu` or `cuda[:N]`.
    pub device: String,
    /// How "where is" is asked: right after the views (`short`), inside the navigation prompt
    /// with a two-target mission whose current target it asks about (`mission`), or that prompt
    /// answered with the expert's actions (`act`).
    #[serde(default)]
    pub locate_form: LocateForm,
}

/// How a "where is" question is put.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LocateForm {
    /// `VIEWS_LINE` then "Where is the bed?".
    #[default]
    Short,
    /// The non-CoT navigation prompt ([`build_user_prompt`]) of the mission "Find the A in the
    /// living room, then go to the B in the living room" with 0 or 1 stops so far, asking where
    /// the current target is: the route a navigation policy needs, learnt in its own prompt.
    Mission,
    /// The mission form's prompt, answered as a non-CoT navigation sample is: the expert's
    /// first actions from the pose towards the current target ([`ViewSample::expert`]). The
    /// navigation step itself, in as many houses and poses as the source draws.
    Act,
    /// Every question at once: the description, "where is" in the short and in the mission
    /// form, and the navigation step of [`LocateForm::Act`]. The step's two halves (finding a
    /// named object among the views, reading the target out of the mission) beside their
    /// composition, as the `side_binding` probe's `mix` asks (docs/EXPERIMENTS.md: one mix
    /// run bound above chance, a larger one did not). The held-out "where is" scores pool
    /// both forms.
    Mix,
}

impl std::str::FromStr for LocateForm {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "short" => Ok(LocateForm::Short),
            "mission" => Ok(LocateForm::Mission),
            "act" => Ok(LocateForm::Act),
            "mix" => Ok(LocateForm::Mix),
            other => anyhow::bail!("locate form {other:?} is not one of short, mission, act, mix"),
        }
    }
}

impl Default for PretrainConfig {
    fn default() -> Self {
        PretrainConfig {
            model: ModelSpec {
                lora_vision: true,
                ..ModelSpec::tiny(0)
            },
            seed: 0,
            steps: 3000,
            batch_size: 16,
            lr: 2e-3,
            warmup_ratio: 0.05,
            weight_decay: 0.0,
            max_grad_norm: 1.0,
            checkpoint_every: 250,
            device: "cpu".into(),
            locate_form: LocateForm::Short,
        }
    }
}

impl PretrainConfig {
    /// Checks the values.
    pub fn validate(&self) -> Result<()> {
        ensure!(
            self.model.preset == crate::navmodel::Preset::Tiny,
            "pretraining is for the tiny preset (model.preset {})",
            self.model.preset
        );
        ensure!(
            self.model.base_adapter.is_none(),
            "pretraining starts from the random-init base: drop model.base_adapter"
        );
        ensure!(
            self.model.lora_vision,
            "pretraining trains the vision tower: set model.lora_vision"
        );
        ensure!(
            (1..=crate::train::bounds::MAX_STEPS).contains(&self.steps),
            "steps = {} is out of range (1..={})",
            self.steps,
            crate::train::bounds::MAX_STEPS
        );
        ensure!(self.batch_size > 0, "batch_size must be > 0");
        ensure!(
            self.lr > 0.0 && self.lr.is_finite(),
            "lr must be > 0, got {}",
            self.lr
        );
        ensure!(
            (0.0..1.0).contains(&self.warmup_ratio),
            "warmup_ratio must be in [0, 1)"
        );
        self.model.validate()?;
        crate::train::bounds::finite_in("weight_decay", self.weight_decay, 0.0, 1e3)?;
        crate::train::bounds::finite_in("max_grad_norm", self.max_grad_norm, 0.0, f64::MAX)?;
        ensure!(
            self.batch_size <= crate::train::bounds::MAX_SAMPLES_PER_ITERATION,
            "batch_size = {} is out of range",
            self.batch_size
        );
        Ok(())
    }
}
