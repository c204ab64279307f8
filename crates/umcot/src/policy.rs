//! The FantasyVLN policy as an LH-VLN [`Agent`]: the trained network, prompted exactly as in
//! training, in non-CoT mode by default.
//!
//! History follows the slicer's rule: the front views seen since the current subtask began (the
//! last 20), cleared after every `stop`; the prompt carries the true stop count. One call decides
//! up to 5 actions, executed open loop. In non-CoT mode the answer prefix
//! `<think></think><var></var><answer>` is fed and decoding is constrained to the action tokens;
//! an explicit CoT mode generates its reasoning freely and the actions are parsed from its
//! `<answer>`: when none parses, the episode record says so and the agent takes `stop` (no random
//! fallback); every such answer goes into the record's `cot_calls` (`[{"step", "text"}]`, the
//! text cut at [`MAX_CALL_TEXT`] characters) for `fantasyvln report`. Frame embeddings are
//! cached, so a step encodes only its new views.

use std::collections::VecDeque;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::Device;
use image::RgbImage;
use lhvln::{fnv1a, Action, Agent, Episode, Observation, Privileged};
use qwen25vl::generate::{GenerateOptions, Generator, Prompt, Sampling};

use crate::navmodel::NavModel;
use crate::prompt::{
    build_user_prompt, parse_actions, Mode, PromptInput, MAX_HISTORY, WINDOW_SIZE,
};

/// Characters of one explicit-CoT answer kept in the episode record's `cot_calls`.
pub const MAX_CALL_TEXT: usize = 4000;

/// Settings of a [`PolicyAgent`].
#[derive(Debug, Clone, Copy)]
pub struct PolicyOptions {
    /// The reasoning mode the prompt's gating tokens select.
    pub mode: Mode,
    /// Token budget of a CoT answer (reasoning + actions).
    pub max_cot_tokens: usize,
    /// Reuse frame embeddings across steps.
    pub cache_frames: bool,
    /// Softmax temperature of the decoding; 0 is arg-max (the default). Above 0 the agent
    /// samples its actions from the learnt distribution, seeded per episode and call (see
    /// [`PolicyOptions::seed`]): an uncertain `stop` is then taken in proportion to its
    /// probability instead of never.
    pub temperature: f64,
    /// Seed of the sampling; a call's seed mixes it with the episode id and the call index, so
    /// results do not depend on which worker ran an episode.
    pub seed: u64,
    /// Actions of each decided chunk that are executed before the next model call, 1 to
    /// [`WINDOW_SIZE`]. The paper executes the whole chunk open loop (5, the default); fewer
    /// re-plans from fresh views more often (receding horizon) at more calls per action.
    pub actions_per_call: usize,
    /// Added to the `stop` token's logit before each non-CoT action is chosen (0: the model's
    /// own arg-max, the paper). A decoding prior for policies that stop too rarely; choose it
    /// on the val split.
    pub stop_bias: f32,
}

impl Default for PolicyOptions {
    fn default() -> Self {
        PolicyOptions {
            mode: Mode::NonCot,
            max_cot_tokens: 768,
            cache_frames: true,
            temperature: 0.0,
            seed: 0,
            actions_per_call: WINDOW_SIZE,
            stop_bias: 0.0,
        }
    }
}

impl PolicyOptions {
    /// Checks the settings a user gives (the temperature is finite and not negative).
    pub fn validate(&self) -> Result<()> {
        anyhow::ensure!(
            self.temperature.is_finite() && self.temperature >= 0.0,
            "temperature {} must be a finite number >= 0 (0: arg-max)",
            self.temperature
        );
        anyhow::ensure!(
            (1..=WINDOW_SIZE).contains(&self.actions_per_call),
            "actions per call {} must be between 1 and {WINDOW_SIZE}",
            self.actions_per_call
        );
        anyhow::ensure!(
            self.stop_bias.is_finite(),
            "stop bias {} must be finite",
            self.stop_bias
        );
        Ok(())
    }
}

