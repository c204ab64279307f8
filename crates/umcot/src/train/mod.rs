//! Training: the optimizer and schedule, the losses, Algorithm 1 (cross-mode aligned joint
//! training) and its ablation variants, and the run around them: `config` (`train.toml`),
//! `runloop` (state, order, progress and the loop that training and pretraining share),
//! `checkpoint` (checkpoint directories and what goes in them), `rundir` (locks, `run.json`,
//! resuming), `frames` and `batching` (the model's inputs), `trainer` (`fantasyvln train`).

pub mod algorithm;
mod batching;
pub mod bench;
pub mod bounds;
pub mod checkpoint;
pub mod config;
pub mod dist;
mod frames;
pub mod guard;
pub mod loss;
pub mod optim;
pub mod plots;
pub mod rundir;
pub mod runloop;
pub mod trainer;

pub use algorithm::{
    train_iteration, Alignment, BranchModel, BranchTargets, IterationStats, ModeBatch, StepSettings,
};
pub use config::{DataConfig, TrainConfig, TrainSettings};
pub use optim::{AdamW, AdamWConfig, CosineSchedule, Grads};
pub use plots::write_plots;
pub use runloop::{RunOptions, RunState};
pub use trainer::{train, train_with, StepRecord, TrainReport};
