//! The LH-VLN on-disk format: typed `config.json` / `task.json` / step-task / episode-task files,
//! step-folder names, a reader for a dataset directory and atomic writers.

pub mod dataset;
pub mod episode_task;
pub mod io;
pub mod meta;
pub mod names;
pub mod task;
pub mod writer;

pub use dataset::{scene_number, Dataset, Split, StepTaskEntry, TaskEntry, TrajStep};
pub use episode_task::{segments, EpisodeEntry, EpisodeFile, LhTask, Segment, StepTask};
pub use meta::{TaskMeta, META_SCHEMA};
pub use names::{
    format_move_to, format_region_label, instruction_dir_name, parse_move_to, parse_region_label,
    sort_step_folders, step_task_file_name, StepFolder,
};
pub use task::{Extra, TaskConfig, TaskRecord, Trial};
pub use writer::{
    step_folders_for, task_dir, trial_dir, write_config, write_episode_file, write_meta,
    write_step, write_step_task, write_task_record, META_FILE,
};
