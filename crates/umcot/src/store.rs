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

use std::collections::HashSet;
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use lhvln::Action;
use serde::{Deserialize, Serialize};

use crate::prompt::{build_answer, build_user_prompt, Mode, PromptInput, WINDOW_SIZE};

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

/// One image used by a sample: its content hash (the stored file) and its source path relative
/// to the dataset root.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ImageRef {
    /// SHA-256 (hex) of the source view's pixels; names the stored file.
    pub hash: String,
    /// Source path relative to the dataset root.
    pub src: String,
}

/// Counts written into the manifest.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counts {
    /// Trajectories sliced.
    pub trajectories: usize,
    /// Trajectories skipped because of bad input (see `failures.jsonl`).
    pub bad_trajectories: usize,
    /// Sample records (base slices plus augmented copies).
    pub samples: usize,
    /// Base slices (plain and shifted windows).
    pub slices: usize,
    /// Augmented copies (history perturbation).
    pub augmented: usize,
    /// Samples with a T-CoT text.
    pub tcot: usize,
    /// Samples whose T-CoT annotation failed (usable in the non-textual modes only).
    pub tcot_failed: usize,
    /// Distinct stored images.
    pub images: usize,
}

/// The store's `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Layout version ([`STORE_VERSION`]).
    pub version: u32,
    /// Absolute path of the source dataset root.
    pub source: String,
    /// Split name (`train`, `val`, `test`, `all`).
    pub split: String,
    /// VAR scales kept (1-based).
    pub var_scales: Vec<usize>,
    /// Tokens per future image.
    pub var_tokens_per_image: usize,
    /// The VAR tokenizer used.
    pub var_tokenizer: String,
    /// Side of the stored (resized) images; 0 = source size.
    pub image_size: u32,
    /// The T-CoT annotator (`template`, `openai:<model>`).
    pub annotator: String,
    /// History perturbation on.
    pub history_augment: bool,
    /// Shifted-window variant on.
    pub shifted_windows: bool,
    /// Augmentation seed.
    pub seed: u64,
    /// Actions per chunk.
    pub window: usize,
    /// History views kept.
    pub max_history: usize,
    /// How text lengths are counted in `stats` (tokenizer description).
    pub tokenizer: String,
    /// Counts.
    pub counts: Counts,
    /// Whether the last `prepare` run finished.
    pub complete: bool,
}

impl Manifest {
    /// The manifest of a store written in code rather than by `prepare` (tests, probes):
    /// `source`, `annotator` and tokenizer names say so, views of `image_size` pixels, no
    /// augmentation, the prompt's window and history limits, 16 V-CoT tokens per image.
    pub fn synthetic(image_size: u32, seed: u64) -> Manifest {
        Manifest {
            version: STORE_VERSION,
            source: "synthetic".into(),
            split: "train".into(),
            var_scales: vec![4],
            var_tokens_per_image: 16,
            var_tokenizer: "synthetic".into(),
            image_size,
            annotator: "synthetic".into(),
            history_augment: false,
            shifted_windows: false,
            seed,
            window: WINDOW_SIZE,
            max_history: crate::prompt::MAX_HISTORY,
            tokenizer: "tiny".into(),
            counts: Default::default(),
            complete: false,
        }
    }

    /// Whether a resumed run with `other` settings may append to a store written with `self`.
    pub fn compatible(&self, other: &Manifest) -> Result<()> {
        let checks: [(&str, String, String); 8] = [
            ("source", self.source.clone(), other.source.clone()),
            ("split", self.split.clone(), other.split.clone()),
            (
                "var_scales",
                format!("{:?}", self.var_scales),
                format!("{:?}", other.var_scales),
            ),
            (
                "image_size",
                self.image_size.to_string(),
                other.image_size.to_string(),
            ),
            ("annotator", self.annotator.clone(), other.annotator.clone()),
            (
                "history_augment",
                self.history_augment.to_string(),
                other.history_augment.to_string(),
            ),
            (
                "shifted_windows",
                self.shifted_windows.to_string(),
                other.shifted_windows.to_string(),
            ),
            ("seed", self.seed.to_string(), other.seed.to_string()),
        ];
        for (field, a, b) in checks {
            if a != b {
                bail!(
                    "the store was prepared with {field} = {a}, this run asks for {b}; use a fresh --out directory"
                );
            }
        }
        Ok(())
    }
}

