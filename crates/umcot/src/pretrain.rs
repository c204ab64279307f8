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

use std::path::{Path, PathBuf};

use anyhow::{ensure, Context, Result};
use candle_core::{Device, Tensor};
use image::RgbImage;
use lhvln::Action;
use qwen25vl::vocab::TokenRows;
use qwen25vl::Grid;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::navmodel::{build_batch, ModelSpec, NavModel, SeqInput};
use crate::train::checkpoint::optimizer;
use crate::train::checkpoint::{write_atomic, CheckpointDir};
use crate::train::config::device;
use crate::train::loss::{masked_ce, Logits};
use crate::train::optim::AdamW;
use crate::train::optim::{CosineSchedule, Grads};
use crate::train::runloop::{
    run_loop, truncate_metrics, Iteration, LoopPlan, MetricsLine, RunOptions, RunState,
};

/// The question prefix: the navigation prompt's own line for the three current views, so the
/// routing learnt here is the one fine-tuning needs.
pub const VIEWS_LINE: &str =
    "# Your current observations are left side: <image>, front side: <image>, right side: <image>";

/// The three view names, in [`ViewSample::views`] order.
const SIDES: [&str; 3] = ["left", "front", "right"];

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
    /// composition: the `side_binding` probe learns the composition from such a mixture
    /// (0.527 held out after 2000 iterations) and not from the composition alone (0.35).
    /// The held-out "where is" scores pool both forms.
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

/// Which question a [`Question`] asks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kind {
    /// "What do you see?"
    Describe,
    /// "Where is the X?"
    Locate,
    /// The navigation prompt, answered with actions ([`LocateForm::Act`]).
    Act,
}

/// One question about a sample's views with its reference answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Question {
    /// Which kind.
    pub kind: Kind,
    /// The user text (with the three `<image>` placeholders).
    pub prompt: String,
    /// The answer.
    pub answer: String,
}

/// A distance to the nearest half metre, as written in answers (`1.5 m`).
fn metres(d: f32) -> String {
    format!("{:.1} m", (d * 2.0).round() / 2.0)
}

