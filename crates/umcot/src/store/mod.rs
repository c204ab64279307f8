//! The sample store: what `prepare` writes and the trainer reads fast.
//!
//! A directory holding
//! - `manifest.json`: version, source dataset, split, VAR scales and tokenizer, image size,
//!   annotator, augmentation settings, counts (rewritten atomically: temp file + rename);
//! - `samples.jsonl`: append-only, one [`Sample`] per line (fsynced after each trajectory);
//! - `images/<2 hex>/<sha256>.png`: every view used, resized once to the training resolution
//!   (`image_size` x `image_size`, bicubic; 224 by default, 0 keeps the source size), stored once
//!   per content hash (the SHA-256 of the source view's RGB pixels and size);
//! - `var_cache.jsonl`, `tcot_cache.jsonl`, `failures.jsonl`: the resumable caches and the log
//!   of slices or trajectories that could not be prepared.
//!
//! A crashed `prepare` leaves at most a torn last line, which [`repair_jsonl_tail`] cuts on the
//! next open; slices already in `samples.jsonl` are never prepared twice. The one exception is
//! a sample whose T-CoT annotation failed: `--retry-failed` appends a re-annotated copy, and on
//! reading the last line of an id wins (in the place of the first).
//!
//! The files: `manifest` (the manifest and its counts), `sample` (one stored sample and the
//! prompt and answer it renders), `read` (the store opened for reading), `write` (the store
//! opened for writing, fresh or resumed) and `jsonl` (the append-only logs and the repair of a
//! torn last line); this one holds the layout's names and limits.

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};

mod jsonl;
mod manifest;
mod read;
mod sample;
mod write;

pub use jsonl::{repair_jsonl_tail, JsonlAppender};
pub use manifest::{Counts, Manifest};
pub use read::SampleStore;
pub use sample::{ImageRef, Sample};
pub use write::StoreWriter;

/// Version of the store layout written in the manifest.
pub const STORE_VERSION: u32 = 1;

/// Largest side of a stored image (`prepare --image-size`, a manifest's `image_size`).
pub const MAX_IMAGE_SIZE: u32 = 2048;

/// Checks a stored-image side: 0 (keep the source size) or 16..=[`MAX_IMAGE_SIZE`]; the error
/// names `what` (the flag or the file's field) and the value.
pub fn check_image_size(size: u32, what: &str) -> Result<()> {
    if size != 0 && !(16..=MAX_IMAGE_SIZE).contains(&size) {
        bail!("{what} = {size} is out of range (0 = source size, or 16..={MAX_IMAGE_SIZE} pixels)");
    }
    Ok(())
}

/// File names inside a store.
pub const MANIFEST: &str = "manifest.json";
/// The samples file.
pub const SAMPLES: &str = "samples.jsonl";
/// The VAR token cache.
pub const VAR_CACHE: &str = "var_cache.jsonl";
/// The T-CoT annotation cache.
pub const TCOT_CACHE: &str = "tcot_cache.jsonl";
/// The failure log.
pub const FAILURES: &str = "failures.jsonl";

/// Path of the stored image of `hash` under `dir`.
pub fn image_path(dir: &Path, hash: &str) -> PathBuf {
    dir.join("images")
        .join(&hash[..2.min(hash.len())])
        .join(format!("{hash}.png"))
}

/// Writes `bytes` to `path` atomically (the workspace's one helper, [`durable::write_atomic`]).
pub use durable::write_atomic;