/// One training sample (a slice or an augmented copy of one), as stored in `samples.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    /// Unique id; augmented copies append `-a1`, `-a2` to their base slice's id.
    pub slice_id: String,
    /// Id of the base slice (itself for a base slice); T-CoT annotations are keyed by it.
    pub base_id: String,
    /// Split the task belongs to.
    pub split: String,
    /// Task folder relative to the dataset root (`task/batch_N/<n>/<instruction>`).
    pub task_dir: String,
    /// Scene id.
    pub scene: String,
    /// The LH instruction.
    pub instruction: String,
    /// Window offset (0 plain, 1..4 shifted).
    pub offset: usize,
    /// 0 for a base slice, n for the n-th augmented copy.
    pub aug: usize,
    /// History front views, oldest first.
    pub history: Vec<ImageRef>,
    /// The current left, front, right views.
    pub current: Vec<ImageRef>,
    /// The front view after each action.
    pub future: Vec<ImageRef>,
    /// The chunk's actions.
    #[serde(with = "action_names")]
    pub actions: Vec<Action>,
    /// `stop` actions before this chunk.
    pub stop_count: usize,
    /// Step folder of the current observation.
    pub current_folder: String,
    /// Step folder of the chunk's last action.
    pub end_folder: String,
    /// T-CoT text (inside `<think>`), when annotated.
    pub tcot: Option<String>,
    /// Why the T-CoT annotation failed, when it did.
    pub tcot_error: Option<String>,
    /// VAR tokens of each future view (kept scales concatenated).
    pub vcot: Option<Vec<Vec<u32>>>,
}

mod action_names {
    use lhvln::Action;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(a: &[Action], s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(a.iter().map(|x| x.name()))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Action>, D::Error> {
        let names = Vec::<String>::deserialize(d)?;
        names
            .iter()
            .map(|n| Action::from_name(n).map_err(serde::de::Error::custom))
            .collect()
    }
}

impl Sample {
    /// Whether the sample can be rendered in `mode` (textual modes need a T-CoT text, visual
    /// modes VAR tokens).
    pub fn has_mode(&self, mode: Mode) -> bool {
        (!mode.textual() || self.tcot.is_some()) && (!mode.visual() || self.vcot.is_some())
    }

    /// The modes this sample can be rendered in.
    pub fn modes(&self) -> Vec<Mode> {
        Mode::ALL
            .into_iter()
            .filter(|m| self.has_mode(*m))
            .collect()
    }

    /// The user prompt of `mode`, built by the one prompt builder shared with inference.
    pub fn prompt(&self, mode: Mode) -> String {
        build_user_prompt(
            mode,
            &PromptInput {
                instruction: &self.instruction,
                history_count: self.history.len(),
                stop_count: self.stop_count,
                window_size: WINDOW_SIZE,
            },
        )
    }

    /// The assistant answer of `mode`; an error when the mode's reasoning part is missing.
    pub fn answer(&self, mode: Mode) -> Result<String> {
        build_answer(
            mode,
            self.tcot.as_deref(),
            self.vcot.as_deref(),
            &self.actions,
        )
        .with_context(|| format!("slice {}", self.slice_id))
    }

    /// The prompt's images in placeholder order: history, then left, front, right.
    pub fn images(&self) -> impl Iterator<Item = &ImageRef> {
        self.history.iter().chain(self.current.iter())
    }
}

/// Path of the stored image of `hash` under `dir`.
pub fn image_path(dir: &Path, hash: &str) -> PathBuf {
    dir.join("images")
        .join(&hash[..2.min(hash.len())])
        .join(format!("{hash}.png"))
}

/// A sample store opened for reading.
pub struct SampleStore {
    dir: PathBuf,
    manifest: Manifest,
    samples: Vec<Sample>,
}

impl SampleStore {
    /// Opens the store at `dir`: reads the manifest and every sample. A torn last line (a run
    /// killed mid-write) is skipped; any other bad line is an error naming the line.
    pub fn open(dir: impl AsRef<Path>) -> Result<SampleStore> {
        let dir = dir.as_ref().to_path_buf();
        let mpath = dir.join(MANIFEST);
        let text = std::fs::read_to_string(&mpath).with_context(|| {
            format!(
                "{} is not a sample store (reading {})",
                dir.display(),
                mpath.display()
            )
        })?;
        let manifest: Manifest =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", mpath.display()))?;
        if manifest.version != STORE_VERSION {
            bail!(
                "{}: store version {} (this build reads {STORE_VERSION})",
                mpath.display(),
                manifest.version
            );
        }
        check_image_size(
            manifest.image_size,
            &format!("{}: field \"image_size\"", mpath.display()),
        )?;
        let samples = read_samples(&dir.join(SAMPLES))?;
        Ok(SampleStore {
            dir,
            manifest,
            samples,
        })
    }

    /// The store directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Whether the store holds no sample.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// All samples in file order.
    pub fn samples(&self) -> &[Sample] {
        &self.samples
    }

    /// Iterates over the samples in file order.
    pub fn iter(&self) -> std::slice::Iter<'_, Sample> {
        self.samples.iter()
    }

