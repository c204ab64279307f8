//! The store opened for writing: created, or resumed with its counts recomputed from what is on
//! disk; images stored once per hash, samples appended, failures and trajectories counted.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use super::{
    image_path, repair_jsonl_tail, write_atomic, ImageRef, JsonlAppender, Manifest, Sample,
    SampleStore, FAILURES, MANIFEST, SAMPLES,
};

/// The `what` of every line of a failure log (the trajectories recorded as bad); a missing file
/// is an empty set, a bad line an error naming the file and line.
fn read_failed_trajectories(path: &Path) -> Result<HashSet<String>> {
    let mut out = HashSet::new();
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(out);
    };
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let v: serde_json::Value = match serde_json::from_str(line) {
            Ok(v) => v,
            // A torn last line of a killed run is repaired when the log is reopened.
            Err(_) if i + 1 == text.lines().count() && !text.ends_with('\n') => continue,
            Err(e) => bail!("{} line {}: {e}", path.display(), i + 1),
        };
        if let Some(w) = v.get("what").and_then(|w| w.as_str()) {
            out.insert(w.to_string());
        }
    }
    Ok(out)
}

/// A sample store opened for writing (a fresh one, or resuming an interrupted one).
pub struct StoreWriter {
    dir: PathBuf,
    manifest: Manifest,
    samples: JsonlAppender,
    failures: JsonlAppender,
    done: HashSet<String>,
    failed: HashSet<String>,
    images: HashSet<String>,
    /// Trajectories counted in the manifest (task dirs), sliced and bad: a resumed run that
    /// sees one again does not count it twice.
    sliced: HashSet<String>,
    bad: HashSet<String>,
    /// The store's exclusive lock: one writer at a time.
    _lock: durable::OutputLock,
}

impl StoreWriter {
    /// Creates the store at `dir`, or resumes it when it already holds a manifest compatible with
    /// `manifest` (counts are then recomputed from what is on disk).
    pub fn create_or_resume(dir: &Path, mut manifest: Manifest) -> Result<StoreWriter> {
        std::fs::create_dir_all(dir.join("images"))
            .with_context(|| format!("creating {}", dir.display()))?;
        let lock = durable::OutputLock::dir(dir, "prepare")?;
        durable::remove_temps(dir)?;
        let mpath = dir.join(MANIFEST);
        let mut done = HashSet::new();
        let mut failed = HashSet::new();
        let mut sliced = HashSet::new();
        let mut bad = HashSet::new();
        if mpath.is_file() {
            let old = SampleStore::open(dir)?;
            old.manifest().compatible(&manifest)?;
            manifest.counts = old.manifest().counts.clone();
            bad = read_failed_trajectories(&dir.join(FAILURES))?;
            for s in old.samples() {
                sliced.insert(s.task_dir.clone());
                done.insert(s.slice_id.clone());
                if s.tcot.is_none() && s.tcot_error.is_some() {
                    failed.insert(s.slice_id.clone());
                }
            }
            // Recount from what is on disk (a killed run may not have rewritten the manifest).
            let c = &mut manifest.counts;
            c.samples = old.len();
            c.slices = old.iter().filter(|s| s.aug == 0).count();
            c.augmented = c.samples - c.slices;
            c.tcot = old.iter().filter(|s| s.tcot.is_some()).count();
            c.tcot_failed = failed.len();
            bad.retain(|t| !sliced.contains(t));
            c.trajectories = sliced.len();
            c.bad_trajectories = bad.len();
        }
        repair_jsonl_tail(&dir.join(SAMPLES))?;
        let mut images = HashSet::new();
        if let Ok(rd) = std::fs::read_dir(dir.join("images")) {
            for sub in rd.flatten() {
                durable::remove_temps(&sub.path())?;
                if let Ok(rd2) = std::fs::read_dir(sub.path()) {
                    for f in rd2.flatten() {
                        let name = f.file_name().to_string_lossy().to_string();
                        if let Some(h) = name.strip_suffix(".png") {
                            images.insert(h.to_string());
                        }
                    }
                }
            }
        }
        manifest.counts.images = images.len();
        manifest.complete = false;
        let w = StoreWriter {
            dir: dir.to_path_buf(),
            samples: JsonlAppender::open(&dir.join(SAMPLES))?,
            failures: JsonlAppender::open(&dir.join(FAILURES))?,
            manifest,
            done,
            failed,
            images,
            sliced,
            bad,
            _lock: lock,
        };
        w.write_manifest()?;
        Ok(w)
    }

    /// The store directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The manifest being written.
    pub fn manifest_mut(&mut self) -> &mut Manifest {
        &mut self.manifest
    }

