//! Reading an LH-VLN dataset directory (`task/`, `step_task/`, `episode_task/`) and building
//! evaluable [`Episode`](crate::episode::Episode)s, split by scene (train < 700, val 700-799,
//! test >= 800).
//!
//! The files: `split` (the scene splits), `episodes` (building the episodes); this one holds
//! the directory's listing and the reading of its task folders, trajectories and task files.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use rayon::prelude::*;

use super::episode_task::{EpisodeFile, StepTask};
use super::io::{read_json, read_json_gz};
use super::names::StepFolder;
use super::task::{TaskConfig, TaskRecord};
use super::writer::trial_dir;
use crate::env::Pose;

mod episodes;
mod split;

pub use split::{scene_number, Split};

/// One LH task folder `task/<batch>/<n>/<instruction>`.
#[derive(Debug, Clone)]
pub struct TaskEntry {
    /// `batch_N`.
    pub batch: String,
    /// The `{2,3,4}` level: number of navigation subtasks.
    pub num_subtasks: usize,
    /// Absolute task directory.
    pub dir: PathBuf,
    /// Directory relative to the dataset root (`task/batch_N/<n>/<instruction>`).
    pub rel_dir: String,
    /// `config.json`.
    pub config: TaskConfig,
    /// `success/trial_1/task.json`, when present.
    pub record: Option<TaskRecord>,
}

impl TaskEntry {
    /// The episode id: `<batch>/<n>/<instruction dir>`.
    pub fn episode_id(&self) -> String {
        self.rel_dir
            .strip_prefix("task/")
            .unwrap_or(&self.rel_dir)
            .to_string()
    }
}

/// One state of an expert trajectory on disk: a step folder with its pose.
#[derive(Debug, Clone)]
pub struct TrajStep {
    /// The parsed folder name.
    pub folder: StepFolder,
    /// Absolute folder path (holds `left.png`, `front.png`, `right.png`).
    pub dir: PathBuf,
    /// Pose of this state (from `task.json`).
    pub pose: Pose,
    /// The subtask (stage) this state belongs to.
    pub stage: usize,
}

/// A step-by-step task file.
#[derive(Debug, Clone)]
pub struct StepTaskEntry {
    /// `batch_N`.
    pub batch: String,
    /// Path of the JSON file.
    pub path: PathBuf,
    /// The task.
    pub task: StepTask,
}

/// An LH-VLN dataset directory.
#[derive(Debug, Clone)]
pub struct Dataset {
    root: PathBuf,
}

fn sorted_batches(dir: &Path, suffix: &str) -> anyhow::Result<Vec<(String, PathBuf)>> {
    if !dir.is_dir() {
        return Ok(Vec::new());
    }
    let mut out = Vec::new();
    for (name, path, _) in sorted_children(dir)? {
        let Some(stem) = name.strip_suffix(suffix) else {
            continue;
        };
        let Some(n) = stem
            .strip_prefix("batch_")
            .and_then(|n| n.parse::<u32>().ok())
        else {
            continue;
        };
        out.push((n, stem.to_string(), path));
    }
    out.sort();
    Ok(out.into_iter().map(|(_, s, p)| (s, p)).collect())
}

/// The entries of `dir` sorted by name, with whether each is a folder. Symbolic links are
/// followed (a linked task or step folder counts like a real one; a dangling link is an error
/// naming it), and a name that is not valid UTF-8 is an error naming it: ids are built from
/// names, so a lossy conversion could merge two folders into one id.
fn sorted_children(dir: &Path) -> anyhow::Result<Vec<(String, PathBuf, bool)>> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).with_context(|| format!("listing {}", dir.display()))? {
        let e = e.with_context(|| format!("listing {}", dir.display()))?;
        let path = e.path();
        let name = e.file_name().into_string().map_err(|raw| {
            anyhow::anyhow!(
                "{}: the name {:?} is not valid UTF-8 (rename it)",
                dir.display(),
                raw
            )
        })?;
        let ft = e
            .file_type()
            .with_context(|| format!("reading the type of {}", path.display()))?;
        let is_dir = if ft.is_symlink() {
            std::fs::metadata(&path)
                .with_context(|| format!("{}: a symbolic link to nothing", path.display()))?
                .is_dir()
        } else {
            ft.is_dir()
        };
        out.push((name, path, is_dir));
    }
    out.sort();
    Ok(out)
}

impl Dataset {
    /// Opens a dataset root; it must hold `task/` or `episode_task/`.
    pub fn open(root: impl AsRef<Path>) -> anyhow::Result<Dataset> {
        let root = root.as_ref().to_path_buf();
        if !root.join("task").is_dir() && !root.join("episode_task").is_dir() {
            bail!(
                "{} is not an LH-VLN dataset (no task/ or episode_task/ directory)",
                root.display()
            );
        }
        Ok(Dataset { root })
    }

