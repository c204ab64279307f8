//! Baseline agents: `random` (seeded, uniform over the four actions like upstream's
//! `NavModel/RandomNav.py::RandomAgent`), `forward` (always forward), `oracle` (the greedy
//! geodesic expert, an upper bound) and `replay` (the dataset's expert actions).

use anyhow::{bail, Context};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::env::{Action, Agent, Observation, Privileged};
use crate::episode::Episode;
use crate::eval::episode_seed;

/// Names accepted by [`make_agent`].
pub const AGENT_NAMES: [&str; 4] = ["random", "forward", "oracle", "replay"];

/// Uniform random actions; reseeded per episode from the base seed and the episode id, so
/// results do not depend on the order or parallelism of the run.
#[derive(Debug, Clone)]
pub struct RandomAgent {
    seed: u64,
    rng: ChaCha8Rng,
}

impl RandomAgent {
    /// A random agent with a base seed.
    pub fn new(seed: u64) -> Self {
        RandomAgent {
            seed,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }
}

impl Agent for RandomAgent {
    fn name(&self) -> String {
        "random".into()
    }
    fn reset(&mut self, episode: &Episode) -> anyhow::Result<()> {
        self.rng = ChaCha8Rng::seed_from_u64(episode_seed(self.seed, &episode.id));
        Ok(())
    }
    fn act(
        &mut self,
        _obs: &Observation,
        _stops: usize,
        _p: Option<Privileged>,
    ) -> anyhow::Result<Action> {
        Ok(Action::ALL[self.rng.random_range(0..Action::ALL.len())])
    }
}

/// Always `move_forward` (ends by budget exhaustion).
#[derive(Debug, Clone, Default)]
pub struct ForwardAgent;

impl Agent for ForwardAgent {
    fn name(&self) -> String {
        "forward".into()
    }
    fn act(
        &mut self,
        _obs: &Observation,
        _stops: usize,
        _p: Option<Privileged>,
    ) -> anyhow::Result<Action> {
        Ok(Action::MoveForward)
    }
}

/// Follows the env's greedy geodesic expert (privileged; an upper bound, not a conforming agent).
#[derive(Debug, Clone, Default)]
pub struct OracleAgent;

impl Agent for OracleAgent {
    fn name(&self) -> String {
        "oracle".into()
    }
    fn wants_privileged(&self) -> bool {
        true
    }
    fn act(
        &mut self,
        _obs: &Observation,
        _stops: usize,
        p: Option<Privileged>,
    ) -> anyhow::Result<Action> {
        Ok(
            p.context("the oracle agent needs privileged information from the loop")?
                .expert_action,
        )
    }
}

/// Replays the episode's recorded expert actions, then stops.
#[derive(Debug, Clone, Default)]
pub struct ReplayAgent {
    actions: Vec<Action>,
    next: usize,
}

impl Agent for ReplayAgent {
    fn name(&self) -> String {
        "replay".into()
    }
    fn reset(&mut self, episode: &Episode) -> anyhow::Result<()> {
        self.actions = episode
            .expert_actions
            .clone()
            .with_context(|| format!("episode {:?} has no expert actions to replay", episode.id))?;
        self.next = 0;
        Ok(())
    }
    fn act(
        &mut self,
        _obs: &Observation,
        _stops: usize,
        _p: Option<Privileged>,
    ) -> anyhow::Result<Action> {
        let a = self.actions.get(self.next).copied().unwrap_or(Action::Stop);
        self.next += 1;
        Ok(a)
    }
}

/// Builds a baseline agent by name (`random`, `forward`, `oracle`, `replay`).
pub fn make_agent(name: &str, seed: u64) -> anyhow::Result<Box<dyn Agent>> {
    Ok(match name {
        "random" => Box::new(RandomAgent::new(seed)),
        "forward" => Box::new(ForwardAgent),
        "oracle" => Box::new(OracleAgent),
        "replay" => Box::new(ReplayAgent::default()),
        _ => bail!(
            "unknown agent {name:?} (expected one of {})",
            AGENT_NAMES.join(", ")
        ),
    })
}
