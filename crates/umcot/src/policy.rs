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
}

impl Default for PolicyOptions {
    fn default() -> Self {
        PolicyOptions {
            mode: Mode::NonCot,
            max_cot_tokens: 768,
            cache_frames: true,
            temperature: 0.0,
            seed: 0,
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
        Ok(())
    }
}

/// The trained policy.
pub struct PolicyAgent {
    nav: NavModel,
    opts: PolicyOptions,
    instruction: String,
    /// Hash of the current episode's id (part of the sampling seed).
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
}

impl PolicyAgent {
    /// Loads the checkpoint's model directory (`.../model`, or a run's checkpoint step directory).
    pub fn load(dir: &Path, opts: PolicyOptions) -> Result<PolicyAgent> {
        let model_dir = if dir.join(crate::navmodel::SPEC_FILE).exists() {
            dir.to_path_buf()
        } else {
            dir.join("model")
        };
        let nav = NavModel::load(&model_dir, &Device::Cpu)
            .with_context(|| format!("loading the policy from {}", dir.display()))?;
        Ok(PolicyAgent::new(nav, opts))
    }

    /// Wraps a network already in memory.
    pub fn new(nav: NavModel, opts: PolicyOptions) -> PolicyAgent {
        PolicyAgent {
            nav,
            opts,
            instruction: String::new(),
            episode_hash: 0,
            history: VecDeque::new(),
            last: None,
            last_action: None,
            queue: VecDeque::new(),
            calls: 0,
            parse_failures: 0,
            model_seconds: 0.0,
            last_text: None,
            steps: 0,
            answer_text: None,
            cot_calls: Vec::new(),
        }
    }

    /// The agent's settings, to change between episodes (mode, frame cache, CoT budget).
    pub fn options_mut(&mut self) -> &mut PolicyOptions {
        &mut self.opts
    }

    /// Number of history frames the next prompt would carry.
    pub fn history_len(&self) -> usize {
        self.history.len()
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
        self.instruction = instruction.to_string();
        self.history = history.iter().cloned().collect();
        self.nav.clear_cache();
        if self.opts.cache_frames && !history.is_empty() {
            let frames: Vec<&RgbImage> = history.iter().collect();
            self.nav.embed_frames(&frames)?;
        }
        let t0 = Instant::now();
        let actions = self.decide(views, stops)?;
        self.answer_text = None;
        Ok((t0.elapsed().as_secs_f64(), actions))
    }

    /// The decoding of the current call: arg-max, or sampling seeded by (seed, episode, call).
    fn sampling(&self) -> Sampling {
        if self.opts.temperature <= 0.0 {
            return Sampling::Greedy;
        }
        let call = (self.calls as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);
        Sampling::Sample {
            temperature: self.opts.temperature,
            top_p: 1.0,
            seed: self.opts.seed ^ self.episode_hash ^ call,
        }
    }

    /// Decides the next chunk of actions from the current views.
    fn decide(&mut self, views: &lhvln::Views, stops: usize) -> Result<Vec<Action>> {
        let t0 = Instant::now();
        self.calls += 1;
        if !self.opts.cache_frames {
            self.nav.clear_cache();
        }
        let mode = self.opts.mode;
        let text = build_user_prompt(
            mode,
            &PromptInput {
                instruction: &self.instruction,
                history_count: self.history.len(),
                stop_count: stops,
                window_size: WINDOW_SIZE,
            },
        );
        let mut frames: Vec<&RgbImage> = self.history.iter().collect();
        frames.extend([&views.left, &views.front, &views.right]);
        let (embeds, grids) = self.nav.embed_frames(&frames)?;
        let mut ids = self.nav.encode(&text, &grids, None)?.input_ids;
        let t = self.nav.tokens;
        let action_ids = self.nav.action_ids();
        let sampling = self.sampling();
        let opts = if mode == Mode::NonCot {
            // The non-CoT answer's fixed prefix, then at most 5 action tokens.
            ids.extend([
                t.think_start,
                t.think_end,
                t.var_start,
                t.var_end,
                t.answer_start,
            ]);
            GenerateOptions {
                max_new_tokens: WINDOW_SIZE,
                sampling,
                allowed_tokens: Some(action_ids.to_vec()),
                stop_tokens: vec![t.stop],
            }
        } else {
            GenerateOptions {
                max_new_tokens: self.opts.max_cot_tokens,
                sampling,
                allowed_tokens: None,
                stop_tokens: vec![t.answer_end, self.nav.tokenizer.specials().im_end],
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
                self.last_text = Some(text.clone());
            }
            self.answer_text = Some(text);
            acts
        };
        self.model_seconds += t0.elapsed().as_secs_f64();
        Ok(actions)
    }
}

impl Agent for PolicyAgent {
    fn name(&self) -> String {
        format!("fantasyvln-{}", self.opts.mode.name())
    }

    fn reset(&mut self, episode: &Episode) -> Result<()> {
        self.instruction = episode.instruction.clone();
        self.episode_hash = fnv1a(&episode.id);
        self.history.clear();
        self.queue.clear();
        self.last = None;
        self.last_action = None;
        self.calls = 0;
        self.parse_failures = 0;
        self.model_seconds = 0.0;
        self.last_text = None;
        self.steps = 0;
        self.answer_text = None;
        self.cot_calls.clear();
        self.nav.clear_cache();
        Ok(())
    }

    fn act(
        &mut self,
        obs: &Observation,
        stops_so_far: usize,
        _privileged: Option<Privileged>,
    ) -> Result<Action> {
        if let Some(prev) = self.last.take() {
            if self.last_action == Some(Action::Stop) {
                self.history.clear();
                self.queue.clear();
            } else {
                self.history.push_back(prev.front.clone());
                while self.history.len() > MAX_HISTORY {
                    self.history.pop_front();
                }
            }
        }
        self.last = Some(obs.views.clone());
        let action = match self.queue.pop_front() {
            Some(a) => a,
            None => {
                let mut chunk = self.decide(&obs.views, stops_so_far)?;
                if let Some(text) = self.answer_text.take() {
                    self.cot_calls.push((self.steps, text));
                }
                if let Some(k) = chunk.iter().position(|&a| a == Action::Stop) {
                    chunk.truncate(k + 1);
                }
                if chunk.is_empty() {
                    self.parse_failures += 1;
                    Action::Stop
                } else {
                    self.queue.extend(chunk);
                    self.queue.pop_front().expect("non-empty")
                }
            }
        };
        self.last_action = Some(action);
        self.steps += 1;
        Ok(action)
    }

    fn episode_notes(&mut self) -> serde_json::Map<String, serde_json::Value> {
        let mut m = serde_json::Map::new();
        m.insert("mode".into(), self.opts.mode.name().into());
        m.insert("model_calls".into(), self.calls.into());
        m.insert("model_seconds".into(), self.model_seconds.into());
        if !self.cot_calls.is_empty() {
            let calls: Vec<serde_json::Value> = self
                .cot_calls
                .iter()
                .map(|(step, text)| {
                    let text: String = text.chars().take(MAX_CALL_TEXT).collect();
                    serde_json::json!({ "step": step, "text": text })
                })
                .collect();
            m.insert("cot_calls".into(), calls.into());
        }
        if self.parse_failures > 0 {
            m.insert("parse_failures".into(), self.parse_failures.into());
            if let Some(t) = &self.last_text {
                m.insert(
                    "last_unparsed_answer".into(),
                    t.chars().take(400).collect::<String>().into(),
                );
            }
        }
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::navmodel::ModelSpec;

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
