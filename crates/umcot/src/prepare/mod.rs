//! The `prepare` pipeline: dataset -> slices -> augmentation -> T-CoT -> V-CoT -> sample store.
//!
//! Works one trajectory at a time (rayon inside for image decoding, hashing and resizing), so
//! memory stays bounded and every trajectory's samples land in one fsynced append: an
//! interrupted run resumes where it stopped, and annotations already paid for come from the
//! cache. Slice ids are content-derived (`<sha256(task_dir)[..12]>-<current>-<end>`, folder
//! positions in `(step, is_stop)` order; augmented copies add `-a1`, `-a2`), so a rerun finds
//! the same ids.
//!
//! The file `trajectory` prepares one trajectory; this one holds the options, the report and
//! the run over the trajectories (resumption, `--skip-bad`, the manifest and progress).

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{Context, Result};
use image::RgbImage;
use sha2::{Digest, Sha256};

use crate::annotate::{AnnotationCache, Annotator};
use crate::progress::{Progress, Totals};
use crate::slice::SliceParams;
use crate::source::{list_tasks, load_trajectory, open_dataset, split_name, Split};
use crate::store::{Manifest, StoreWriter, STORE_VERSION, TCOT_CACHE, VAR_CACHE};
use crate::vcot::{FutureEncoder, VarCache, VarScales};

mod trajectory;

use trajectory::prepare_trajectory;

/// Options of a `prepare` run.
#[derive(Debug, Clone)]
pub struct PrepareOptions {
    /// Dataset root (holds `task/`).
    pub data: PathBuf,
    /// Split to prepare.
    pub split: Split,
    /// Output store directory.
    pub out: PathBuf,
    /// VAR scales kept for V-CoT.
    pub scales: VarScales,
    /// Side of the stored images (0 = source size).
    pub image_size: u32,
    /// The paper's history perturbation.
    pub history_augment: bool,
    /// The official shifted-window variant.
    pub shifted_windows: bool,
    /// Augmentation seed.
    pub seed: u64,
    /// Images per VAR encoder batch.
    pub var_batch: usize,
    /// Annotation requests in flight.
    pub concurrency: usize,
    /// Record a bad trajectory in `failures.jsonl` and go on, instead of stopping.
    pub skip_bad: bool,
    /// Ask again for slices whose annotation failed in an earlier run.
    pub retry_failed: bool,
    /// Draw a progress bar on stderr.
    pub progress: bool,
    /// Prepare at most this many trajectories (benchmarks, smoke runs).
    pub limit: Option<usize>,
}

impl PrepareOptions {
    /// Defaults: scale 4, 224 px, augmentation on (history perturbation; shifted windows off),
    /// seed 0, VAR batch 16, concurrency 8.
    pub fn new(data: &Path, split: Split, out: &Path) -> PrepareOptions {
        PrepareOptions {
            data: data.to_path_buf(),
            split,
            out: out.to_path_buf(),
            scales: VarScales(vec![4]),
            image_size: 224,
            history_augment: true,
            shifted_windows: false,
            seed: 0,
            var_batch: 16,
            concurrency: 8,
            skip_bad: false,
            retry_failed: false,
            progress: false,
            limit: None,
        }
    }
}

impl PrepareOptions {
    /// Checks the sizes a run allocates by (errors name the flag and the value).
    pub fn validate(&self) -> Result<()> {
        crate::store::check_image_size(self.image_size, "--image-size")?;
        anyhow::ensure!(
            (1..=1024).contains(&self.var_batch),
            "--var-batch = {} is out of range (1..=1024)",
            self.var_batch
        );
        anyhow::ensure!(
            (1..=256).contains(&self.concurrency),
            "--concurrency = {} is out of range (1..=256)",
            self.concurrency
        );
        Ok(())
    }
}

/// What a run did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PrepareReport {
    /// Trajectories looked at.
    pub trajectories: usize,
    /// Trajectories skipped as bad input.
    pub bad_trajectories: usize,
    /// Base slices written by this run.
    pub slices: usize,
    /// Sample records written by this run (slices + augmented copies).
    pub samples: usize,
    /// Images encoded by VAR in this run (cache misses).
    pub var_encoded: usize,
    /// New annotations, cached annotations, failed annotations.
    pub annotated: usize,
    /// Annotations reused from the cache.
    pub annotations_cached: usize,
    /// Failed annotations.
    pub annotation_failures: usize,
    /// Wall time in seconds.
    pub seconds: f64,
}

impl PrepareReport {
    /// Base slices per second.
    pub fn slices_per_second(&self) -> f64 {
        if self.seconds > 0.0 {
            self.slices as f64 / self.seconds
        } else {
            0.0
        }
    }
}

