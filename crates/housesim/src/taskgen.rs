//! The task generator: 2-4 `Move_to` subtasks (with `Grab`/`Release` between, as NavGen's
//! `config.json`), natural instructions in the LH-VLN style, a start pose, and the expert's
//! recorded trajectory (one `trial_k` per subtask).

use anyhow::bail;
use lhvln::format::{format_move_to, format_region_label, TaskConfig, TaskRecord, Trial};
use lhvln::{Action, Robot};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::catalog::{physique, Placement};
use crate::expert;
use crate::motion::{step, AgentState};
use crate::world::World;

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

fn room_phrase(label: &str) -> String {
    label.to_lowercase()
}

fn pick<'a>(rng: &mut ChaCha8Rng, xs: &'a [&'a str]) -> &'a str {
    xs[rng.random_range(0..xs.len())]
}

/// The clause for carrying `a` to `b`.
fn carry_clause(rng: &mut ChaCha8Rng, a: &TaskTarget, b: &TaskTarget) -> String {
    let (ca, ra, cb, rb) = (
        &a.category,
        room_phrase(&a.room),
        &b.category,
        room_phrase(&b.room),
    );
    let surface = physique(cb).placement != Placement::Hanging && physique(cb).height < 1.3;
    let put = if surface {
        "place it on"
    } else {
        "leave it by"
    };
    match rng.random_range(0..7) {
        0 => format!("bring the {ca} from the {ra} to the {cb} in the {rb}"),
        1 => format!("take the {ca} in the {ra} to the {cb} in the {rb}"),
        2 => format!("get the {ca} in the {ra} and {put} the {cb} in the {rb}"),
        3 => format!("pick up the {ca} in the {ra}, then put it next to the {cb} in the {rb}"),
        4 => format!("go to the {ra} to fetch the {ca} and deliver it to the {cb} in the {rb}"),
        5 => format!("find the {ca} in the {ra} and carry it to the {cb} in the {rb}"),
        _ => format!("move the {ca} from the {ra} over to the {cb} in the {rb}"),
    }
}

fn capitalise(s: &str) -> String {
    let mut c = s.chars();
    match c.next() {
        Some(f) => f.to_uppercase().collect::<String>() + c.as_str(),
        None => String::new(),
    }
}

/// The instruction and subtask list for the targets (2, 3 or 4).
pub fn instruction(rng: &mut ChaCha8Rng, t: &[TaskTarget]) -> (String, Vec<String>) {
    let mv = |x: &TaskTarget| format_move_to(&x.category, &x.region.to_string());
    let grab = |x: &TaskTarget| format!("Grab('{}')", x.category);
    let release = |x: &TaskTarget| format!("Release('{}')", x.category);
    let first = carry_clause(rng, &t[0], &t[1]);
    let mut subtasks = vec![mv(&t[0]), grab(&t[0]), mv(&t[1]), release(&t[0])];
    let text = match t.len() {
        2 => first,
        3 => {
            let (c, r) = (&t[2].category, room_phrase(&t[2].room));
            subtasks.push(mv(&t[2]));
            let tail = match rng.random_range(0..4) {
                0 => format!(", then go to the {c} in the {r}"),
                1 => format!(", and finally check the {c} in the {r}"),
                2 => format!(", after that wait by the {c} in the {r}"),
                _ => format!(", then head to the {c} in the {r}"),
            };
            first + &tail
        }
        _ => {
            let second = carry_clause(rng, &t[2], &t[3]);
            subtasks.extend([mv(&t[2]), grab(&t[2]), mv(&t[3]), release(&t[2])]);
            let glue = pick(rng, &[", then ", ", and afterwards ", "; next, "]);
            first + glue + &second
        }
    };
    (capitalise(&text), subtasks)
}

/// The instruction and subtask list of a visiting task (no carrying): one `Move_to` per target,
/// for houses whose targets are large furniture ([`crate::house::TaskRules::small_carried`] off).
pub fn visit_instruction(rng: &mut ChaCha8Rng, t: &[TaskTarget]) -> (String, Vec<String>) {
    let subtasks = t
        .iter()
        .map(|x| format_move_to(&x.category, &x.region.to_string()))
        .collect();
    let place = |x: &TaskTarget| format!("the {} in the {}", x.category, room_phrase(&x.room));
    let mut text = match rng.random_range(0..3) {
        0 => format!("go to {}", place(&t[0])),
        1 => format!("walk to {}", place(&t[0])),
        _ => format!("find {}", place(&t[0])),
    };
    for (i, x) in t.iter().enumerate().skip(1) {
        let glue = if i + 1 == t.len() && t.len() > 2 {
            ", and finally "
        } else {
            pick(rng, &[", then ", ", after that "])
        };
        text.push_str(glue);
        text.push_str(&format!(
            "{} {}",
            pick(rng, &["go to", "visit", "find"]),
            place(x)
        ));
    }
    (capitalise(&text), subtasks)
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

type Rollout = (Vec<Trial>, Vec<AgentState>, Vec<usize>, Vec<f64>);

/// Runs the expert from `start` through every target; each trial must contain at least one move.
pub fn rollout(
    world: &World,
    fields: &[std::sync::Arc<crate::geodesic::DistanceField>],
    finishes: &[expert::Finish],
    start: AgentState,
) -> anyhow::Result<Rollout> {
    let g = &world.house.grid;
    let radius = world.house.params.agent_radius;
    let mut trials = Vec::new();
    let mut states = vec![start];
    let mut stages = vec![0];
    let mut geo = Vec::new();
    let mut cur = start;
    let mut moves = 0usize;
    let rec = |s: &AgentState| -> ([f64; 3], i32) { ([s.x, 0.0, s.z], s.yaw) };
    for (j, f) in fields.iter().enumerate() {
        let mut t = Trial {
            pos: Vec::new(),
            yaw: Vec::new(),
            action: Vec::new(),
        };
        if j == 0 {
            let (p, y) = rec(&start);
            t.pos.push(p);
            t.yaw.push(y);
            t.action.push(Action::Stop);
        }
        let d0 = f.at(g, cur.x, cur.z);
        if !d0.is_finite() {
            bail!("target {j} unreachable");
        }
        geo.push(d0);
        let mut m = 0;
        loop {
            let a = expert::next_action(g, f, radius, cur, &finishes[j]);
            if a == Action::Stop {
                if f.at(g, cur.x, cur.z) >= finishes[j].radius {
                    bail!("expert gave up on target {j}");
                }
                let (p, y) = rec(&cur);
                t.pos.push(p);
                t.yaw.push(y);
                t.action.push(Action::Stop);
                states.push(cur);
                stages.push(j);
                break;
            }
            cur = step(g, cur, a).state;
            m += 1;
            moves += 1;
            if moves > MAX_EXPERT_STEPS {
                bail!("expert exceeded {MAX_EXPERT_STEPS} steps");
            }
            let (p, y) = rec(&cur);
            t.pos.push(p);
            t.yaw.push(y);
            t.action.push(a);
            states.push(cur);
            stages.push(j);
        }
        if m == 0 {
            bail!("target {j} needs no move");
        }
        trials.push(t);
    }
    Ok((trials, states, stages, geo))
}

/// A step-by-step instruction for one segment, from its actions and the rooms passed
/// ("Turn left, walk through the hall into the kitchen, and finally go straight to the sink.").
pub fn step_instruction(
    rng: &mut ChaCha8Rng,
    actions: &[Action],
    rooms: &[String],
    target: &str,
) -> String {
    // Runs of equal actions with the room at the run's end.
    let mut runs: Vec<(Action, usize, String, String)> = Vec::new();
    for (i, &a) in actions.iter().enumerate() {
        if a == Action::Stop {
            continue;
        }
        let room = rooms.get(i).cloned().unwrap_or_default();
        let before = if i > 0 {
            rooms.get(i - 1).cloned().unwrap_or_default()
        } else {
            room.clone()
        };
        match runs.last_mut() {
            Some(r) if r.0 == a => {
                r.1 += 1;
                r.3 = room;
            }
            _ => runs.push((a, 1, before, room)),
        }
    }
    let mut parts: Vec<String> = Vec::new();
    let last_fwd = runs.iter().rposition(|r| r.0 == Action::MoveForward);
    for (i, (a, n, from, to)) in runs.iter().enumerate() {
        let dir = if *a == Action::TurnLeft {
            "left"
        } else {
            "right"
        };
        let p = match a {
            Action::TurnLeft | Action::TurnRight => match n {
                1 => format!("turn slightly {dir}"),
                2 | 3 => format!("turn {dir}"),
                4 | 5 => format!("turn sharply {dir}"),
                _ => "turn around".to_string(),
            },
            _ => {
                if Some(i) == last_fwd {
                    continue;
                }
                if from != to && !to.is_empty() {
                    let (f, t) = (room_phrase(from), room_phrase(to));
                    match rng.random_range(0..3) {
                        0 => format!("walk through the {f} into the {t}"),
                        1 => format!("leave the {f} and enter the {t}"),
                        _ => format!("go forward into the {t}"),
                    }
                } else if *n <= 2 {
                    continue;
                } else {
                    let m = *n as f64 * 0.25;
                    let here = room_phrase(to);
                    match rng.random_range(0..3) {
                        0 => format!("move forward about {m:.0} meters"),
                        1 => format!("walk straight across the {here}"),
                        _ => format!("go straight ahead through the {here}"),
                    }
                }
            }
        };
        parts.push(p);
    }
    // Keep it readable: at most 5 steps before the final approach.
    if parts.len() > 5 {
        let keep_tail = parts.split_off(parts.len() - 3);
        parts.truncate(2);
        parts.extend(keep_tail);
    }
    let fin = pick(
        rng,
        &[
            "finally go straight to the",
            "and finally walk up to the",
            "then stop next to the",
        ],
    );
    let mut s = parts.join(", ");
    if s.is_empty() {
        s = format!("go straight to the {target}");
    } else {
        s = format!("{s}, {fin} {target}");
    }
    capitalise(&s) + "."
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

    #[test]
    fn step_instructions_read_naturally() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let a = [
            Action::TurnLeft,
            Action::TurnLeft,
            Action::MoveForward,
            Action::MoveForward,
            Action::MoveForward,
            Action::MoveForward,
            Action::TurnRight,
            Action::MoveForward,
            Action::Stop,
        ];
        let rooms: Vec<String> = [
            "Hall", "Hall", "Hall", "Hall", "Kitchen", "Kitchen", "Kitchen", "Kitchen", "Kitchen",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        let s = step_instruction(&mut rng, &a, &rooms, "sink");
        assert!(s.starts_with("Turn left"), "{s}");
        assert!(s.contains("kitchen") && s.ends_with("sink."), "{s}");
    }
}
