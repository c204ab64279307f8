//! Dataset generation (`fantasyvln sim gen`): houses per scene, tasks per house, the expert's
//! trajectories rendered step by step and written in the LH-VLN layout through `lhvln::format`,
//! plus the side file `success/trial_1/fantasyvln_meta.json` ([`TaskMeta`]). Tasks are
//! generated and rendered in parallel with rayon; every byte is a pure function of the
//! parameters (same seed, same bytes).

use std::collections::{BTreeMap, HashSet};
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use lhvln::format::{
    segments, step_folders_for, task_dir, write_config, write_episode_file, write_meta, write_step,
    write_step_task, write_task_record, EpisodeEntry, EpisodeFile, LhTask, StepTask,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::catalog::fnv1a;
use crate::house::Preset;
use crate::render::Visibility;
use crate::scene::{SimParams, GENERATOR};
use crate::taskgen::{self, GenTask};
use crate::world::World;

/// The side file's types are the benchmark format's ([`lhvln::format::meta`]): one definition
/// for this writer and the method's reader.
pub use lhvln::format::meta::{
    ObjectMeta, ObjectVis, RoomMeta, RoomVis, StepMeta, TaskMeta, ViewMeta, ViewsMeta, META_SCHEMA,
};

fn round3(v: f64) -> f64 {
    (v * 1000.0).round() / 1000.0
}

fn view_meta(world: &World, v: &Visibility, size: u32) -> ViewMeta {
    let min = (size * size / 2000).max(20);
    let h = &world.house;
    let mut rooms: Vec<RoomVis> = v
        .room_pixels
        .iter()
        .enumerate()
        .filter(|(_, &p)| p >= min)
        .map(|(r, &p)| RoomVis {
            region: r.to_string(),
            name: h.rooms[r].label.clone(),
            pixels: p,
        })
        .collect();
    rooms.sort_by(|a, b| b.pixels.cmp(&a.pixels).then(a.region.cmp(&b.region)));
    let mut objects: Vec<ObjectVis> = v
        .object_pixels
        .iter()
        .enumerate()
        .filter(|(_, &p)| p >= min)
        .map(|(i, &p)| ObjectVis {
            id: i,
            category: h.objects[i].category.clone(),
            region: h.objects[i].room.to_string(),
            pixels: p,
            distance: round3(v.object_distance[i] as f64),
        })
        .collect();
    objects.sort_by(|a, b| b.pixels.cmp(&a.pixels).then(a.id.cmp(&b.id)));
    ViewMeta { rooms, objects }
}

/// Most scenes one dataset may hold.
pub const MAX_SCENES: usize = 10_000;
/// Most tasks generated per scene.
pub const MAX_TASKS_PER_SCENE: usize = 1_000;

/// Options of a generation run.
#[derive(Debug, Clone)]
pub struct GenOptions {
    /// Number of scenes.
    pub scenes: usize,
    /// Tasks per scene.
    pub tasks_per_scene: usize,
    /// Dataset seed.
    pub seed: u64,
    /// View size in pixels.
    pub size: u32,
    /// House preset.
    pub preset: Preset,
}

/// What a generation run produced.
#[derive(Debug, Clone, Default)]
pub struct GenSummary {
    /// Scenes.
    pub scenes: usize,
    /// LH tasks.
    pub tasks: usize,
    /// Step tasks.
    pub step_tasks: usize,
    /// Step folders (states) written.
    pub steps: usize,
    /// PNG images written.
    pub images: usize,
    /// Wall-clock seconds.
    pub seconds: f64,
}

struct Planned {
    scene_idx: usize,
    batch: &'static str,
    rel_dir: String,
    seed: u64,
    task: GenTask,
}

fn task_seed(params: &SimParams, scene: &str, i: usize, attempt: usize) -> u64 {
    fnv1a(&format!(
        "{GENERATOR}/{}/task/{}/{scene}/{i}/{attempt}",
        params.version, params.seed
    ))
}

/// Generates a dataset under `root`. `progress` is called with the number of tasks finished
/// (from worker threads).
pub fn generate(
    root: &Path,
    opts: &GenOptions,
    progress: &(dyn Fn(usize) + Sync),
) -> anyhow::Result<GenSummary> {
    let t0 = Instant::now();
    anyhow::ensure!(
        (1..=MAX_SCENES).contains(&opts.scenes),
        "--scenes = {} is out of range (1..={MAX_SCENES})",
        opts.scenes
    );
    anyhow::ensure!(
        opts.tasks_per_scene <= MAX_TASKS_PER_SCENE,
        "--tasks-per-scene = {} is out of range (0..={MAX_TASKS_PER_SCENE})",
        opts.tasks_per_scene
    );
    crate::scene::check_view_size(opts.size, "--size")?;
    let params = SimParams::new(
        opts.preset,
        opts.seed,
        opts.size,
        opts.scenes,
        opts.tasks_per_scene,
    );
    std::fs::create_dir_all(root).with_context(|| format!("creating {}", root.display()))?;
    params.write(root)?;
    // Houses in parallel.
    let worlds: Vec<Arc<World>> = params
        .scenes
        .par_iter()
        .map(|s| params.house(s).map(|h| Arc::new(World::new(h))))
        .collect::<anyhow::Result<_>>()?;
    // Plan tasks in parallel (first attempt each), then resolve name clashes in order.
    let jobs: Vec<(usize, usize)> = (0..params.scenes.len())
        .flat_map(|s| (0..opts.tasks_per_scene).map(move |i| (s, i)))
        .collect();
    let first: Vec<anyhow::Result<GenTask>> = jobs
        .par_iter()
        .map(|&(s, i)| {
            let scene = &params.scenes[s];
            taskgen::generate(&worlds[s], scene, task_seed(&params, scene, i, 0))
        })
        .collect();
    let mut planned: Vec<Planned> = Vec::new();
    let mut used: HashSet<String> = HashSet::new();
    for (&(s, i), res) in jobs.iter().zip(first) {
        let scene = &params.scenes[s];
        let batch = SimParams::batch_of(scene)?;
        let mut attempt = 0;
        let mut res = res;
        loop {
            let task = res?;
            let seed = task_seed(&params, scene, i, attempt);
            let (_, rel) = task_dir(
                root,
                batch,
                task.targets.len(),
                &task.config.task_instruction,
            );
            if used.insert(rel.clone()) {
                planned.push(Planned {
                    scene_idx: s,
                    batch,
                    rel_dir: rel,
                    seed,
                    task,
                });
                break;
            }
            attempt += 1;
            anyhow::ensure!(
                attempt < 50,
                "could not find a unique instruction in scene {scene}"
            );
            res = taskgen::generate(&worlds[s], scene, task_seed(&params, scene, i, attempt));
        }
    }
    // Render and write every task in parallel.
    let done = std::sync::atomic::AtomicUsize::new(0);
    let outputs: Vec<(usize, Vec<StepTask>)> = planned
        .par_iter()
        .map(|p| {
            let r = write_task(root, &params, &worlds[p.scene_idx], p);
            let n = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            progress(n);
            r
        })
        .collect::<anyhow::Result<_>>()?;
    // Step tasks and episode files in order (names are unique per batch: first one wins).
    let mut files: BTreeMap<&str, EpisodeFile> = BTreeMap::new();
    let mut step_names: HashSet<(String, String)> = HashSet::new();
    let mut summary = GenSummary {
        scenes: params.scenes.len(),
        tasks: planned.len(),
        ..Default::default()
    };
    for (p, (states, st)) in planned.iter().zip(outputs) {
        summary.steps += states;
        let mut kept = Vec::new();
        for t in st {
            let name = lhvln::format::step_task_file_name(&t.task_instruction);
            if step_names.insert((p.batch.to_string(), name)) {
                write_step_task(root, p.batch, &t)?;
                kept.push(t);
            }
        }
        summary.step_tasks += kept.len();
        let file = files.entry(p.batch).or_default();
        let key = format!("episode_{}", file.entries.len());
        let lh = LhTask::new(p.task.config.clone(), &p.task.record.gt_step());
        file.entries.push((
            key,
            EpisodeEntry {
                lh_task: lh,
                st_task: kept,
            },
        ));
    }
    for (batch, file) in &files {
        write_episode_file(root, batch, file)?;
    }
    summary.images = summary.steps * 3;
    summary.seconds = t0.elapsed().as_secs_f64();
    Ok(summary)
}

/// Writes one task (config, record, step folders, side file); returns the number of states
/// and its step tasks.
fn write_task(
    root: &Path,
    params: &SimParams,
    world: &World,
    p: &Planned,
) -> anyhow::Result<(usize, Vec<StepTask>)> {
    let t = &p.task;
    let dir = write_config(root, p.batch, &t.config)?;
    write_task_record(&dir, &t.record)?;
    let folders = step_folders_for(&t.record);
    anyhow::ensure!(
        folders.len() == t.states.len(),
        "internal: folder count differs from states"
    );
    let fields = t
        .targets
        .iter()
        .map(|x| world.field(&x.category, &x.region.to_string()))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let h = &world.house;
    let mut steps = Vec::with_capacity(folders.len());
    let mut rooms_along = Vec::with_capacity(folders.len());
    for ((folder, s), &stage) in folders.iter().zip(&t.states).zip(&t.stages) {
        let mut vis: [Visibility; 3] = Default::default();
        let views = world.views(s, t.config.robot, params.size, Some(&mut vis));
        write_step(&dir, folder, &views)?;
        let room = h.room_at(s.x, s.z);
        rooms_along.push(room.map(|r| h.rooms[r].label.clone()).unwrap_or_default());
        let [l, f, r] = &vis;
        steps.push(StepMeta {
            folder: folder.name(),
            stage,
            region: room.map(|r| r.to_string()),
            room: room.map(|r| h.rooms[r].label.clone()),
            distance: round3(world.distance(&fields[stage], s)),
            views: ViewsMeta {
                left: view_meta(world, l, params.size),
                front: view_meta(world, f, params.size),
                right: view_meta(world, r, params.size),
            },
        });
    }
    let meta = TaskMeta {
        schema: META_SCHEMA.into(),
        scene: t.config.scene.clone(),
        robot: t.config.robot,
        size: params.size,
        rooms: h
            .rooms
            .iter()
            .map(|r| RoomMeta {
                region: r.id.to_string(),
                name: r.label.clone(),
            })
            .collect(),
        objects: h
            .objects
            .iter()
            .map(|o| {
                let (cx, cz) = o.foot.center();
                ObjectMeta {
                    id: o.id,
                    category: o.category.clone(),
                    region: o.room.to_string(),
                    center: [round3(cx), round3(o.z0), round3(cz)],
                    height: round3(o.z1 - o.z0),
                }
            })
            .collect(),
        steps,
    };
    write_meta(&dir, &meta)?;
    // Step tasks: one per subtask segment longer than 5 steps (`split_traj`).
    let mut out = Vec::new();
    let traj_path = format!("{}/success/trial_1", p.rel_dir);
    // State index of global move s is s + 1 + (number of stops before it); map via folders.
    for seg in segments(&t.record) {
        if seg.end - seg.start < 5 {
            continue;
        }
        let idx: Vec<usize> = folders
            .iter()
            .enumerate()
            .filter(|(_, f)| {
                f.step >= seg.start && f.step <= seg.end && f.action != lhvln::Action::Stop
            })
            .map(|(i, _)| i)
            .collect();
        let rooms: Vec<String> = idx.iter().map(|&i| rooms_along[i].clone()).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(p.seed ^ (0x57e9 + seg.stage as u64));
        let target = &t.targets[seg.stage];
        let text = taskgen::step_instruction(&mut rng, &seg.actions, &rooms, &target.category);
        out.push(StepTask {
            trajectory_path: traj_path.clone(),
            start: seg.start,
            end: seg.end,
            robot: t.config.robot,
            scene: t.config.scene.clone(),
            target: vec![target.category.clone()],
            region: vec![target.region.to_string()],
            start_pos: seg.start_pose.position,
            start_yaw: seg.start_pose.yaw_deg,
            task_instruction: text,
            extra: Default::default(),
        });
    }
    Ok((t.states.len(), out))
}
