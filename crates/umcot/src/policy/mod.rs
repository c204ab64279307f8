//! The FantasyVLN policy as an LH-VLN [`Agent`](lhvln::Agent): the trained network, prompted
//! exactly as in training, in non-CoT mode by default.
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
//!
//! The files: `options` (the agent's settings), `session` (what the policy keeps about one
//! episode, and the history rule), `agent` (the model calls, the steps, the record's notes) and
//! `model_dir` (the model directory a `--checkpoint` path names).

mod agent;
mod model_dir;
mod options;
mod session;

pub use agent::PolicyAgent;
pub use model_dir::model_dir_of;
pub use options::PolicyOptions;
pub use session::PolicySession;

/// Characters of one explicit-CoT answer kept in the episode record's `cot_calls`.
pub const MAX_CALL_TEXT: usize = 4000;
