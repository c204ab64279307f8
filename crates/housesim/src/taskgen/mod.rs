//! The task generator: 2-4 `Move_to` subtasks (with `Grab`/`Release` between, as NavGen's
//! `config.json`), natural instructions in the LH-VLN style, a start pose, and the expert's
//! recorded trajectory (one `trial_k` per subtask).
//!
//! The files: `instruction` (the instruction texts), `rollout` (the expert's recorded
//! trajectory); this one chooses the targets and the start and assembles the task.

use anyhow::bail;
use lhvln::format::{format_region_label, TaskConfig, TaskRecord};
use lhvln::Robot;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::catalog::{physique, Placement};
use crate::motion::AgentState;
use crate::world::World;

mod instruction;
mod rollout;

pub use instruction::{instruction, step_instruction, visit_instruction};
pub use rollout::rollout;

/// The official expert recording cap (NavGen `--max_step 500`).
pub const MAX_EXPERT_STEPS: usize = 500;

/// One navigation target of a task.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskTarget {
    /// Object category.
    pub category: String,
    /// Region (room) index.
    pub region: usize,
    /// Room label.
    pub room: String,
}

/// A generated task with its expert trajectory.
#[derive(Debug, Clone)]
pub struct GenTask {
    /// The LH task definition.
    pub config: TaskConfig,
    /// The trajectory record (`task.json`).
    pub record: TaskRecord,
    /// States in folder order (one per entry of the concatenated trials).
    pub states: Vec<AgentState>,
    /// Stage of each state.
    pub stages: Vec<usize>,
    /// The targets.
    pub targets: Vec<TaskTarget>,
}

/// Chooses the targets of a task with `n` subtasks: carried items are small objects where
/// possible (with [`crate::house::TaskRules::small_carried`]), consecutive targets lie in
/// different rooms (with [`crate::house::TaskRules::cross_rooms`]) and at least `min_target_gap` apart.
fn choose_targets(
    rng: &mut ChaCha8Rng,
    world: &World,
    n: usize,
) -> anyhow::Result<Vec<TaskTarget>> {
    let house = &world.house;
    let mut cands: Vec<TaskTarget> = house
        .targetable()
        .map(|o| TaskTarget {
            category: o.category.clone(),
            region: o.room,
            room: house.rooms[o.room].label.clone(),
        })
        .collect();
    cands.dedup();
    cands.sort_by(|a, b| (a.region, &a.category).cmp(&(b.region, &b.category)));
    cands.dedup();
    if cands.len() < n {
        bail!("house has only {} targetable objects", cands.len());
    }
    let rules = house.params.tasks;
    let portable: Vec<usize> = (0..cands.len())
        .filter(|&i| {
            rules.small_carried && physique(&cands[i].category).placement == Placement::OnTop
        })
        .collect();
    let mut out: Vec<TaskTarget> = Vec::new();
    for k in 0..n {
        // Carried items at positions 0 and 2 (of 4); any object elsewhere.
        let want_portable = k % 2 == 0 && !(n == 3 && k == 2);
        let pool: Vec<usize> = if want_portable && !portable.is_empty() {
            portable.clone()
        } else {
            (0..cands.len()).collect()
        };
        let ok: Vec<usize> = pool
            .into_iter()
            .filter(|&i| {
                let c = &cands[i];
                !out.contains(c)
                    && out.last().is_none_or(|p| {
                        (p.region != c.region || !rules.cross_rooms) && p.category != c.category
                    })
            })
            .collect();
        if ok.is_empty() {
            bail!("no target fits position {k}");
        }
        let c = cands[ok[rng.random_range(0..ok.len())]].clone();
        if let Some(p) = out.last() {
            let f = world.field(&c.category, &c.region.to_string())?;
            let cells = world.target_cells(&p.category, &p.region.to_string())?;
            let d = cells
                .iter()
                .map(|&k| f.dist[k] as f64)
                .fold(f64::INFINITY, f64::min);
            if d < rules.min_target_gap {
                bail!("consecutive targets too close");
            }
        }
        out.push(c);
    }
    Ok(out)
}