    /// Whether a sample with this id is already stored.
    pub fn has_sample(&self, slice_id: &str) -> bool {
        self.done.contains(slice_id)
    }

    /// Whether a sample with this id is stored with a failed T-CoT annotation.
    pub fn tcot_failed(&self, slice_id: &str) -> bool {
        self.failed.contains(slice_id)
    }

    /// Whether an image with this hash is already stored.
    pub fn has_image(&self, hash: &str) -> bool {
        self.images.contains(hash)
    }

    /// Stores an (already resized) image under its hash, atomically; a stored hash is skipped.
    pub fn put_image_png(&mut self, hash: &str, png: &[u8]) -> Result<()> {
        if self.images.contains(hash) {
            return Ok(());
        }
        write_atomic(&image_path(&self.dir, hash), png)?;
        self.images.insert(hash.to_string());
        self.manifest.counts.images = self.images.len();
        Ok(())
    }

    /// Stores `img` as PNG under its pixel hash ([`crate::prepare::image_hash`]) and returns its
    /// reference with `src` as the source path: a whole image put, for stores built in code.
    pub fn put_image(&mut self, img: &image::RgbImage, src: &str) -> Result<ImageRef> {
        let hash = crate::prepare::image_hash(img);
        let mut png = std::io::Cursor::new(Vec::new());
        img.write_to(&mut png, image::ImageFormat::Png)
            .context("encoding a PNG")?;
        self.put_image_png(&hash, png.get_ref())?;
        Ok(ImageRef {
            hash,
            src: src.to_string(),
        })
    }

    /// Marks an image as stored by someone else (a parallel writer of the same store).
    pub fn note_image(&mut self, hash: &str) {
        self.images.insert(hash.to_string());
        self.manifest.counts.images = self.images.len();
    }

    /// Appends samples in one fsynced write; returns how many new ids were stored. Ids already
    /// stored are skipped, except a sample whose stored annotation failed and which now carries
    /// a T-CoT text: it is appended and supersedes the stored line.
    pub fn append(&mut self, samples: &[Sample]) -> Result<usize> {
        let fresh: Vec<&Sample> = samples
            .iter()
            .filter(|s| {
                !self.done.contains(&s.slice_id)
                    || (self.failed.contains(&s.slice_id) && s.tcot.is_some())
            })
            .collect();
        self.samples.append(&fresh)?;
        let mut new = 0;
        for s in &fresh {
            let c = &mut self.manifest.counts;
            if self.failed.remove(&s.slice_id) {
                c.tcot_failed -= 1;
                c.tcot += 1;
                continue;
            }
            new += 1;
            self.done.insert(s.slice_id.clone());
            if s.tcot.is_none() && s.tcot_error.is_some() {
                self.failed.insert(s.slice_id.clone());
            }
            c.samples += 1;
            if s.aug == 0 {
                c.slices += 1;
            } else {
                c.augmented += 1;
            }
            if s.tcot.is_some() {
                c.tcot += 1;
            } else if s.tcot_error.is_some() {
                c.tcot_failed += 1;
            }
        }
        Ok(new)
    }

    /// Records a failure (bad trajectory or slice) in `failures.jsonl`.
    pub fn record_failure(&mut self, what: &str, error: &str) -> Result<()> {
        self.failures
            .append(&[serde_json::json!({"what": what, "error": error})])
    }

    /// Counts the trajectory `task_dir` as sliced (once per store, however many runs see it).
    pub fn note_trajectory(&mut self, task_dir: &str) {
        self.bad.remove(task_dir);
        self.sliced.insert(task_dir.to_string());
        self.recount_trajectories();
    }

    /// Counts the trajectory `task_dir` as bad (once per store; see [`Self::record_failure`]).
    pub fn note_bad_trajectory(&mut self, task_dir: &str) {
        if !self.sliced.contains(task_dir) {
            self.bad.insert(task_dir.to_string());
        }
        self.recount_trajectories();
    }

    fn recount_trajectories(&mut self) {
        self.manifest.counts.trajectories = self.sliced.len();
        self.manifest.counts.bad_trajectories = self.bad.len();
    }

    /// Rewrites `manifest.json` atomically.
    pub fn write_manifest(&self) -> Result<()> {
        let text = serde_json::to_string_pretty(&self.manifest)?;
        write_atomic(&self.dir.join(MANIFEST), text.as_bytes())
    }

    /// Marks the run complete and writes the manifest.
    pub fn finish(mut self) -> Result<Manifest> {
        self.manifest.complete = true;
        self.write_manifest()?;
        Ok(self.manifest)
    }
}