/// What the policy keeps about one episode (one served session): the instruction, the history
/// front views of the current subtask, the actions already decided, counters for the record.
/// [`PolicyAgent`] keeps one for `eval`; a server keeps one per client session and steps it with
/// [`PolicyAgent::step_session`], so served and evaluated decisions are the same code.
#[derive(Debug, Clone, Default)]
pub struct PolicySession {
    instruction: String,
    /// Hash of the episode's (session's) id (part of the sampling seed).
    episode_hash: u64,
    history: VecDeque<RgbImage>,
    last: Option<Arc<lhvln::Views>>,
    last_action: Option<Action>,
    queue: VecDeque<Action>,
    calls: usize,
    parse_failures: usize,
    model_seconds: f64,
    last_text: Option<String>,
    /// Actions taken in the episode so far (the step index of the next call).
    steps: usize,
    /// The text of the latest explicit-CoT answer, until `act` files it.
    answer_text: Option<String>,
    /// `(step, answer)` of every explicit-CoT call of the episode.
    cot_calls: Vec<(usize, String)>,
    /// Stops this session has taken (the default stop count of a served step).
    stops: usize,
}

impl PolicySession {
    /// A fresh session for `instruction`; `id` (an episode or session id) seeds the sampling.
    pub fn new(id: &str, instruction: &str) -> PolicySession {
        PolicySession {
            instruction: instruction.to_string(),
            episode_hash: fnv1a(id),
            ..Default::default()
        }
    }

    /// The instruction of the session.
    pub fn instruction(&self) -> &str {
        &self.instruction
    }

    /// Number of history frames the next prompt would carry.
    pub fn history_len(&self) -> usize {
        self.history.len()
    }

    /// Actions already decided by the last model call and not yet taken, in order.
    pub fn planned(&self) -> impl Iterator<Item = Action> + '_ {
        self.queue.iter().copied()
    }

    /// Stops taken in this session.
    pub fn stops(&self) -> usize {
        self.stops
    }

    /// Model calls made in this session.
    pub fn calls(&self) -> usize {
        self.calls
    }

    /// Takes the already-decided actions a client executed open loop without sending their
    /// observations (`n` of them, at most the planned ones): they count as taken, and the
    /// server never saw the views between them, so those views are not in the history.
    pub fn skip_planned(&mut self, n: usize) -> usize {
        let mut k = 0;
        while k < n {
            let Some(a) = self.queue.pop_front() else {
                break;
            };
            if let Some(prev) = self.last.take() {
                push_history(&mut self.history, &mut self.queue, self.last_action, &prev);
            }
            self.last_action = Some(a);
            self.steps += 1;
            if a == Action::Stop {
                // The next step has no previous view to apply the rule to: clear now.
                self.stops += 1;
                self.history.clear();
                self.queue.clear();
            }
            k += 1;
        }
        k
    }

    /// Takes the text of the explicit-CoT answer of the latest step, if it made a call.
    pub fn take_step_reasoning(&mut self) -> Option<String> {
        self.cot_calls
            .last()
            .filter(|(step, _)| step + 1 == self.steps)
            .map(|(_, t)| t.clone())
    }
}

/// The history rule after an action: cleared after a `stop` (with the plan), else the previous
/// front view is appended (the last [`MAX_HISTORY`] kept).
fn push_history(
    history: &mut VecDeque<RgbImage>,
    queue: &mut VecDeque<Action>,
    last_action: Option<Action>,
    prev: &lhvln::Views,
) {
    if last_action == Some(Action::Stop) {
        history.clear();
        queue.clear();
    } else {
        history.push_back(prev.front.clone());
        while history.len() > MAX_HISTORY {
            history.pop_front();
        }
    }
}

/// The trained policy.
pub struct PolicyAgent {
    nav: NavModel,
    opts: PolicyOptions,
    /// The episode `eval` runs.
    session: PolicySession,
}

impl PolicyAgent {
    /// Loads a checkpoint: a model directory, a run's checkpoint step directory, its
    /// `checkpoints/latest` pointer, the `checkpoints` directory or the run directory (the last
    /// three mean the newest complete checkpoint).
    pub fn load(dir: &Path, opts: PolicyOptions) -> Result<PolicyAgent> {
        Self::load_on(dir, opts, &Device::Cpu)
    }

    /// [`PolicyAgent::load`] onto `device` (a GPU with a `--features cuda` build).
    pub fn load_on(dir: &Path, opts: PolicyOptions, device: &Device) -> Result<PolicyAgent> {
        let model_dir = model_dir_of(dir)?;
        let nav = NavModel::load(&model_dir, device)
            .with_context(|| format!("loading the policy from {}", dir.display()))?;
        Ok(PolicyAgent::new(nav, opts))
    }

    /// Wraps a network already in memory.
    pub fn new(nav: NavModel, opts: PolicyOptions) -> PolicyAgent {
        PolicyAgent {
            nav,
            opts,
            session: PolicySession::default(),
        }
    }

