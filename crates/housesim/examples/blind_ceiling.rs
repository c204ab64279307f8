//! How far can a policy get that navigates perfectly but cannot tell which piece the instruction
//! names? The instruction-blind oracle: at each subtask it picks one of the house's reachable
//! pieces at random (seeded per episode and draw), walks there as the greedy geodesic expert
//! would and stops; it knows nothing of the target, as a policy that never matches the named
//! object to what it sees. Its ISR is the ceiling of every such policy that walks to one piece
//! per subtask (only stopping within reach of two pieces at once could beat it), to hold
//! against issue #14's bar (twice random's ISR):
//! `cargo run --release -p housesim --example blind_ceiling -- DATA SPLIT DRAWS OUT.jsonl`
//! runs every episode of `SPLIT` (`train`, `val`, `test` or `all`) `DRAWS` times (episode ids
//! suffixed `#k`) and writes the records; `fantasyvln metrics OUT.jsonl --ci 0` scores them.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use housesim::expert::{next_action, Finish};
use housesim::geodesic::DistanceField;
use housesim::motion::AgentState;
use housesim::HouseEnv;
use lhvln::format::{Dataset, Split};
use lhvln::results::ResultsWriter;
use lhvln::{Action, Agent, Episode, EvalOptions, Observation, Privileged};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The blind oracle over one house: the expert towards a piece of its own choosing.
struct BlindOracle {
    world: Arc<housesim::World>,
    /// Every reachable piece of the house, as (field, how the expert ends there).
    pieces: Vec<(Arc<DistanceField>, Finish)>,
    rng: ChaCha8Rng,
    /// The piece walked to in the current subtask.
    goal: Option<usize>,
}

impl Agent for BlindOracle {
    fn name(&self) -> String {
        "blind-oracle".into()
    }

    fn act(
        &mut self,
        obs: &Observation,
        _stops: usize,
        _p: Option<Privileged>,
    ) -> anyhow::Result<Action> {
        let goal = match self.goal {
            Some(g) => g,
            None => {
                anyhow::ensure!(!self.pieces.is_empty(), "a house without reachable pieces");
                let g = self.rng.random_range(0..self.pieces.len());
                self.goal = Some(g);
                g
            }
        };
        let (field, finish) = &self.pieces[goal];
        let house = &self.world.house;
        let a = next_action(
            &house.grid,
            field,
            house.params.agent_radius,
            AgentState::from_pose(&obs.pose),
            finish,
        );
        if a == Action::Stop {
            self.goal = None;
        }
        Ok(a)
    }
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!(args.len() == 5, "usage: DATA SPLIT DRAWS OUT.jsonl");
    let data = PathBuf::from(&args[1]);
    let split: Split = args[2].parse()?;
    let draws: usize = args[3].parse().context("DRAWS")?;
    let episodes = Dataset::open(&data)?.episodes(split, false)?;
    let mut writer = ResultsWriter::create_staged(&PathBuf::from(&args[4]))?;
    let opts = EvalOptions::default();
    for ep in &episodes {
        let mut env = HouseEnv::for_scene(&data, &ep.scene)?;
        let world = env.world().clone();
        let mut pieces = Vec::new();
        let mut seen = std::collections::BTreeSet::new();
        for o in world.house.objects.iter().filter(|o| o.snap.is_some()) {
            let region = o.room.to_string();
            if seen.insert((o.category.clone(), region.clone())) {
                pieces.push((
                    world.field(&o.category, &region)?,
                    world.finish(&o.category, &region)?,
                ));
            }
        }
        for k in 0..draws {
            let seed = lhvln::eval::episode_seed(k as u64, &ep.id);
            let mut agent = BlindOracle {
                world: world.clone(),
                pieces: pieces.clone(),
                rng: ChaCha8Rng::seed_from_u64(seed),
                goal: None,
            };
            let drawn = Episode {
                id: format!("{}#{k}", ep.id),
                ..ep.clone()
            };
            let record = lhvln::run_episode(&mut env, &mut agent, &drawn, &opts)?;
            writer.append(&record)?;
        }
    }
    println!(
        "{} episodes x {draws} draws -> {}",
        episodes.len(),
        writer.commit()?.display()
    );
    Ok(())
}
