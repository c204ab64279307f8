//! The settings of a policy agent: reasoning mode, CoT budget, frame cache, decoding.

use anyhow::Result;

use crate::prompt::{Mode, WINDOW_SIZE};

/// Settings of a [`PolicyAgent`](super::PolicyAgent).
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
