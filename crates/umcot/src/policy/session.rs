//! What the policy keeps about one episode (one served session), and the history rule.

use std::collections::VecDeque;
use std::sync::Arc;

use image::RgbImage;
use lhvln::{fnv1a, Action};

use crate::prompt::MAX_HISTORY;

/// What the policy keeps about one episode (one served session): the instruction, the history
/// front views of the current subtask, the actions already decided, counters for the record.
/// [`PolicyAgent`](super::PolicyAgent) keeps one for `eval`; a server keeps one per client
/// session and steps it with [`PolicyAgent::step_session`](super::PolicyAgent::step_session),
/// so served and evaluated decisions are the same code.
#[derive(Debug, Clone, Default)]
pub struct PolicySession {
    pub(super) instruction: String,
    /// Hash of the episode's (session's) id (part of the sampling seed).
    pub(super) episode_hash: u64,
    pub(super) history: VecDeque<RgbImage>,
    pub(super) last: Option<Arc<lhvln::Views>>,
    pub(super) last_action: Option<Action>,
    pub(super) queue: VecDeque<Action>,
    pub(super) calls: usize,
    pub(super) parse_failures: usize,
    pub(super) model_seconds: f64,
    pub(super) last_text: Option<String>,
    /// Actions taken in the episode so far (the step index of the next call).
    pub(super) steps: usize,
    /// The text of the latest explicit-CoT answer, until `act` files it.
    pub(super) answer_text: Option<String>,
    /// `(step, answer)` of every explicit-CoT call of the episode.
    pub(super) cot_calls: Vec<(usize, String)>,
    /// Stops this session has taken (the default stop count of a served step).
    pub(super) stops: usize,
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
pub(super) fn push_history(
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
