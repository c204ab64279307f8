//! Writing the LH-VLN layout (used by the embedded simulator's generator). Every file is written
//! atomically; directories are created as needed.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};

use super::episode_task::{EpisodeFile, StepTask};
use super::io::{write_json, write_json_gz, write_views};
use super::names::{instruction_dir_name, step_task_file_name, StepFolder};
use super::task::{TaskConfig, TaskRecord};
use crate::env::{Action, Views};

/// Name of the side file with simulator metadata in `success/trial_1/`; LH-VLN tools ignore it.
pub const META_FILE: &str = "fantasyvln_meta.json";

/// The trial folder of a task directory: `<task dir>/success/trial_1`.
pub fn trial_dir(task_dir: &Path) -> PathBuf {
    task_dir.join("success").join("trial_1")
}

/// The task directory `root/task/<batch>/<n>/<instruction>` (relative path returned too).
pub fn task_dir(
    root: &Path,
    batch: &str,
    num_subtasks: usize,
    instruction: &str,
) -> (PathBuf, String) {
    let rel = format!(
        "task/{batch}/{num_subtasks}/{}",
        instruction_dir_name(instruction)
    );
    (root.join(&rel), rel)
}

/// Writes `config.json` and returns the task directory.
pub fn write_config(root: &Path, batch: &str, config: &TaskConfig) -> anyhow::Result<PathBuf> {
    let n = config.targets().context("config to write")?.len();
    if !(1..=9).contains(&n) {
        bail!("config to write has {n} Move_to subtasks");
    }
    let (dir, _) = task_dir(root, batch, n, &config.task_instruction);
    write_json(&dir.join("config.json"), config)?;
    Ok(dir)
}

/// Writes `success/trial_1/task.json` after validating it.
pub fn write_task_record(task_dir: &Path, record: &TaskRecord) -> anyhow::Result<()> {
    record.validate().context("task.json to write")?;
    write_json(&trial_dir(task_dir).join("task.json"), record)
}

/// The step folders the generator writes for an expert trajectory, one per state in order:
/// the dummy `-1_stop`, then one per action; a `stop` shares the index of the move before it.
pub fn step_folders_for(record: &TaskRecord) -> Vec<StepFolder> {
    let mut out = Vec::with_capacity(record.num_states());
    let mut step: i64 = -1;
    let mut first = true;
    for (k, trial) in record.trials.iter().enumerate() {
        let target = record.object.get(k).map(String::as_str).unwrap_or("");
        for &action in &trial.action {
            if first {
                first = false;
            } else if action != Action::Stop {
                step += 1;
            }
            out.push(StepFolder::new(step, action, target));
        }
    }
    out
}

/// Writes the three views of one step into `success/trial_1/<folder>/`; returns that folder.
pub fn write_step(task_dir: &Path, folder: &StepFolder, views: &Views) -> anyhow::Result<PathBuf> {
    let dir = trial_dir(task_dir).join(folder.name());
    write_views(&dir, views)?;
    Ok(dir)
}

/// Writes the simulator's side file `success/trial_1/fantasyvln_meta.json`.
pub fn write_meta(task_dir: &Path, meta: &super::meta::TaskMeta) -> anyhow::Result<()> {
    write_json(&trial_dir(task_dir).join(META_FILE), meta)
}

/// Writes `root/step_task/<batch>/<instruction[:100]>.json`; returns its path.
pub fn write_step_task(root: &Path, batch: &str, task: &StepTask) -> anyhow::Result<PathBuf> {
    task.validate().context("step task to write")?;
    let path = root
        .join("step_task")
        .join(batch)
        .join(step_task_file_name(&task.task_instruction));
    write_json(&path, task)?;
    Ok(path)
}

/// Writes `root/episode_task/<batch>.json.gz`; returns its path.
pub fn write_episode_file(root: &Path, batch: &str, file: &EpisodeFile) -> anyhow::Result<PathBuf> {
    let path = root.join("episode_task").join(format!("{batch}.json.gz"));
    write_json_gz(&path, file)?;
    Ok(path)
}
