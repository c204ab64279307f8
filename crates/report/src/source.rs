//! The dataset behind the records (`--data`): each episode's instruction and targets, the expert
//! path, and — for the embedded simulator's datasets — the house of each scene, rebuilt once, so
//! the recorded actions can be replayed. LH-VLN task folders without the simulator offer the
//! expert's path and views only.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context;
use housesim::{HouseEnv, SimParams, World};
use lhvln::format::{Dataset, Split, TaskEntry};
use lhvln::{Action, Env, Episode, Views};

/// An opened dataset.
pub struct DataSource {
    root: PathBuf,
    dataset: Dataset,
    episodes: HashMap<String, Episode>,
    tasks: HashMap<String, TaskEntry>,
    sim: Option<SimParams>,
    worlds: HashMap<String, Arc<World>>,
}

impl DataSource {
    /// Opens `root` (every split, step tasks included); the embedded simulator's parameters are
    /// read when `fantasyvln_sim.json` is there.
    pub fn open(root: &Path) -> anyhow::Result<DataSource> {
        let dataset = Dataset::open(root)?;
        let episodes = dataset
            .episodes(Split::All, true)
            .with_context(|| format!("reading the episodes of {}", root.display()))?
            .into_iter()
            .map(|e| (e.id.clone(), e))
            .collect();
        let tasks = dataset
            .lh_tasks(Split::All)?
            .into_iter()
            .map(|t| (t.episode_id(), t))
            .collect();
        let sim = if root.join("fantasyvln_sim.json").exists() {
            Some(SimParams::read(root)?)
        } else {
            None
        };
        Ok(DataSource {
            root: root.to_path_buf(),
            dataset,
            episodes,
            tasks,
            sim,
            worlds: HashMap::new(),
        })
    }

    /// The dataset directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Whether the embedded simulator can replay this dataset's episodes.
    pub fn is_sim(&self) -> bool {
        self.sim.is_some()
    }

    /// The episode with this id.
    pub fn episode(&self, id: &str) -> Option<&Episode> {
        self.episodes.get(id)
    }

    /// The house of `scene` (embedded simulator datasets only; built once per scene).
    pub fn world(&mut self, scene: &str) -> anyhow::Result<Option<Arc<World>>> {
        let Some(params) = &self.sim else {
            return Ok(None);
        };
        if let Some(w) = self.worlds.get(scene) {
            return Ok(Some(w.clone()));
        }
        let house = params
            .house(scene)
            .with_context(|| format!("dataset {}", self.root.display()))?;
        let w = Arc::new(World::new(house));
        self.worlds.insert(scene.to_string(), w.clone());
        Ok(Some(w))
    }

    /// The expert's path `(x, z)`: the poses of the task's `task.json` (LH tasks), else, on the
    /// embedded simulator, the expert's actions replayed from the episode's start.
    pub fn expert_path(&mut self, ep: &Episode) -> anyhow::Result<Vec<(f64, f64)>> {
        if let Some(r) = self.tasks.get(&ep.id).and_then(|t| t.record.as_ref()) {
            return Ok(r
                .trials
                .iter()
                .flat_map(|t| t.pos.iter().map(|p| (p[0], p[2])))
                .collect());
        }
        let (Some(start), Some(actions)) = (ep.start, ep.expert_actions.as_ref()) else {
            return Ok(Vec::new());
        };
        let Some(world) = self.world(&ep.scene)? else {
            return Ok(Vec::new());
        };
        let mut env = HouseEnv::new(world, 16);
        env.reset(ep, start)?;
        let mut path = vec![(start.position[0], start.position[2])];
        for &a in actions {
            if a != Action::Stop {
                env.apply(a)?;
                let p = env.pose().position;
                path.push((p[0], p[2]));
            }
        }
        Ok(path)
    }

    /// The expert trajectory's views at the given state indices (LH task folders), with the
    /// action taken there (`None` at the last state); absent states are skipped.
    pub fn expert_views(
        &self,
        ep: &Episode,
        states: &[usize],
    ) -> anyhow::Result<Vec<(usize, Option<Action>, Views)>> {
        let Some(task) = self.tasks.get(&ep.id) else {
            return Ok(Vec::new());
        };
        let traj = self.dataset.trajectory(task)?;
        let mut out = Vec::new();
        for &i in states {
            if let Some(st) = traj.get(i) {
                let views = lhvln::format::io::read_views(&st.dir)?;
                out.push((i, traj.get(i + 1).map(|n| n.folder.action), views));
            }
        }
        Ok(out)
    }

    /// Number of states of the expert trajectory on disk (LH task folders), if any.
    pub fn expert_states(&self, ep: &Episode) -> Option<usize> {
        self.tasks
            .get(&ep.id)
            .and_then(|t| t.record.as_ref())
            .map(|r| r.num_states())
    }
}
