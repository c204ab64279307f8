//! The trained FantasyVLN policy behind the server: each session is a
//! [`umcot::policy::PolicySession`] stepped by [`PolicyAgent::step_session`], the code `eval`'s
//! agent runs, so a session fed the observations of an episode decides what `eval` decides.

use std::path::Path;
use std::sync::Arc;

use anyhow::Result;
use lhvln::Views;
use umcot::policy::{PolicyAgent, PolicyOptions, PolicySession};

use crate::engine::{Decision, Policy};

/// The policy with a bound on its shared frame-embedding cache.
pub struct FantasyPolicy {
    agent: PolicyAgent,
    /// Past this many cached frame embeddings the cache is dropped (content-keyed, shared by
    /// the sessions).
    pub max_cached_frames: usize,
}

impl FantasyPolicy {
    /// Loads a checkpoint (a run's `checkpoints/step-N` or its `model` directory).
    pub fn load(dir: &Path, opts: PolicyOptions) -> Result<FantasyPolicy> {
        opts.validate()?;
        Ok(FantasyPolicy::new(PolicyAgent::load(dir, opts)?))
    }

    /// Wraps an agent already in memory.
    pub fn new(agent: PolicyAgent) -> FantasyPolicy {
        FantasyPolicy {
            agent,
            max_cached_frames: 4096,
        }
    }

    /// The agent's settings.
    pub fn options(&self) -> &PolicyOptions {
        self.agent.options()
    }
}

impl Policy for FantasyPolicy {
    type Session = PolicySession;

    fn start(&mut self, id: &str, instruction: &str) -> Result<PolicySession> {
        Ok(PolicySession::new(id, instruction))
    }

    fn instruction(session: &PolicySession) -> &str {
        session.instruction()
    }

    fn step(
        &mut self,
        s: &mut PolicySession,
        views: Arc<Views>,
        stop_count: Option<usize>,
        executed: usize,
    ) -> Result<Decision> {
        if executed > 1 {
            s.skip_planned(executed - 1);
        }
        let stops = stop_count.unwrap_or(s.stops());
        let calls = s.calls();
        let action = self.agent.step_session(s, &views, stops)?;
        let model_call = s.calls() > calls;
        let mut actions = vec![action];
        actions.extend(s.planned());
        let reasoning = if model_call {
            s.take_step_reasoning()
        } else {
            None
        };
        if self.agent.cached_frames() > self.max_cached_frames {
            self.agent.clear_frame_cache();
        }
        Ok(Decision {
            actions,
            model_call,
            stop_count: stops,
            reasoning,
        })
    }
}

/// The metadata map a client gets on connect: what the model is and how to talk to it.
pub fn metadata(model: &str, opts: &PolicyOptions, limits: &crate::Limits) -> serde_json::Value {
    serde_json::json!({
        "server": concat!("fantasyvln/", env!("CARGO_PKG_VERSION")),
        "protocol": "openpi-websocket",
        "protocol_version": 1,
        "model": model,
        "mode": opts.mode.name(),
        "modes": ["non_cot", "t_cot", "v_cot", "mm_cot"],
        "action_space": ["move_forward", "turn_left", "turn_right", "stop"],
        "max_actions_per_call": umcot::WINDOW_SIZE,
        "views": ["left", "front", "right"],
        "image": {"dtype": "uint8", "shape": ["H", "W", 3], "max_side": limits.max_image_side},
        "max_history": umcot::prompt::MAX_HISTORY,
        "observation": {
            "instruction": "str",
            "images": "{left, front, right}",
            "session": "str (optional)",
            "reset": "bool (optional)",
            "stop_count": "int (optional)",
            "executed": "int (optional, default 1)"
        },
        "limits": limits,
    })
}
