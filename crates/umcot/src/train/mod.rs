//! Training: the optimizer and schedule, the losses, Algorithm 1 (cross-mode aligned joint
//! training) and its ablation variants.

pub mod algorithm;
pub mod bench;
pub mod bounds;
pub mod checkpoint;
pub mod dist;
pub mod guard;
pub mod loss;
pub mod optim;
pub mod plots;
pub mod rundir;
pub mod trainer;

pub use algorithm::{
    train_iteration, Alignment, BranchModel, BranchTargets, IterationStats, ModeBatch, StepSettings,
};
pub use optim::{AdamW, AdamWConfig, CosineSchedule, Grads};
pub use plots::write_plots;
pub use trainer::{
    train, train_with, DataConfig, RunOptions, TrainConfig, TrainReport, TrainSettings,
};