    /// The agent's settings, to change between episodes (mode, frame cache, CoT budget).
    pub fn options_mut(&mut self) -> &mut PolicyOptions {
        &mut self.opts
    }

    /// The agent's settings.
    pub fn options(&self) -> &PolicyOptions {
        &self.opts
    }

    /// Number of history frames the next prompt would carry.
    pub fn history_len(&self) -> usize {
        self.session.history.len()
    }

    /// Frames in the embedding cache (content-keyed, shared by every session).
    pub fn cached_frames(&self) -> usize {
        self.nav.cached_frames()
    }

    /// Drops the frame-embedding cache (a server bounds it this way).
    pub fn clear_frame_cache(&mut self) {
        self.nav.clear_cache();
    }

    /// Times one model call with `history` as the history frames and `views` as the current
    /// observation, as a step of an episode would run it: with the frame cache on, the history
    /// frames are embedded beforehand (they were current views or history at earlier steps), so
    /// the call encodes only the three new views; with it off, the call encodes all of them.
    /// `stops` is the prompt's count of earlier stops. Returns the seconds of the call and the
    /// actions it decided.
    pub fn time_call(
        &mut self,
        instruction: &str,
        history: &[RgbImage],
        views: &lhvln::Views,
        stops: usize,
    ) -> Result<(f64, Vec<Action>)> {
        self.session.instruction = instruction.to_string();
        self.session.history = history.iter().cloned().collect();
        self.nav.clear_cache();
        if self.opts.cache_frames && !history.is_empty() {
            let frames: Vec<&RgbImage> = history.iter().collect();
            self.nav.embed_frames(&frames)?;
        }
        let t0 = Instant::now();
        let mut session = std::mem::take(&mut self.session);
        let actions = self.decide(&mut session, views, stops);
        session.answer_text = None;
        self.session = session;
        Ok((t0.elapsed().as_secs_f64(), actions?))
    }

    /// The decoding of the current call: arg-max, or sampling seeded by (seed, episode, call).
    fn sampling(&self, s: &PolicySession) -> Sampling {
        if self.opts.temperature <= 0.0 {
            return Sampling::Greedy;
        }
        let call = (s.calls as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);
        Sampling::Sample {
            temperature: self.opts.temperature,
            top_p: 1.0,
            seed: self.opts.seed ^ s.episode_hash ^ call,
        }
    }

    /// Decides the next chunk of actions from the current views.
    fn decide(
        &mut self,
        s: &mut PolicySession,
        views: &lhvln::Views,
        stops: usize,
    ) -> Result<Vec<Action>> {
        let t0 = Instant::now();
        s.calls += 1;
        if !self.opts.cache_frames {
            self.nav.clear_cache();
        }
        let mode = self.opts.mode;
        let text = build_user_prompt(
            mode,
            &PromptInput {
                instruction: &s.instruction,
                history_count: s.history.len(),
                stop_count: stops,
                window_size: WINDOW_SIZE,
            },
        );
        let mut frames: Vec<&RgbImage> = s.history.iter().collect();
        frames.extend([&views.left, &views.front, &views.right]);
        let (embeds, grids) = self.nav.embed_frames(&frames)?;
        let mut ids = self.nav.encode(&text, &grids, None)?.input_ids;
        let t = self.nav.tokens;
        let action_ids = self.nav.action_ids();
        let sampling = self.sampling(s);
        let opts = if mode == Mode::NonCot {
            // The non-CoT answer's fixed prefix, then at most 5 action tokens (only as many
            // as will be executed).
            ids.extend([
                t.think_start,
                t.think_end,
                t.var_start,
                t.var_end,
                t.answer_start,
            ]);
            GenerateOptions {
                max_new_tokens: self.opts.actions_per_call,
                sampling,
                allowed_tokens: Some(action_ids.to_vec()),
                stop_tokens: vec![t.stop],
                logit_bias: if self.opts.stop_bias == 0.0 {
                    Vec::new()
                } else {
                    vec![(t.stop, self.opts.stop_bias)]
                },
            }
        } else {
            GenerateOptions {
                max_new_tokens: self.opts.max_cot_tokens,
                sampling,
                allowed_tokens: None,
                stop_tokens: vec![t.answer_end, self.nav.tokenizer.specials().im_end],
                logit_bias: Vec::new(),
            }
        };
        let prompt = Prompt {
            ids: &ids,
            image_embeds: Some(&embeds),
            grids: &grids,
        };
        let out = Generator::new(&self.nav.model).generate(&prompt, &opts)?;
        let actions = if mode == Mode::NonCot {
            out.iter()
                .filter_map(|id| {
                    action_ids
                        .iter()
                        .position(|a| a == id)
                        .and_then(Action::from_id)
                })
                .collect()
        } else {
            let text = self.nav.tokenizer.decode(&out, false)?;
            let acts = parse_actions(&text, WINDOW_SIZE);
            if acts.is_empty() {
                s.last_text = Some(text.clone());
            }
            s.answer_text = Some(text);
            acts
        };
        s.model_seconds += t0.elapsed().as_secs_f64();
        Ok(actions)
    }
}

