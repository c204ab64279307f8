//! The store opened for reading: the manifest checked, every sample read (a later line of an
//! id in the place of the first, a torn last line skipped), the stored images loaded.

use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use super::jsonl::ends_with_newline;
use super::{
    check_image_size, image_path, ImageRef, Manifest, Sample, MANIFEST, SAMPLES, STORE_VERSION,
};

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
