//! Building the evaluable [`Episode`]s of a split: the LH tasks (from their folders, or from
//! `episode_task` when there are none) and the step-by-step tasks, checked against each other.

use std::collections::HashMap;

use anyhow::{bail, Context};

use super::super::episode_task::segments;
use super::super::writer::trial_dir;
use super::{scene_number, Dataset, Split, StepTaskEntry, TaskEntry};
use crate::episode::{Episode, EpisodeKind, Target};

impl Dataset {
    /// Builds the evaluable episodes of a split: LH tasks from the task folders (or, when there
    /// are none, from `episode_task`), then, if `with_step_tasks`, the step-by-step tasks.
    pub fn episodes(&self, split: Split, with_step_tasks: bool) -> anyhow::Result<Vec<Episode>> {
        let tasks = self.lh_tasks(split)?;
        let mut gt_from_files: HashMap<(String, String), Vec<u32>> = HashMap::new();
        let mut out = Vec::new();
        if tasks.is_empty() || tasks.iter().any(|t| t.record.is_none()) {
            for (batch, file) in self.episode_files()? {
                for (key, entry) in file.entries {
                    let c = &entry.lh_task.config;
                    let gt = entry.lh_task.gt_step().with_context(|| {
                        format!("episode_task/{batch}.json.gz, episode {key:?}")
                    })?;
                    gt_from_files.insert((c.scene.clone(), c.task_instruction.clone()), gt.clone());
                    if tasks.is_empty() && split.contains(scene_number(&c.scene)?) {
                        let targets = c.targets().with_context(|| {
                            format!("episode_task/{batch}.json.gz, episode {key:?}")
                        })?;
                        out.push(Episode {
                            id: format!("{batch}/{key}"),
                            kind: EpisodeKind::Lh,
                            robot: c.robot,
                            scene: c.scene.clone(),
                            instruction: c.task_instruction.clone(),
                            targets,
                            gt_step: gt,
                            start: None,
                            expert_actions: None,
                            task_dir: None,
                        });
                    }
                }
            }
        }
        let mut by_traj: HashMap<String, &TaskEntry> = HashMap::new();
        for t in &tasks {
            out.push(lh_episode(t, &gt_from_files)?);
            by_traj.insert(format!("{}/success/trial_1", t.rel_dir), t);
        }
        if with_step_tasks {
            for s in self.step_tasks(split)? {
                out.push(step_episode(&s, &by_traj)?);
            }
        }
        Ok(out)
    }
}

fn lh_episode(
    t: &TaskEntry,
    gt_from_files: &HashMap<(String, String), Vec<u32>>,
) -> anyhow::Result<Episode> {
    let cfg_path = t.dir.join("config.json");
    let targets = t
        .config
        .targets()
        .with_context(|| format!("in {}", cfg_path.display()))?;
    let (gt_step, start, expert) = match &t.record {
        Some(r) => {
            let rt = r.targets();
            for (a, b) in rt.iter().zip(&targets) {
                if a.category != b.category || a.region != b.region {
                    bail!(
                        "{}: target {}_{} disagrees with config.json's {}_{}",
                        trial_dir(&t.dir).join("task.json").display(),
                        a.category,
                        a.region,
                        b.category,
                        b.region
                    );
                }
            }
            (r.gt_step(), r.start_pose(), Some(r.expert_actions()))
        }
        None => {
            let gt = gt_from_files
                .get(&(t.config.scene.clone(), t.config.task_instruction.clone()))
                .cloned()
                .with_context(|| {
                    format!(
                        "{}: no success/trial_1/task.json and no episode_task entry to take gt_step from",
                        t.dir.display()
                    )
                })?;
            (gt, None, None)
        }
    };
    if gt_step.len() != targets.len() {
        bail!(
            "{}: gt_step has {} entries for {} targets",
            t.dir.display(),
            gt_step.len(),
            targets.len()
        );
    }
    Ok(Episode {
        id: t.episode_id(),
        kind: EpisodeKind::Lh,
        robot: t.config.robot,
        scene: t.config.scene.clone(),
        instruction: t.config.task_instruction.clone(),
        targets,
        gt_step,
        start,
        expert_actions: expert,
        task_dir: Some(t.rel_dir.clone()),
    })
}

fn step_episode(
    s: &StepTaskEntry,
    by_traj: &HashMap<String, &TaskEntry>,
) -> anyhow::Result<Episode> {
    let st = &s.task;
    let path = s.path.display();
    // The trajectory path may be given relative to the data root or with a leading `data/..`.
    let rel = st
        .trajectory_path
        .find("task/")
        .map(|i| st.trajectory_path[i..].trim_end_matches('/').to_string())
        .unwrap_or_else(|| st.trajectory_path.clone());
    let lh = by_traj.get(&rel);
    let region_name = lh
        .and_then(|t| t.record.as_ref())
        .and_then(|r| {
            r.region
                .iter()
                .position(|x| *x == st.region[0])
                .map(|i| r.region_name[i].clone())
        })
        .unwrap_or_default();
    let expert = lh.and_then(|t| t.record.as_ref()).and_then(|r| {
        segments(r)
            .into_iter()
            .find(|g| g.start == st.start && g.end == st.end)
            .map(|g| g.actions)
    });
    let stem = s
        .path
        .file_stem()
        .with_context(|| format!("{path}: no file name"))?
        .to_string_lossy();
    Ok(Episode {
        id: format!("step/{}/{stem}", s.batch),
        kind: EpisodeKind::Step,
        robot: st.robot,
        scene: st.scene.clone(),
        instruction: st.task_instruction.clone(),
        targets: vec![Target {
            category: st.target[0].clone(),
            region: st.region[0].clone(),
            region_name,
        }],
        gt_step: st.gt_step(),
        start: Some(st.start_pose()),
        expert_actions: expert,
        task_dir: lh.map(|t| t.rel_dir.clone()),
    })
}
