//! Model-level behaviour: config layouts, weight name layouts and dtypes, bad input, M-RoPE
//! indices, window layout, KV cache with prefix reuse, generation modes, differentiable forward.
//!
//! The files: `support` (the tiny fixture, its model and logits, copies of its checkpoint),
//! `config`, `weights` (key layouts, shards, a tied head), `dtypes`, `vision` (image sizes and
//! window layout), `rope`, `kv_cache` (prefix reuse, chunked attention), `generation`, `forward`.

#[path = "../common/mod.rs"]
mod common;
mod config;
mod dtypes;
mod forward;
mod generation;
mod kv_cache;
mod rope;
mod support;
mod vision;
mod weights;