impl PolicyAgent {
    /// One step of `session`, as [`Agent::act`] takes it in `eval`: the history rule for the
    /// previous action, then the next planned action or, with none left, a model call deciding
    /// up to 5 (cut after a `stop` and to [`PolicyOptions::actions_per_call`]; an unparsed
    /// answer is a `stop`). `stops` is the prompt's
    /// count of earlier stops.
    pub fn step_session(
        &mut self,
        session: &mut PolicySession,
        views: &Arc<lhvln::Views>,
        stops: usize,
    ) -> Result<Action> {
        let s = session;
        if let Some(prev) = s.last.take() {
            push_history(&mut s.history, &mut s.queue, s.last_action, &prev);
        }
        s.last = Some(views.clone());
        let action = match s.queue.pop_front() {
            Some(a) => a,
            None => {
                let mut chunk = self.decide(s, views, stops)?;
                if let Some(text) = s.answer_text.take() {
                    s.cot_calls.push((s.steps, text));
                }
                if let Some(k) = chunk.iter().position(|&a| a == Action::Stop) {
                    chunk.truncate(k + 1);
                }
                chunk.truncate(self.opts.actions_per_call);
                if chunk.is_empty() {
                    s.parse_failures += 1;
                    Action::Stop
                } else {
                    s.queue.extend(chunk);
                    s.queue.pop_front().expect("non-empty")
                }
            }
        };
        s.last_action = Some(action);
        s.steps += 1;
        if action == Action::Stop {
            s.stops += 1;
        }
        Ok(action)
    }

    /// The fields of an episode record about `session` (mode, calls, CoT answers, failures).
    pub fn session_notes(&self, s: &PolicySession) -> serde_json::Map<String, serde_json::Value> {
        let mut m = serde_json::Map::new();
        m.insert("mode".into(), self.opts.mode.name().into());
        m.insert("model_calls".into(), s.calls.into());
        m.insert("model_seconds".into(), s.model_seconds.into());
        if !s.cot_calls.is_empty() {
            let calls: Vec<serde_json::Value> = s
                .cot_calls
                .iter()
                .map(|(step, text)| {
                    let text: String = text.chars().take(MAX_CALL_TEXT).collect();
                    serde_json::json!({ "step": step, "text": text })
                })
                .collect();
            m.insert("cot_calls".into(), calls.into());
        }
        if s.parse_failures > 0 {
            m.insert("parse_failures".into(), s.parse_failures.into());
            if let Some(t) = &s.last_text {
                m.insert(
                    "last_unparsed_answer".into(),
                    t.chars().take(400).collect::<String>().into(),
                );
            }
        }
        m
    }
}

impl Agent for PolicyAgent {
    fn name(&self) -> String {
        format!("fantasyvln-{}", self.opts.mode.name())
    }

    fn reset(&mut self, episode: &Episode) -> Result<()> {
        self.session = PolicySession::new(&episode.id, &episode.instruction);
        self.nav.clear_cache();
        Ok(())
    }

    fn act(
        &mut self,
        obs: &Observation,
        stops_so_far: usize,
        _privileged: Option<Privileged>,
    ) -> Result<Action> {
        let mut session = std::mem::take(&mut self.session);
        let r = self.step_session(&mut session, &obs.views, stops_so_far);
        self.session = session;
        r
    }

    fn episode_notes(&mut self) -> serde_json::Map<String, serde_json::Value> {
        self.session_notes(&self.session)
    }
}

