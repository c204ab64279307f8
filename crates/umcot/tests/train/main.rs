//! The trainer on the tiny Qwen2.5-VL architecture over a synthetic sample store: resuming
//! reproduces an uninterrupted run, the paper's alignment term falls, and checkpoints load into
//! the policy agent.
//!
//! The files: `support` (the synthetic store, the config and the metrics readers), `resume`
//! (interrupted runs, `cot_every`, `mirror`), `alignment` (the paper's alignment term),
//! `policy` (checkpoints driving the policy agent), `reliability` (refusals, damaged
//! checkpoints, divergence) and `data_parallel` (ranks over loopback TCP).

mod alignment;
mod data_parallel;
mod policy;
mod reliability;
mod resume;
mod support;
