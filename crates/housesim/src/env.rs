//! [`HouseEnv`]: the embedded simulator behind the `lhvln::Env` contract, rebuilt from a scene id
//! and the dataset's generator parameters.

use std::path::Path;
use std::sync::Arc;

use anyhow::Context;
use lhvln::{Action, Env, Episode, Observation, Pose, Robot};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::expert;
use crate::geodesic::DistanceField;
use crate::motion::{step, AgentState};
use crate::scene::SimParams;
use crate::world::World;

/// An embedded house hosting LH-VLN episodes.
pub struct HouseEnv {
    world: Arc<World>,
    size: u32,
    state: AgentState,
    robot: Robot,
    /// Per stage: the target's distance field and how the expert ends there.
    targets: Vec<(Arc<DistanceField>, crate::expert::Finish)>,
    collisions: usize,
}

impl HouseEnv {
    /// Rebuilds the house of `scene` from `data_root/fantasyvln_sim.json`. A missing parameter
    /// file or an unknown scene id is an error naming it.
    pub fn for_scene(data_root: &Path, scene: &str) -> anyhow::Result<HouseEnv> {
        let params = SimParams::read(data_root)?;
        let house = params
            .house(scene)
            .with_context(|| format!("dataset {}", data_root.display()))?;
        Ok(HouseEnv::new(Arc::new(World::new(house)), params.size))
    }

    /// An environment over an existing world, rendering `size x size` views.
    pub fn new(world: Arc<World>, size: u32) -> HouseEnv {
        HouseEnv {
            world,
            size,
            state: AgentState {
                x: 0.0,
                z: 0.0,
                yaw: 180,
            },
            robot: Robot::Spot,
            targets: Vec::new(),
            collisions: 0,
        }
    }

    /// The world (house, renderer, fields).
    pub fn world(&self) -> &Arc<World> {
        &self.world
    }

    /// The current planar state.
    pub fn state(&self) -> AgentState {
        self.state
    }

    /// Number of forward moves that collided since the last reset.
    pub fn collisions(&self) -> usize {
        self.collisions
    }

    fn target(&self, stage: usize) -> anyhow::Result<&(Arc<DistanceField>, crate::expert::Finish)> {
        self.targets.get(stage).with_context(|| {
            format!(
                "stage {stage} out of range ({} targets)",
                self.targets.len()
            )
        })
    }
}

impl Env for HouseEnv {
    fn reset(&mut self, episode: &Episode, start: Pose) -> anyhow::Result<()> {
        self.targets = episode
            .targets
            .iter()
            .map(|t| {
                let field = self.world.field(&t.category, &t.region)?;
                Ok((field, self.world.finish(&t.category, &t.region)?))
            })
            .collect::<anyhow::Result<_>>()
            .with_context(|| format!("episode {} in scene {}", episode.id, episode.scene))?;
        self.robot = episode.robot;
        self.state = AgentState::from_pose(&start);
        self.collisions = 0;
        if !self.world.house.grid.navigable(self.state.x, self.state.z) {
            anyhow::bail!(
                "episode {}: start position {:?} is not navigable in scene {}",
                episode.id,
                start.position,
                episode.scene
            );
        }
        Ok(())
    }

    fn apply(&mut self, action: Action) -> anyhow::Result<()> {
        let out = step(&self.world.house.grid, self.state, action);
        if out.collided {
            self.collisions += 1;
        }
        self.state = out.state;
        Ok(())
    }

    fn observe(&mut self) -> anyhow::Result<Observation> {
        let views = self.world.views(&self.state, self.robot, self.size, None);
        Ok(Observation {
            views: Arc::new(views),
            pose: self.state.pose(),
        })
    }

    fn pose(&self) -> Pose {
        self.state.pose()
    }

    fn distance_to_target(&mut self, stage: usize) -> anyhow::Result<f64> {
        let (field, _) = self.target(stage)?;
        Ok(self.world.distance(field, &self.state))
    }

    fn expert_action(&mut self, stage: usize) -> anyhow::Result<Action> {
        let (field, finish) = self.target(stage)?;
        Ok(expert::next_action(
            &self.world.house.grid,
            field,
            self.world.house.params.agent_radius,
            self.state,
            finish,
        ))
    }

    /// A seeded random navigable point with the identity heading. The loop then takes the one
    /// `move_forward` of the official `SceneSimulator` start itself.
    fn random_start(&mut self, seed: u64) -> anyhow::Result<Pose> {
        let g = &self.world.house.grid;
        let cells: Vec<usize> = (0..g.nav.len()).filter(|&k| g.nav[k]).collect();
        anyhow::ensure!(!cells.is_empty(), "the house has no navigable cell");
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let k = cells[rng.random_range(0..cells.len())];
        let (x, z) = g.center_of(k);
        Ok(AgentState { x, z, yaw: 180 }.pose())
    }
}