/// The questions of a sample: a description, and where one category is (half the time one the
/// views show, otherwise any of `categories`), put in `form`. [`LocateForm::Act`] asks about a
/// category the expert can reach (half the time one the views show) and answers with the
/// expert's actions; a sample without expert chunks gets the description alone.
pub fn questions(
    s: &ViewSample,
    categories: &[String],
    form: LocateForm,
    rng: &mut ChaCha8Rng,
) -> Vec<Question> {
    if form == LocateForm::Mix {
        let of_kind = |form, kind, rng: &mut ChaCha8Rng| {
            questions(s, categories, form, rng)
                .into_iter()
                .filter(move |q| q.kind == kind)
        };
        let mut out = questions(s, categories, LocateForm::Short, rng);
        out.extend(of_kind(LocateForm::Mission, Kind::Locate, rng));
        out.extend(of_kind(LocateForm::Act, Kind::Act, rng));
        return out;
    }
    let describe = SIDES
        .iter()
        .zip(&s.seen)
        .map(|(side, seen)| {
            let what = if seen.is_empty() {
                "nothing".to_string()
            } else {
                seen.iter()
                    .map(|o| format!("{} {}", o.category, metres(o.distance)))
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            format!("{side}: {what}.")
        })
        .collect::<Vec<_>>()
        .join(" ");
    let visible: Vec<&str> = s
        .seen
        .iter()
        .flatten()
        .map(|o| o.category.as_str())
        .collect();
    let describe = Question {
        kind: Kind::Describe,
        prompt: format!("{VIEWS_LINE}\nWhat do you see?"),
        answer: describe,
    };
    if form == LocateForm::Act {
        return match act_question(s, &visible, categories, rng) {
            Some(q) => vec![describe, q],
            None => vec![describe],
        };
    }
    let target = if !visible.is_empty() && (categories.is_empty() || rng.random_bool(0.5)) {
        visible[rng.random_range(0..visible.len())].to_string()
    } else if categories.is_empty() {
        String::new()
    } else {
        categories[rng.random_range(0..categories.len())].clone()
    };
    // The view that shows the target most (the nearest distance over views).
    let best = (0..3)
        .filter_map(|k| {
            s.seen[k]
                .iter()
                .find(|o| o.category == target)
                .map(|o| (k, o.pixels))
        })
        .max_by_key(|&(_, px)| px);
    let locate = match best {
        Some((k, _)) => {
            let d = s
                .seen
                .iter()
                .flatten()
                .filter(|o| o.category == target)
                .map(|o| o.distance)
                .fold(f32::INFINITY, f32::min);
            format!("{}, {}.", SIDES[k], metres(d))
        }
        None => "not in view.".to_string(),
    };
    vec![
        describe,
        Question {
            kind: Kind::Locate,
            prompt: locate_prompt(&target, categories, form, rng),
            answer: locate,
        },
    ]
}

/// The [`LocateForm::Act`] question of a sample: the mission prompt about a category the
/// expert reaches (half the time one of `visible`), answered with its chunk.
fn act_question(
    s: &ViewSample,
    visible: &[&str],
    categories: &[String],
    rng: &mut ChaCha8Rng,
) -> Option<Question> {
    if s.expert.is_empty() {
        return None;
    }
    let seen: Vec<&ExpertChunk> = s
        .expert
        .iter()
        .filter(|c| visible.contains(&c.category.as_str()))
        .collect();
    let chunk = if !seen.is_empty() && rng.random_bool(0.5) {
        seen[rng.random_range(0..seen.len())]
    } else {
        &s.expert[rng.random_range(0..s.expert.len())]
    };
    let answer = crate::prompt::build_answer(crate::Mode::NonCot, None, None, &chunk.actions)
        .expect("a non-CoT answer needs no reasoning");
    Some(Question {
        kind: Kind::Act,
        prompt: locate_prompt(&chunk.category, categories, LocateForm::Mission, rng),
        answer,
    })
}

/// The "where is `target`" prompt in `form` (the draws of `mission` come after every draw of
/// the short form, so short-form runs ask what they always asked).
fn locate_prompt(
    target: &str,
    categories: &[String],
    form: LocateForm,
    rng: &mut ChaCha8Rng,
) -> String {
    match form {
        LocateForm::Short => format!("{VIEWS_LINE}\nWhere is the {target}?"),
        LocateForm::Mission | LocateForm::Act | LocateForm::Mix => {
            let others: Vec<&String> = categories.iter().filter(|c| *c != target).collect();
            let other = match others.len() {
                0 => target,
                n => others[rng.random_range(0..n)].as_str(),
            };
            let stop_count = usize::from(rng.random_bool(0.5));
            let (a, b) = if stop_count == 0 {
                (target, other)
            } else {
                (other, target)
            };
            let instruction =
                format!("Find the {a} in the living room, then go to the {b} in the living room");
            crate::prompt::build_user_prompt(
                crate::Mode::NonCot,
                &crate::prompt::PromptInput {
                    instruction: &instruction,
                    history_count: 0,
                    stop_count,
                    window_size: crate::prompt::WINDOW_SIZE,
                },
            )
        }
    }
}

/// One encoded question: which sample's views, ids, the rows that carry loss and their targets.
struct Item {
    sample: usize,
    kind: Kind,
    ids: Vec<u32>,
    rows: Vec<usize>,
    targets: Vec<u32>,
    /// The target that carries the answer's decision: the first (the view, or "not"), or in an
    /// [`Kind::Act`] answer the first action.
    key: usize,
}

/// The samples of a source and their questions, encoded.
struct QaSet {
    samples: Vec<ViewSample>,
    items: Vec<Item>,
    grids: Vec<Grid>,
}

fn qa_set(nav: &NavModel, samples: Vec<ViewSample>, seed: u64, form: LocateForm) -> Result<QaSet> {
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
struct BatchScore {
    loss: Tensor,
    correct_tokens: usize,
    tokens: usize,
    /// Per item: every answer token right (evaluation batches only).
    exact: Vec<bool>,
    /// Per item: the deciding answer token ([`Item::key`]) right (evaluation batches only).
    key_right: Vec<bool>,
}

fn score_batch(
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

/// One line of the pretraining `metrics.jsonl`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PretrainRecord {
    /// Iteration (1-based).
    pub step: usize,
    /// Learning rate.
    pub lr: f64,
    /// Mean answer-token cross-entropy.
    pub loss: f64,
    /// Answer-token accuracy (teacher forced).
    pub token_acc: f64,
    /// Pre-clip gradient norm.
    pub grad_norm: f64,
    /// Questions per second.
    pub samples_per_s: f64,
}

impl MetricsLine for PretrainRecord {
    fn set_samples_per_s(&mut self, samples_per_s: f64) {
        self.samples_per_s = samples_per_s;
    }
}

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
    /// Share of [`Kind::Act`] answers whose first action is right ([`LocateForm::Act`] runs).
    #[serde(default)]
    pub act_first: f64,
    /// The share of [`HeldoutScore::act_first`] answering with the most frequent first action.
    #[serde(default)]
    pub act_first_majority: f64,
    /// Share of [`Kind::Act`] answers with every action right.
    #[serde(default)]
    pub act_exact: f64,
}

/// What a finished run reports.
#[derive(Debug, Clone, Serialize)]
pub struct PretrainReport {
    /// Iterations done.
    pub steps: usize,
    /// Loss of the first iteration.
    pub initial_loss: f64,
    /// Loss of the last iteration.
    pub final_loss: f64,
    /// The base directory (`OUT/base`) to name in `model.base_adapter`.
    pub base_dir: PathBuf,
    /// Held-out scores (when the source has held-out samples).
    pub heldout: Option<HeldoutScore>,
}

/// The config file of a run directory.
const CONFIG_FILE: &str = "pretrain.json";

/// Runs (or, with `run.resume`, continues) a pretraining run under `out` on the views of
/// `source`.
pub fn pretrain(
    cfg: &PretrainConfig,
    source: &dyn PerceptionSource,
    out: &Path,
    run: RunOptions,
) -> Result<PretrainReport> {
    cfg.validate()?;
    let record = run_record(cfg, source)?;
    let device = device(&cfg.device)?;
    let _lock = crate::train::rundir::lock(out, "pretrain")?;
    let cfg_path = out.join(CONFIG_FILE);
    let ckpts = CheckpointDir::new(out.join("checkpoints"));
    let latest = if run.resume {
        crate::train::rundir::newest_intact(&ckpts, &device)?
    } else {
        None
    };
    if latest.is_some() {
        let text = std::fs::read_to_string(&cfg_path)
            .with_context(|| format!("reading {}", cfg_path.display()))?;
        let before: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("parsing {}", cfg_path.display()))?;
        ensure!(
            before == record,
            "{} holds a run with other settings than these: choose another --out",
            out.display()
        );
    } else if ckpts.latest()?.is_some() {
        anyhow::bail!(
            "{} already holds checkpoints: pass --resume to continue, or choose another --out",
            out.display()
        );
    }
    write_atomic(&cfg_path, serde_json::to_string_pretty(&record)?.as_bytes())?;

    let resumed = latest.is_some();
    let (mut nav, mut state, opt_state) = match latest {
        Some(c) => (c.nav, c.state, Some(c.optimizer)),
        None => (
            NavModel::new(&cfg.model, &device)?,
            RunState {
                step: 0,
                cursor: 0,
                initial_loss: None,
                last_loss: None,
            },
            None,
        ),
    };
    // A random-init `lm_head` bounds the logits (rows of norm ~0.16 against a normed hidden
    // state: |logit| < 1.3), so the answer words could never become likely: all its rows but the
    // first are trained, saved as PEFT trainable tokens. The new FantasyVLN input rows are not
    // part of the base (fine-tuning extends the vocabulary afresh) and stay frozen.
    ensure!(
        state.step <= cfg.steps,
        "{}: the newest checkpoint is at step {}, beyond steps = {}: nothing left to train",
        out.display(),
        state.step,
        cfg.steps
    );
    if !resumed {
        if let Some(head) = nav.vocab.lm_head.as_mut() {
            *head = TokenRows::split(&head.weight()?, 1)?;
        }
    }
    let params: Vec<_> = nav
        .trainable()
        .into_iter()
        .filter(|(name, _)| name != "model.embed_tokens.new_rows")
        .collect();
    let mut opt = optimizer(params, cfg.lr, cfg.weight_decay, opt_state)?;
    let metrics_path = out.join("metrics.jsonl");
    truncate_metrics(&metrics_path, state.step)?;

    let set = qa_set(&nav, source.samples(false)?, cfg.seed, cfg.locate_form)?;
    let sched = CosineSchedule::with_ratio(cfg.steps, cfg.warmup_ratio);
    let plan = LoopPlan {
        label: "pretrain",
        steps: cfg.steps,
        samples: set.items.len(),
        per_iter: cfg.batch_size,
        // One process: pretraining is not data-parallel (the CLI refuses WORLD_SIZE > 1).
        rank: 0,
        world_size: 1,
        seed: cfg.seed,
        checkpoint_every: cfg.checkpoint_every,
        keep_checkpoints: 2,
        max_nonfinite_steps: 0,
        ckpts: &ckpts,
        metrics: &metrics_path,
        run,
    };
    let iterate = |nav: &mut NavModel,
                   opt: &mut AdamW,
                   picks: &[usize],
                   done: usize|
     -> Result<Iteration<PretrainRecord>> {
        let score = score_batch(nav, &set, picks, true, &device)?;
        let loss = score.loss.to_scalar::<f32>()? as f64;
        let mut grads = Grads::new();
        opt.accumulate(&mut grads, &score.loss.backward()?)?;
        let lr = cfg.lr * sched.factor(done);
        let grad_norm = opt.clipped_step(&grads, lr, cfg.max_grad_norm, 1)?;
        let token_acc = score.correct_tokens as f64 / score.tokens.max(1) as f64;
        Ok(Iteration {
            loss,
            grad_norms: vec![grad_norm],
            message: format!("loss {loss:.3} acc {token_acc:.2}"),
            record: PretrainRecord {
                step: done + 1,
                lr,
                loss,
                token_acc,
                grad_norm,
                samples_per_s: 0.0,
            },
        })
    };
    run_loop(&plan, &mut nav, &mut opt, &mut state, iterate, || {})?;
    let base_dir = out.join("base");
    let mut heldout = None;
    if state.step == cfg.steps {
        nav.save(&base_dir)?;
        if source.has_heldout() {
            let score = score_heldout(&mut nav, cfg, source, &device)?;
            write_atomic(
                &out.join("heldout.json"),
                serde_json::to_string_pretty(&score)?.as_bytes(),
            )?;
            heldout = Some(score);
        }
    }
    Ok(PretrainReport {
        steps: state.step,
        initial_loss: state.initial_loss.unwrap_or(f64::NAN),
        final_loss: state.last_loss.unwrap_or(f64::NAN),
        base_dir,
        heldout,
    })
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

#[cfg(test)]
mod tests {
    use super::*;

    fn seen(category: &str, pixels: u32, distance: f32) -> Seen {
        Seen {
            category: category.into(),
            pixels,
            distance,
        }
    }

    /// The answers say what each view shows, and where the asked object is seen most.
    #[test]
    fn answers_describe_the_views_and_locate_the_target() {
        let s = ViewSample {
            views: Default::default(),
            seen: [
                vec![seen("bed", 300, 2.26), seen("plant", 40, 3.1)],
                vec![seen("bed", 900, 1.9)],
                vec![],
            ],
            expert: vec![],
        };
        let cats = vec!["couch".to_string()];
        let mut asked_bed = false;
        let mut asked_couch = false;
        for seed in 0..40 {
            let [d, l]: [Question; 2] = questions(
                &s,
                &cats,
                LocateForm::Short,
                &mut ChaCha8Rng::seed_from_u64(seed),
            )
            .try_into()
            .unwrap();
            assert_eq!(
                d.answer,
                "left: bed 2.5 m, plant 3.0 m. front: bed 2.0 m. right: nothing."
            );
            assert!(d.prompt.starts_with(VIEWS_LINE) && d.prompt.ends_with("What do you see?"));
            match l.prompt.rsplit("Where is the ").next().unwrap() {
                "bed?" => {
                    asked_bed = true;
                    assert_eq!(l.answer, "front, 2.0 m.");
                }
                "plant?" => assert_eq!(l.answer, "left, 3.0 m."),
                "couch?" => {
                    asked_couch = true;
                    assert_eq!(l.answer, "not in view.");
                }
                other => panic!("unexpected question {other:?}"),
            }
        }
        assert!(asked_bed && asked_couch);
    }

    /// The mission form asks about the mission's current target (the first before any stop,
    /// the second after one) inside the navigation prompt, with the short form's answers, and
    /// draws the short form's questions unchanged.
    #[test]
    fn mission_questions_ask_for_the_current_target_in_the_navigation_prompt() {
        let s = ViewSample {
            views: Default::default(),
            seen: [
                vec![seen("bed", 300, 2.26)],
                vec![],
                vec![seen("plant", 90, 1.2)],
            ],
            expert: vec![],
        };
        let cats = vec!["bed".to_string(), "couch".to_string(), "plant".to_string()];
        let mut stops = [false; 2];
        for seed in 0..40 {
            let rng = || ChaCha8Rng::seed_from_u64(seed);
            let [_, short]: [Question; 2] = questions(&s, &cats, LocateForm::Short, &mut rng())
                .try_into()
                .unwrap();
            let [_, l]: [Question; 2] = questions(&s, &cats, LocateForm::Mission, &mut rng())
                .try_into()
                .unwrap();
            assert_eq!(l.answer, short.answer, "seed {seed}");
            let target = short.prompt.rsplit("Where is the ").next().unwrap();
            let target = target.trim_end_matches('?');
            let mission = l.prompt.split("# Your mission is: ").nth(1).unwrap();
            let mission = mission.lines().next().unwrap();
            let stop_count = if l.prompt.contains("<|stop|> 1 times") {
                1
            } else {
                0
            };
            stops[stop_count] = true;
            let current = mission
                .split(", then go to the ")
                .nth(stop_count)
                .unwrap()
                .trim_start_matches("Find the ");
            assert!(
                current.starts_with(&format!("{target} in the living room")),
                "seed {seed}: {mission}"
            );
            assert!(
                l.prompt.contains(VIEWS_LINE) && l.prompt.ends_with("<|NAV|>"),
                "seed {seed}"
            );
        }
        assert_eq!(stops, [true, true]);
    }

    /// The act form asks the mission prompt about a category the expert reaches and answers
    /// with that category's chunk, as a non-CoT sample's answer; no chunks, no question.
    #[test]
    fn act_questions_answer_the_mission_prompt_with_the_expert_chunk() {
        let chunk = |category: &str, actions: Vec<Action>| ExpertChunk {
            category: category.into(),
            actions,
        };
        let mut s = ViewSample {
            views: Default::default(),
            seen: [vec![seen("bed", 300, 2.26)], vec![], vec![]],
            expert: vec![
                chunk(
                    "bed",
                    vec![Action::TurnLeft, Action::TurnLeft, Action::Stop],
                ),
                chunk("plant", vec![Action::MoveForward; 5]),
            ],
        };
        let cats = vec!["bed".to_string(), "couch".to_string(), "plant".to_string()];
        let mut asked = [false; 2];
        for seed in 0..40 {
            let qs = questions(
                &s,
                &cats,
                LocateForm::Act,
                &mut ChaCha8Rng::seed_from_u64(seed),
            );
            let [_, q]: [Question; 2] = qs.try_into().unwrap();
            assert_eq!(q.kind, Kind::Act);
            let mission = q.prompt.split("# Your mission is: ").nth(1).unwrap();
            let mission = mission.lines().next().unwrap();
            let stop_count = usize::from(q.prompt.contains("<|stop|> 1 times"));
            let current = mission
                .split(", then go to the ")
                .nth(stop_count)
                .unwrap()
                .trim_start_matches("Find the ");
            let (k, expected) = if current.starts_with("bed ") {
                (
                    0,
                    "<think></think><var></var><answer><|left|><|left|><|stop|></answer>",
                )
            } else {
                assert!(current.starts_with("plant "), "seed {seed}: {mission}");
                (1, "<think></think><var></var><answer><|forward|><|forward|><|forward|><|forward|><|forward|></answer>")
            };
            asked[k] = true;
            assert_eq!(q.answer, expected, "seed {seed}");
        }
        assert_eq!(asked, [true, true]);
        s.expert.clear();
        let qs = questions(
            &s,
            &cats,
            LocateForm::Act,
            &mut ChaCha8Rng::seed_from_u64(0),
        );
        assert_eq!(qs.len(), 1);
        assert_eq!(qs[0].kind, Kind::Describe);
    }

    /// The mix form asks every question of a pose: the description, "where is" after the views
    /// and inside the mission, and the navigation step.
    #[test]
    fn mix_questions_ask_every_form() {
        let s = ViewSample {
            views: Default::default(),
            seen: [vec![seen("bed", 300, 2.26)], vec![], vec![]],
            expert: vec![ExpertChunk {
                category: "bed".into(),
                actions: vec![Action::TurnLeft, Action::Stop],
            }],
        };
        let cats = vec!["bed".to_string(), "couch".to_string()];
        let qs = questions(
            &s,
            &cats,
            LocateForm::Mix,
            &mut ChaCha8Rng::seed_from_u64(5),
        );
        let kinds: Vec<Kind> = qs.iter().map(|q| q.kind).collect();
        assert_eq!(
            kinds,
            [Kind::Describe, Kind::Locate, Kind::Locate, Kind::Act]
        );
        assert!(qs[1].prompt.ends_with("?") && qs[1].prompt.starts_with(VIEWS_LINE));
        assert!(qs[2].prompt.contains("# Your mission is: "));
        assert!(qs[3].prompt.contains("# Your mission is: "));
        assert_eq!(
            "mix".parse::<LocateForm>().unwrap(),
            LocateForm::Mix,
            "the CLI spelling"
        );
    }
}
