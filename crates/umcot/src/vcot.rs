//! V-CoT tokens: every future front view encoded by the frozen VAR tokenizer, kept at low scales.
//!
//! Scale `s` (1-based) of VAR's schedule `1, 2, 3, 4, 5, 6, 8, 10, 13, 16` has `p_s x p_s` tokens;
//! the default keeps scale 4 alone (16 tokens, the official `scale_schedule [3]`), `1-4` keeps the
//! paper's 30. Tokens render as `<|n|>` (see [`crate::prompt::render_var_tokens`]). Encoding is
//! batched and cached by image content hash, so a view shared by several slices is encoded once,
//! and a resumed run reuses the persistent cache of the store.

use std::collections::HashMap;
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use image::RgbImage;

/// VAR's default patch schedule (side length of each scale's token grid).
pub const VAR_PATCH_NUMS: [usize; 10] = [1, 2, 3, 4, 5, 6, 8, 10, 13, 16];

/// Something that turns images into VAR tokens, per image, per scale (scale 1 first).
pub trait FutureEncoder: Send + Sync {
    /// Tokens of each image at each scale up to (at least) `max_scale` (1-based).
    fn encode(&self, images: &[RgbImage], max_scale: usize) -> Result<Vec<Vec<Vec<u32>>>>;
    /// A short description of the tokenizer (file, hash), written into the manifest.
    fn describe(&self) -> String;
}

/// The frozen VAR tokenizer (`var::VqVae`) as a [`FutureEncoder`]. Views are brought to the
/// tokenizer's input size with [`var::Preprocess::Exact`] (a square view is resized whole, so
/// nothing of the field of view is cropped away).
pub struct VqVaeEncoder {
    vae: var::VqVae,
    describe: String,
}

impl VqVaeEncoder {
    /// Loads the tokenizer weights (`.pth` or `.safetensors`) on `device` with VAR's 10-scale
    /// schedule (256 px inputs). The description written into the manifest names the file and
    /// the SHA-256 of its bytes (first 16 hex).
    pub fn load(path: &Path, device: &candle_core::Device) -> Result<VqVaeEncoder> {
        Self::load_with_schedule(path, device, &VAR_PATCH_NUMS)
    }

    /// Loads the tokenizer with a shorter scale schedule, a prefix of VAR's (e.g. `1,2,3,4`):
    /// the encoder is convolutional, so the input side becomes 16 px per final patch (64 px for
    /// `1,2,3,4`), about (16 / last)^2 times cheaper, but the tokens differ from those of the
    /// full schedule (the quantizer's residuals start from a smaller feature map). For smoke
    /// runs and tests; the manifest records the schedule.
    pub fn load_with_schedule(
        path: &Path,
        device: &candle_core::Device,
        patch_nums: &[usize],
    ) -> Result<VqVaeEncoder> {
        let opts = load_options(patch_nums)?;
        let bytes = std::fs::read(path)
            .with_context(|| format!("reading the VAR tokenizer {}", path.display()))?;
        let vae = var::VqVae::load_with(path, device, &opts)
            .with_context(|| format!("loading the VAR tokenizer {}", path.display()))?;
        Ok(Self::described(vae, path, &bytes))
    }

    /// Loads tokenizer weights held in memory as safetensors (e.g. built into a binary) with a
    /// scale schedule as in [`VqVaeEncoder::load_with_schedule`]; `name` stands for the file in
    /// errors and in the description (which also carries the SHA-256 of `bytes`).
    pub fn from_safetensors_bytes(
        bytes: &[u8],
        name: &Path,
        device: &candle_core::Device,
        patch_nums: &[usize],
    ) -> Result<VqVaeEncoder> {
        let opts = load_options(patch_nums)?;
        let vae = var::VqVae::load_safetensors_bytes(bytes, name, device, &opts)
            .with_context(|| format!("loading the VAR tokenizer {}", name.display()))?;
        Ok(Self::described(vae, name, bytes))
    }

    /// The encoder with its description: `name`, the first 16 hex of the SHA-256 of the
    /// checkpoint's bytes, and the schedule when it is not VAR's full one.
    fn described(vae: var::VqVae, name: &Path, bytes: &[u8]) -> VqVaeEncoder {
        let hash = hex::encode(<sha2::Sha256 as sha2::Digest>::digest(bytes));
        let patch_nums = &vae.cfg.patch_nums;
        let schedule = if patch_nums.len() == VAR_PATCH_NUMS.len() {
            String::new()
        } else {
            format!(", schedule {patch_nums:?}")
        };
        VqVaeEncoder {
            describe: format!("{} (sha256 {}{schedule})", name.display(), &hash[..16]),
            vae,
        }
    }