/// The content hash of an image: SHA-256 over its width, height and RGB bytes.
pub fn image_hash(img: &RgbImage) -> String {
    let mut h = Sha256::new();
    h.update(img.width().to_le_bytes());
    h.update(img.height().to_le_bytes());
    h.update(img.as_raw());
    hex::encode(h.finalize())
}

/// The base slice id of a slice of a task (see the module doc).
pub fn slice_id(task_dir: &str, current: usize, end: usize) -> String {
    let h = Sha256::digest(task_dir.as_bytes());
    format!("{}-{current}-{end}", &hex::encode(h)[..12])
}

/// Whether an error is a failure of the run itself (writing the store, the VAR encoder), which
/// `--skip-bad` must not hide, rather than bad input.
fn is_io_failure(e: &anyhow::Error) -> bool {
    e.downcast_ref::<RunFailure>().is_some()
}

/// Marks a failure of the run itself (as opposed to bad input), with what failed.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct RunFailure(pub &'static str);

/// Runs `prepare` with `annotator` (None: no T-CoT) and the VAR `encoder`.
pub fn run(
    opts: &PrepareOptions,
    annotator: Option<&dyn Annotator>,
    encoder: &dyn FutureEncoder,
) -> Result<PrepareReport> {
    let t0 = Instant::now();
    opts.validate()?;
    let ds = open_dataset(&opts.data)?;
    let root = std::fs::canonicalize(ds.root())
        .with_context(|| format!("resolving {}", ds.root().display()))?;
    let mut tasks = list_tasks(&ds, opts.split)?;
    if let Some(n) = opts.limit {
        tasks.truncate(n);
    }
    let annotator_id = annotator
        .map(|a| a.id())
        .unwrap_or_else(|| "none".to_string());
    let manifest = Manifest {
        version: STORE_VERSION,
        source: root.display().to_string(),
        split: split_name(opts.split).to_string(),
        var_scales: opts.scales.0.clone(),
        var_tokens_per_image: opts.scales.tokens_per_image(),
        var_tokenizer: encoder.describe(),
        image_size: opts.image_size,
        annotator: annotator_id.clone(),
        history_augment: opts.history_augment,
        shifted_windows: opts.shifted_windows,
        seed: opts.seed,
        window: crate::prompt::WINDOW_SIZE,
        max_history: crate::prompt::MAX_HISTORY,
        tokenizer: crate::tokens::counter_description(),
        counts: Default::default(),
        complete: false,
    };
    let mut store = StoreWriter::create_or_resume(&opts.out, manifest)?;
    let mut var_cache = VarCache::open(&opts.out.join(VAR_CACHE))?;
    let tcot_cache = Mutex::new(AnnotationCache::open(
        &opts.out.join(TCOT_CACHE),
        &annotator_id,
    )?);
    let params = SliceParams {
        shifted_windows: opts.shifted_windows,
        ..SliceParams::default()
    };
    let progress = Progress::new(tasks.len(), opts.progress);
    let mut totals = Totals::default();
    let mut report = PrepareReport {
        trajectories: tasks.len(),
        ..Default::default()
    };
    for task in &tasks {
        let result = load_trajectory(&ds, task).and_then(|traj| {
            prepare_trajectory(
                opts,
                &params,
                &traj,
                &mut store,
                &mut var_cache,
                &tcot_cache,
                annotator,
                encoder,
            )
        });
        let r = match result {
            Ok(r) => r,
            Err(e) if opts.skip_bad && !is_io_failure(&e) => {
                let msg = format!("{e:#}");
                tracing::warn!("skipping bad trajectory {}: {msg}", task.rel_dir);
                store.record_failure(&task.rel_dir, &msg)?;
                store.note_bad_trajectory(&task.rel_dir);
                report.bad_trajectories += 1;
                totals.bad += 1;
                totals.trajectories += 1;
                store.write_manifest()?;
                progress.update(&totals);
                continue;
            }
            Err(e) => {
                return Err(e.context(format!(
                    "preparing {} (samples already written are kept; rerun to resume{})",
                    task.rel_dir,
                    if opts.skip_bad {
                        ""
                    } else {
                        ", or pass --skip-bad to record bad trajectories and go on"
                    }
                )))
            }
        };
        report.slices += r.slices;
        report.samples += r.samples;
        report.var_encoded += r.var_encoded;
        report.annotated += r.annotated;
        report.annotations_cached += r.annotations_cached;
        report.annotation_failures += r.annotation_failures;
        totals.trajectories += 1;
        totals.slices += r.slices;
        totals.annotated += r.annotated;
        totals.cached += r.annotations_cached;
        totals.failed += r.annotation_failures;
        store.note_trajectory(&task.rel_dir);
        store.write_manifest()?;
        progress.update(&totals);
    }
    progress.finish();
    store.finish()?;
    report.seconds = t0.elapsed().as_secs_f64();
    Ok(report)
}