/// Generates one task in `world` from `seed` (retrying internally until a plan works).
pub fn generate(world: &World, scene: &str, seed: u64) -> anyhow::Result<GenTask> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut last_err = None;
    for _attempt in 0..64 {
        match try_generate(&mut rng, world, scene) {
            Ok(t) => return Ok(t),
            Err(e) => last_err = Some(e),
        }
    }
    Err(last_err
        .expect("attempted")
        .context(format!("no task could be generated in scene {scene}")))
}

fn try_generate(rng: &mut ChaCha8Rng, world: &World, scene: &str) -> anyhow::Result<GenTask> {
    let n = {
        let x = rng.random::<f64>();
        if x < 0.39 {
            2
        } else if x < 0.914 {
            3
        } else {
            4
        }
    };
    let robot = if rng.random::<bool>() {
        Robot::Spot
    } else {
        Robot::Stretch
    };
    let targets = choose_targets(rng, world, n)?;
    let fields = targets
        .iter()
        .map(|t| world.field(&t.category, &t.region.to_string()))
        .collect::<anyhow::Result<Vec<_>>>()?;
    // Start: a random navigable cell far enough (geodesic) from the first target.
    let g = &world.house.grid;
    let min_start = world.house.params.tasks.min_start_distance;
    let start_cells: Vec<usize> = (0..g.nav.len())
        .filter(|&k| {
            g.nav[k] && fields[0].dist[k].is_finite() && fields[0].dist[k] as f64 > min_start
        })
        .collect();
    if start_cells.is_empty() {
        bail!("no start cell far enough from the first target");
    }
    let k = start_cells[rng.random_range(0..start_cells.len())];
    let (x, z) = g.center_of(k);
    let yaw = lhvln::Pose::wrap_yaw(rng.random_range(0..12) * 30);
    let start = AgentState { x, z, yaw };
    let finishes = targets
        .iter()
        .map(|t| world.finish(&t.category, &t.region.to_string()))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let (trials, states, stages, geo) = rollout(world, &fields, &finishes, start)?;
    let (text, subtasks) = if world.house.params.tasks.small_carried {
        instruction(rng, &targets)
    } else {
        visit_instruction(rng, &targets)
    };
    let object: Vec<(String, String)> = targets
        .iter()
        .map(|t| {
            (
                t.category.clone(),
                format_region_label(&t.region.to_string(), &t.room),
            )
        })
        .collect();
    let config = TaskConfig {
        task_instruction: text.clone(),
        subtask_list: subtasks.clone(),
        robot,
        scene: scene.to_string(),
        object,
        extra: Default::default(),
    };
    let record = TaskRecord {
        task_instruction: text,
        subtask_list: subtasks,
        robot,
        scene: scene.to_string(),
        object: targets.iter().map(|t| t.category.clone()).collect(),
        region: targets.iter().map(|t| t.region.to_string()).collect(),
        region_name: targets.iter().map(|t| t.room.clone()).collect(),
        geo_dis: geo,
        trials,
        extra: Default::default(),
    };
    record.validate()?;
    Ok(GenTask {
        config,
        record,
        states,
        stages,
        targets,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::expert::GOAL_RADIUS;
    use crate::house::{House, HouseParams, Preset};

    #[test]
    fn tasks_have_consistent_records_and_the_expert_reaches_every_target() {
        let world = World::new(House::generate(HouseParams::preset(Preset::Default), 21));
        for seed in 0..6 {
            let t = generate(&world, "00001-abc", seed).unwrap();
            let n = t.targets.len();
            assert!((2..=4).contains(&n));
            assert_eq!(t.record.trials.len(), n);
            assert_eq!(t.states.len(), t.record.num_states());
            assert_eq!(t.config.targets().unwrap().len(), n);
            // Every trial ends within the goal radius of its target.
            for (j, tt) in t.targets.iter().enumerate() {
                let f = world.field(&tt.category, &tt.region.to_string()).unwrap();
                let last = t.record.trials[j].pos.last().unwrap();
                let d = f.at(&world.house.grid, last[0], last[2]);
                assert!(d < GOAL_RADIUS, "seed {seed} stage {j}: ended {d} m away");
                // Geodesic distance is never below the straight line.
                let first = t.record.trials[j].pos[0];
                let cells = world
                    .target_cells(&tt.category, &tt.region.to_string())
                    .unwrap();
                let eu = cells
                    .iter()
                    .map(|&k| {
                        let (x, z) = world.house.grid.center_of(k);
                        ((x - first[0]).powi(2) + (z - first[2]).powi(2)).sqrt()
                    })
                    .fold(f64::INFINITY, f64::min);
                let geo = f.at(&world.house.grid, first[0], first[2]);
                assert!(
                    geo + 1e-6 >= eu - world.house.grid.res,
                    "geodesic {geo} < euclidean {eu}"
                );
            }
            assert!(t.config.task_instruction.len() > 20);
        }
    }

    /// Studio tasks visit large furniture only, and the expert ends every subtask within the
    /// preset's tighter goal radius, facing the target within half a turn.
    #[test]
    fn studio_experts_stop_close_and_facing_large_targets() {
        use crate::catalog::physique;
        use crate::motion::TURN_DEG;
        let params = HouseParams::preset(Preset::Studio);
        for house_seed in [3, 4, 5] {
            let world = World::new(House::generate(params, house_seed));
            for seed in 0..4 {
                let t = generate(&world, "00001-abc", seed).unwrap();
                assert!(t
                    .config
                    .subtask_list
                    .iter()
                    .all(|s| s.starts_with("Move_to")));
                for (j, tt) in t.targets.iter().enumerate() {
                    let ph = physique(&tt.category);
                    assert!(
                        ph.width * ph.depth >= params.tasks.min_target_area,
                        "{tt:?}"
                    );
                    let region = tt.region.to_string();
                    let f = world.field(&tt.category, &region).unwrap();
                    let trial = &t.record.trials[j];
                    let (last, yaw) = (trial.pos.last().unwrap(), *trial.yaw.last().unwrap());
                    let d = f.at(&world.house.grid, last[0], last[2]);
                    assert!(d < params.tasks.goal_radius, "stage {j}: {d} m away");
                    let finish = world.finish(&tt.category, &region).unwrap();
                    let off = finish
                        .face
                        .iter()
                        .map(|&(cx, cz)| {
                            crate::expert::relative_angle(yaw, cx - last[0], cz - last[2]).abs()
                        })
                        .fold(f64::INFINITY, f64::min);
                    assert!(
                        off <= TURN_DEG as f64 / 2.0 + 1e-6,
                        "stage {j}: {off} deg off"
                    );
                }
            }
        }
    }

    /// Arena houses are one room holding the whole palette; its tasks visit distinct palette
    /// pieces in that room, consecutive targets differ, and the expert stops close to each.
    #[test]
    fn arena_tasks_visit_distinct_palette_furniture_in_one_room() {
        use crate::house::ARENA_FURNITURE;
        let params = HouseParams::preset(Preset::Arena);
        for house_seed in [3, 4, 5] {
            let house = House::generate(params, house_seed);
            assert_eq!(house.rooms.len(), 1);
            let mut cats: Vec<&str> = house.objects.iter().map(|o| o.category.as_str()).collect();
            cats.sort();
            let mut palette = ARENA_FURNITURE.to_vec();
            palette.sort();
            assert!(cats.len() >= 4, "house {house_seed}: {cats:?}");
            assert!(cats.iter().all(|c| palette.contains(c)), "{cats:?}");
            cats.dedup();
            assert_eq!(cats.len(), house.objects.len(), "a palette piece twice");
            let world = World::new(house);
            for seed in 0..4 {
                let t = generate(&world, "00001-abc", seed).unwrap();
                for pair in t.targets.windows(2) {
                    assert_eq!(pair[0].region, pair[1].region);
                    assert_ne!(pair[0].category, pair[1].category);
                }
                for (j, tt) in t.targets.iter().enumerate() {
                    let f = world.field(&tt.category, &tt.region.to_string()).unwrap();
                    let last = t.record.trials[j].pos.last().unwrap();
                    let d = f.at(&world.house.grid, last[0], last[2]);
                    assert!(d < params.tasks.goal_radius, "stage {j}: {d} m away");
                }
            }
        }
    }
}
