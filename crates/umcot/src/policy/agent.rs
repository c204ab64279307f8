//! The trained policy as an [`Agent`]: one model call decides a chunk of actions, a step takes
//! the next one, and the episode record gets the session's notes.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::Device;
use image::RgbImage;
use lhvln::{Action, Agent, Episode, Observation, Privileged};
use qwen25vl::generate::{GenerateOptions, Generator, Prompt, Sampling};

use super::session::push_history;
use super::{model_dir_of, PolicyOptions, PolicySession, MAX_CALL_TEXT};
use crate::navmodel::NavModel;
use crate::prompt::{build_user_prompt, parse_actions, Mode, PromptInput, WINDOW_SIZE};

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