    /// Absolute path of a stored image.
    pub fn image_path(&self, r: &ImageRef) -> PathBuf {
        image_path(&self.dir, &r.hash)
    }

    /// Loads a stored image (already at the training resolution).
    pub fn load_image(&self, r: &ImageRef) -> Result<image::RgbImage> {
        let p = self.image_path(r);
        Ok(image::open(&p)
            .with_context(|| format!("reading stored image {}", p.display()))?
            .to_rgb8())
    }

    /// Loads every frame of a sample in prompt order (history, then the left, front and right
    /// views), as [`Sample::images`] lists them.
    pub fn load_images(&self, sample: &Sample) -> Result<Vec<image::RgbImage>> {
        sample.images().map(|r| self.load_image(r)).collect()
    }
}

fn read_samples(path: &Path) -> Result<Vec<Sample>> {
    if !path.is_file() {
        return Ok(Vec::new());
    }
    let f = File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut lines: Vec<String> = Vec::new();
    for line in BufReader::new(f).lines() {
        lines.push(line.with_context(|| format!("reading {}", path.display()))?);
    }
    let n = lines.len();
    let mut out: Vec<Sample> = Vec::with_capacity(n);
    let mut at: std::collections::HashMap<String, usize> = std::collections::HashMap::new();
    for (i, line) in lines.iter().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        match serde_json::from_str::<Sample>(line) {
            // A later line for the same id (a re-annotated failure) supersedes the earlier one
            // in its place.
            Ok(s) => match at.get(&s.slice_id) {
                Some(&k) => out[k] = s,
                None => {
                    at.insert(s.slice_id.clone(), out.len());
                    out.push(s);
                }
            },
            // a torn last line of an interrupted run
            Err(_) if i + 1 == n && !ends_with_newline(path)? => break,
            Err(e) => bail!("{} line {}: {e}", path.display(), i + 1),
        }
    }
    Ok(out)
}

fn ends_with_newline(path: &Path) -> Result<bool> {
    let mut f = File::open(path)?;
    let len = f.metadata()?.len();
    if len == 0 {
        return Ok(true);
    }
    f.seek(SeekFrom::Start(len - 1))?;
    let mut b = [0u8; 1];
    f.read_exact(&mut b)?;
    Ok(b[0] == b'\n')
}

/// Cuts a torn (newline-less) last line off an append-only JSONL file, so appends start on a
/// fresh line. Complete lines are never touched.
pub fn repair_jsonl_tail(path: &Path) -> Result<()> {
    if !path.is_file() || ends_with_newline(path)? {
        return Ok(());
    }
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let keep = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |p| p + 1);
    let f = OpenOptions::new().write(true).open(path)?;
    f.set_len(keep as u64)
        .and_then(|_| f.sync_all())
        .with_context(|| format!("truncating the torn last line of {}", path.display()))?;
    tracing::warn!(
        "{}: cut a torn last line ({} bytes)",
        path.display(),
        bytes.len() - keep
    );
    Ok(())
}

/// Writes `bytes` to `path` atomically (the workspace's one helper, [`durable::write_atomic`]).
pub use durable::write_atomic;

/// An append-only JSONL log, fsynced after every append.
pub struct JsonlAppender {
    path: PathBuf,
    file: File,
}

impl JsonlAppender {
    /// Opens (creating) `path` for appending, first cutting a torn last line.
    pub fn open(path: &Path) -> Result<JsonlAppender> {
        repair_jsonl_tail(path)?;
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .with_context(|| format!("opening {}", path.display()))?;
        Ok(JsonlAppender {
            path: path.to_path_buf(),
            file,
        })
    }

    /// Appends one line per value, in one write, then fsyncs.
    pub fn append<T: Serialize>(&mut self, values: &[T]) -> Result<()> {
        let mut buf = String::new();
        for v in values {
            buf.push_str(&serde_json::to_string(v)?);
            buf.push('\n');
        }
        self.file
            .write_all(buf.as_bytes())
            .and_then(|_| self.file.sync_data())
            .with_context(|| format!("appending to {}", self.path.display()))
    }
}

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
            old.manifest.compatible(&manifest)?;
            manifest.counts = old.manifest.counts.clone();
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn torn_tail_is_cut() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("x.jsonl");
        std::fs::write(&p, "{\"a\":1}\n{\"a\":2}\n{\"a\":").unwrap();
        repair_jsonl_tail(&p).unwrap();
        assert_eq!(
            std::fs::read_to_string(&p).unwrap(),
            "{\"a\":1}\n{\"a\":2}\n"
        );
        repair_jsonl_tail(&p).unwrap();
        assert_eq!(
            std::fs::read_to_string(&p).unwrap(),
            "{\"a\":1}\n{\"a\":2}\n"
        );
    }
}