    /// The dataset root.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Every LH task folder of the split (numeric batch order, then `n`, then name).
    pub fn lh_tasks(&self, split: Split) -> anyhow::Result<Vec<TaskEntry>> {
        let mut dirs = Vec::new();
        for (batch, bdir) in sorted_batches(&self.root.join("task"), "")? {
            for (n, ndir, is_dir) in sorted_children(&bdir)? {
                if !is_dir {
                    continue;
                }
                let num: usize = n.parse().with_context(|| {
                    format!(
                        "{}: expected a subtask-count folder 2, 3 or 4",
                        ndir.display()
                    )
                })?;
                for (name, tdir, is_dir) in sorted_children(&ndir)? {
                    if is_dir {
                        dirs.push((batch.clone(), num, format!("task/{batch}/{n}/{name}"), tdir));
                    }
                }
            }
        }
        let entries = dirs
            .into_par_iter()
            .map(|(batch, num, rel_dir, dir)| {
                let config: TaskConfig = read_json(&dir.join("config.json"))?;
                let n_targets = config
                    .targets()
                    .with_context(|| format!("in {}", dir.join("config.json").display()))?
                    .len();
                if n_targets != num {
                    bail!(
                        "{}: {n_targets} Move_to subtasks in a folder for {num}",
                        dir.join("config.json").display()
                    );
                }
                scene_number(&config.scene).with_context(|| {
                    format!("field \"Scene\" of {}", dir.join("config.json").display())
                })?;
                let rec_path = trial_dir(&dir).join("task.json");
                let record = if rec_path.is_file() {
                    let r: TaskRecord = read_json(&rec_path)?;
                    r.validate()
                        .with_context(|| format!("in {}", rec_path.display()))?;
                    if r.object.len() != num {
                        bail!(
                            "{}: {} targets, {num} expected",
                            rec_path.display(),
                            r.object.len()
                        );
                    }
                    Some(r)
                } else {
                    None
                };
                Ok(TaskEntry {
                    batch,
                    num_subtasks: num,
                    dir,
                    rel_dir,
                    config,
                    record,
                })
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        Ok(entries
            .into_iter()
            .filter(|e| split.contains(scene_number(&e.config.scene).unwrap_or(0)))
            .collect())
    }

    /// Step folders of a task in `(step, is_stop)` order; files (`task.json`, side files) are
    /// skipped, a folder whose name does not parse is an error naming it.
    pub fn step_folders(&self, task: &TaskEntry) -> anyhow::Result<Vec<(StepFolder, PathBuf)>> {
        let tdir = trial_dir(&task.dir);
        let mut out = Vec::new();
        for (name, path, is_dir) in sorted_children(&tdir)? {
            if !is_dir {
                continue;
            }
            let f = StepFolder::parse(&name).with_context(|| format!("in {}", tdir.display()))?;
            out.push((f, path));
        }
        out.sort_by_key(|(f, _)| f.sort_key());
        Ok(out)
    }

    /// The expert trajectory: step folders paired with the poses of `task.json`; the counts must
    /// agree and each folder must hold the three views.
    pub fn trajectory(&self, task: &TaskEntry) -> anyhow::Result<Vec<TrajStep>> {
        let record = task
            .record
            .as_ref()
            .with_context(|| format!("{}: no success/trial_1/task.json", task.dir.display()))?;
        let folders = self.step_folders(task)?;
        if folders.len() != record.num_states() {
            bail!(
                "{}: {} step folders but task.json has {} states",
                trial_dir(&task.dir).display(),
                folders.len(),
                record.num_states()
            );
        }
        check_folders_match(&trial_dir(&task.dir), &folders, record)?;
        let mut out = Vec::with_capacity(folders.len());
        let states = record
            .trials
            .iter()
            .enumerate()
            .flat_map(|(k, t)| (0..t.len()).map(move |i| (k, t.pose(i).expect("validated"))));
        for ((folder, dir), (stage, pose)) in folders.into_iter().zip(states) {
            for v in super::io::VIEW_FILES {
                if !dir.join(v).is_file() {
                    bail!("missing image {}", dir.join(v).display());
                }
            }
            out.push(TrajStep {
                folder,
                dir,
                pose,
                stage,
            });
        }
        Ok(out)
    }

    /// Step-task files of the split (by the scene of each task). A file whose name is not
    /// valid UTF-8 is an error naming it.
    pub fn step_tasks(&self, split: Split) -> anyhow::Result<Vec<StepTaskEntry>> {
        let mut files = Vec::new();
        for (batch, bdir) in sorted_batches(&self.root.join("step_task"), "")? {
            for (name, path, is_dir) in sorted_children(&bdir)? {
                if !is_dir && name.ends_with(".json") {
                    files.push((batch.clone(), path));
                }
            }
        }
        let all = files
            .into_par_iter()
            .map(|(batch, path)| {
                let task: StepTask = read_json(&path)?;
                task.validate()
                    .with_context(|| format!("in {}", path.display()))?;
                let n = scene_number(&task.scene)
                    .with_context(|| format!("field \"Scene\" of {}", path.display()))?;
                Ok((n, StepTaskEntry { batch, path, task }))
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        Ok(all
            .into_iter()
            .filter(|(n, _)| split.contains(*n))
            .map(|(_, e)| e)
            .collect())
    }

    /// Every `episode_task/batch_N.json.gz`, in batch order.
    pub fn episode_files(&self) -> anyhow::Result<Vec<(String, EpisodeFile)>> {
        sorted_batches(&self.root.join("episode_task"), ".json.gz")?
            .into_iter()
            .map(|(b, p)| Ok((b, read_json_gz(&p)?)))
            .collect()
    }
}

/// Each step folder must carry the step and the action `task.json` gives its state (the
/// actions are taken from `task.json`; a folder that contradicts it is an error naming both).
fn check_folders_match(
    dir: &Path,
    folders: &[(StepFolder, PathBuf)],
    record: &TaskRecord,
) -> anyhow::Result<()> {
    let expected = super::writer::step_folders_for(record);
    for ((got, path), want) in folders.iter().zip(&expected) {
        if got.step != want.step || got.action != want.action {
            bail!(
                "{}: step folder {:?} says step {} action {:?}, but task.json gives this state \
                 step {} action {:?} (expected a folder named {:?})",
                dir.display(),
                path.file_name().unwrap_or_default(),
                got.step,
                got.action.name(),
                want.step,
                want.action.name(),
                want.name()
            );
        }
    }
    Ok(())
}