/// The model directory a `--checkpoint` path names (see [`PolicyAgent::load`]).
pub fn model_dir_of(path: &Path) -> Result<std::path::PathBuf> {
    use crate::navmodel::SPEC_FILE;
    use crate::train::checkpoint::CheckpointDir;
    let step = if path.is_file() && path.file_name().is_some_and(|n| n == "latest") {
        // The pointer names a step directory beside it.
        let root = path.parent().unwrap_or(Path::new("."));
        CheckpointDir::new(root).latest()?
    } else if path.join(SPEC_FILE).exists() || path.join("model").join(SPEC_FILE).exists() {
        Some(path.to_path_buf())
    } else if path.join("latest").is_file() {
        CheckpointDir::new(path).latest()?
    } else if path.join("checkpoints").is_dir() {
        CheckpointDir::new(path.join("checkpoints")).latest()?
    } else {
        Some(path.to_path_buf())
    };
    let step = step.with_context(|| format!("{}: no complete checkpoint", path.display()))?;
    Ok(if step.join(SPEC_FILE).exists() {
        step
    } else {
        step.join("model")
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::navmodel::ModelSpec;

    /// `--checkpoint` accepts a step, its model directory, the `latest` pointer, the
    /// checkpoints directory and the run directory; the last three mean the newest step.
    #[test]
    fn checkpoint_paths_resolve_to_a_model_directory() -> Result<()> {
        let tmp = tempfile::tempdir()?;
        let ckpts = tmp.path().join("run/checkpoints");
        for step in ["step-00000002", "step-00000004"] {
            std::fs::create_dir_all(ckpts.join(step).join("model"))?;
            std::fs::write(
                ckpts
                    .join(step)
                    .join("model")
                    .join(crate::navmodel::SPEC_FILE),
                "{}",
            )?;
        }
        std::fs::write(ckpts.join("latest"), "step-00000004\n")?;
        let newest = ckpts.join("step-00000004/model");
        for p in [
            ckpts.join("latest"),
            ckpts.clone(),
            tmp.path().join("run"),
            ckpts.join("step-00000004"),
            newest.clone(),
        ] {
            assert_eq!(model_dir_of(&p)?, newest, "{}", p.display());
        }
        assert_eq!(
            model_dir_of(&ckpts.join("step-00000002"))?,
            ckpts.join("step-00000002/model")
        );
        std::fs::write(ckpts.join("latest"), "step-00000009\n")?;
        let e = format!("{:#}", model_dir_of(&ckpts).unwrap_err());
        assert!(e.contains("step-00000009"), "{e}");
        Ok(())
    }

    /// An explicit-CoT agent files every call's answer with the step it was made at; a non-CoT
    /// agent files none.
    #[test]
    fn cot_calls_are_recorded_with_their_step() -> Result<()> {
        let spec = ModelSpec {
            image_side: 28,
            ..ModelSpec::tiny(0)
        };
        let episode = Episode {
            id: "e".into(),
            kind: lhvln::EpisodeKind::Lh,
            robot: lhvln::Robot::Spot,
            scene: "00001-x".into(),
            instruction: "Go to the sofa in the living room".into(),
            targets: vec![],
            gt_step: vec![],
            start: None,
            expert_actions: None,
            task_dir: None,
        };
        let frame = |c: u8| RgbImage::from_pixel(28, 28, image::Rgb([c, 90, 200 - c]));
        let obs = Observation {
            views: Arc::new(lhvln::Views {
                left: frame(10),
                front: frame(80),
                right: frame(150),
            }),
            pose: lhvln::Pose {
                position: [0.0; 3],
                yaw_deg: 180,
            },
        };
        for mode in [Mode::TCot, Mode::NonCot] {
            let nav = NavModel::new(&spec, &Device::Cpu)?;
            let opts = PolicyOptions {
                mode,
                max_cot_tokens: 6,
                ..Default::default()
            };
            let mut agent = PolicyAgent::new(nav, opts);
            agent.reset(&episode)?;
            for _ in 0..3 {
                agent.act(&obs, 0, None)?;
            }
            let notes = agent.episode_notes();
            let calls = notes.get("cot_calls").and_then(|c| c.as_array());
            if mode == Mode::NonCot {
                assert!(calls.is_none(), "{notes:?}");
                continue;
            }
            let calls = calls.expect("a CoT agent records its calls");
            assert_eq!(calls.len() as u64, notes["model_calls"].as_u64().unwrap());
            assert_eq!(calls[0]["step"], 0);
            assert!(calls[0]["text"].is_string(), "{calls:?}");
            agent.reset(&episode)?;
            assert!(agent.episode_notes().get("cot_calls").is_none());
        }
        Ok(())
    }
}