    /// The tokenizer's input side (pixels).
    pub fn image_size(&self) -> usize {
        self.vae.image_size()
    }

    /// Number of scales of the loaded schedule.
    pub fn scales(&self) -> usize {
        self.vae.cfg.patch_nums.len()
    }
}

impl FutureEncoder for VqVaeEncoder {
    fn encode(&self, images: &[RgbImage], max_scale: usize) -> Result<Vec<Vec<Vec<u32>>>> {
        if max_scale > self.scales() {
            bail!(
                "VAR scale {max_scale} requested, but the tokenizer was loaded with {} scales",
                self.scales()
            );
        }
        self.vae
            .encode_images_with(images, max_scale, var::Preprocess::Exact)
    }

    fn describe(&self) -> String {
        self.describe.clone()
    }
}

/// Loading options for a scale schedule that must be a prefix of VAR's.
fn load_options(patch_nums: &[usize]) -> Result<var::LoadOptions> {
    if patch_nums.is_empty() || !VAR_PATCH_NUMS.starts_with(patch_nums) {
        bail!("VAR scale schedule {patch_nums:?} is not a prefix of {VAR_PATCH_NUMS:?}");
    }
    Ok(var::LoadOptions {
        patch_nums: patch_nums.to_vec(),
        ..Default::default()
    })
}

/// The scales kept for V-CoT (1-based, ascending).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct VarScales(pub Vec<usize>);

impl VarScales {
    /// Parses `4`, `1-4` or `1,2,4`; scales must lie in 1..=10.
    pub fn parse(s: &str) -> Result<VarScales> {
        let mut v = Vec::new();
        for part in s.split(',') {
            let part = part.trim();
            if let Some((a, b)) = part.split_once('-') {
                let a: usize = a
                    .trim()
                    .parse()
                    .map_err(|_| anyhow!("bad scale range {part:?} in --var-scales {s:?}"))?;
                let b: usize = b
                    .trim()
                    .parse()
                    .map_err(|_| anyhow!("bad scale range {part:?} in --var-scales {s:?}"))?;
                if a > b {
                    bail!("empty scale range {part:?} in --var-scales {s:?}");
                }
                if b > VAR_PATCH_NUMS.len() {
                    bail!(
                        "--var-scales {s:?}: scale {b} is out of range (1..={})",
                        VAR_PATCH_NUMS.len()
                    );
                }
                v.extend(a..=b);
            } else {
                v.push(
                    part.parse()
                        .map_err(|_| anyhow!("bad scale {part:?} in --var-scales {s:?}"))?,
                );
            }
        }
        v.sort_unstable();
        v.dedup();
        if v.is_empty() || v[0] == 0 || *v.last().unwrap() > VAR_PATCH_NUMS.len() {
            bail!(
                "--var-scales {s:?}: scales must lie in 1..={}",
                VAR_PATCH_NUMS.len()
            );
        }
        Ok(VarScales(v))
    }

    /// The highest scale needed.
    pub fn max(&self) -> usize {
        *self.0.last().expect("non-empty")
    }

    /// Tokens per image: the sum of `p_s^2` over the kept scales (16 for `4`, 30 for `1-4`).
    pub fn tokens_per_image(&self) -> usize {
        self.0.iter().map(|&s| VAR_PATCH_NUMS[s - 1].pow(2)).sum()
    }

    /// Concatenates the kept scales of one image's per-scale tokens, checking their sizes.
    pub fn select(&self, per_scale: &[Vec<u32>]) -> Result<Vec<u32>> {
        let mut out = Vec::with_capacity(self.tokens_per_image());
        for &s in &self.0 {
            let toks = per_scale.get(s - 1).ok_or_else(|| {
                anyhow!(
                    "VAR encoder returned {} scales, scale {s} needed",
                    per_scale.len()
                )
            })?;
            let want = VAR_PATCH_NUMS[s - 1].pow(2);
            if toks.len() != want {
                bail!(
                    "VAR encoder returned {} tokens at scale {s}, expected {want}",
                    toks.len()
                );
            }
            out.extend_from_slice(toks);
        }
        Ok(out)
    }
}

impl std::fmt::Display for VarScales {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s: Vec<String> = self.0.iter().map(|x| x.to_string()).collect();
        f.write_str(&s.join(","))
    }
}

/// A persistent token cache keyed by image content hash: an append-only, fsynced JSONL file of
/// `{"hash": ..., "tokens": [...]}` lines (tokens of the kept scales, concatenated).
pub struct VarCache {
    path: PathBuf,
    map: HashMap<String, Vec<u32>>,
    file: File,
}

#[derive(serde::Serialize, serde::Deserialize)]
struct CacheLine {
    hash: String,
    tokens: Vec<u32>,
}

impl VarCache {
    /// Opens (or creates) the cache at `path`; a torn last line of a crashed run is ignored.
    pub fn open(path: &Path) -> Result<VarCache> {
        let mut map = HashMap::new();
        if path.is_file() {
            let f = File::open(path).with_context(|| format!("opening {}", path.display()))?;
            for line in BufReader::new(f).lines() {
                let line = line.with_context(|| format!("reading {}", path.display()))?;
                if let Ok(l) = serde_json::from_str::<CacheLine>(&line) {
                    map.insert(l.hash, l.tokens);
                }
            }
        }
        crate::store::repair_jsonl_tail(path)?;
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .with_context(|| format!("opening {}", path.display()))?;
        Ok(VarCache {
            path: path.to_path_buf(),
            map,
            file,
        })
    }

    /// Cached tokens of an image hash.
    pub fn get(&self, hash: &str) -> Option<&Vec<u32>> {
        self.map.get(hash)
    }

    /// Number of cached images.
    pub fn len(&self) -> usize {
        self.map.len()
    }

    /// Whether the cache is empty.
    pub fn is_empty(&self) -> bool {
        self.map.is_empty()
    }

    /// Encodes the images whose hash is not cached yet, in batches of `batch`, and appends the
    /// results (fsynced). `images` pairs a content hash with its image.
    pub fn encode_missing(
        &mut self,
        encoder: &dyn FutureEncoder,
        scales: &VarScales,
        images: &[(String, &RgbImage)],
        batch: usize,
    ) -> Result<usize> {
        let mut todo: Vec<&(String, &RgbImage)> = Vec::new();
        let mut seen = std::collections::HashSet::new();
        for item in images {
            if !self.map.contains_key(&item.0) && seen.insert(item.0.clone()) {
                todo.push(item);
            }
        }
        let mut n = 0;
        for chunk in todo.chunks(batch.max(1)) {
            let imgs: Vec<RgbImage> = chunk.iter().map(|(_, im)| (*im).clone()).collect();
            let toks = encoder.encode(&imgs, scales.max())?;
            if toks.len() != imgs.len() {
                bail!(
                    "VAR encoder returned {} results for {} images",
                    toks.len(),
                    imgs.len()
                );
            }
            let mut buf = String::new();
            for ((hash, _), per_scale) in chunk.iter().zip(toks) {
                let sel = scales.select(&per_scale)?;
                buf.push_str(&serde_json::to_string(&CacheLine {
                    hash: hash.clone(),
                    tokens: sel.clone(),
                })?);
                buf.push('\n');
                self.map.insert(hash.clone(), sel);
                n += 1;
            }
            self.file
                .write_all(buf.as_bytes())
                .and_then(|_| self.file.sync_data())
                .with_context(|| format!("appending to {}", self.path.display()))?;
        }
        Ok(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scales_parse_and_count() {
        assert_eq!(VarScales::parse("4").unwrap().tokens_per_image(), 16);
        assert_eq!(VarScales::parse("1-4").unwrap().tokens_per_image(), 30);
        assert_eq!(VarScales::parse("1,2,4").unwrap().0, vec![1, 2, 4]);
        assert!(VarScales::parse("0").is_err());
        assert!(VarScales::parse("11").is_err());
        assert!(VarScales::parse("4-1").is_err());
        assert!(VarScales::parse("x").is_err());
    }

    #[test]
    fn select_checks_sizes() {
        let s = VarScales::parse("1-2").unwrap();
        let per = vec![vec![7], vec![1, 2, 3, 4], vec![0; 9]];
        assert_eq!(s.select(&per).unwrap(), vec![7, 1, 2, 3, 4]);
        assert!(s.select(&[vec![7], vec![1, 2]]).is_err());
        assert!(s.select(&[vec![7]]).is_err());
    }
}
