//! Weight loading: `*.safetensors` (single file or sharded with `model.safetensors.index.json`)
//! under the hub key names (`visual.*`, `model.*`, `lm_head.weight`) or the long in-memory names
//! (`model.visual.*`, `model.language_model.*`), converted to the requested dtype; or seeded random
//! weights for benchmarks and tests.
//!
//! Callers always ask for the **hub** name; [`Weights`] maps it to the name present in the files.
//! The model reads it through a candle [`VarBuilder`] ([`Weights::into_var_builder`]), whose
//! paths (`vb.pp("model").pp("layers").pp(0)`, ...) are those hub names, as candle-transformers'
//! models read theirs.

use anyhow::{anyhow, bail, Context, Result};
use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

enum Source {
    Files {
        st: MmapedSafetensors,
        files: Vec<PathBuf>,
    },
    Random {
        seed: u64,
        init: RandomInit,
    },
}

/// The spread of seeded random weights.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RandomInit {
    /// Every weight matrix with this standard deviation (HF's `initializer_range`, 0.02).
    Std(f32),
    /// Standard deviation `1 / sqrt(fan_in)` per matrix (LeCun): keeps activations and
    /// attention logits of order one in a narrow model, where 0.02 (tuned for widths in the
    /// thousands) makes every projection shrink its input ~8x and attention uniform.
    FanIn,
}

/// A read-only store of model weights addressed by hub key names.
pub struct Weights {
    source: Source,
    dtype: DType,
    device: Device,
    vision_prefix: String,
    text_prefix: String,
}

/// `files` as one comma-separated list, for error messages.
fn list_files(files: &[PathBuf]) -> String {
    files
        .iter()
        .map(|f| f.display().to_string())
        .collect::<Vec<_>>()
        .join(", ")
}

/// Lists the safetensors files of a checkpoint directory: the shards named by
/// `model.safetensors.index.json` when present, else `model.safetensors`, else every `*.safetensors`.
pub fn checkpoint_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let index = dir.join("model.safetensors.index.json");
    if index.exists() {
        let text = std::fs::read_to_string(&index)
            .with_context(|| format!("reading {}", index.display()))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", index.display()))?;
        let map = v
            .get("weight_map")
            .and_then(|m| m.as_object())
            .ok_or_else(|| anyhow!("{}: missing object `weight_map`", index.display()))?;
        let mut files: Vec<String> = map
            .values()
            .map(|f| {
                f.as_str()
                    .map(str::to_string)
                    .ok_or_else(|| anyhow!("{}: non-string file in weight_map", index.display()))
            })
            .collect::<Result<_>>()?;
        files.sort();
        files.dedup();
        let paths: Vec<PathBuf> = files.iter().map(|f| dir.join(f)).collect();
        for p in &paths {
            if !p.exists() {
                bail!(
                    "{} names shard {} which does not exist",
                    index.display(),
                    p.display()
                );
            }
        }
        return Ok(paths);
    }
    let single = dir.join("model.safetensors");
    if single.exists() {
        return Ok(vec![single]);
    }
    let mut all: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("listing {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "safetensors"))
        .collect();
    all.sort();
    if all.is_empty() {
        bail!("no *.safetensors weights in {}", dir.display());
    }
    Ok(all)
}

fn is_norm_weight(key: &str) -> bool {
    key.ends_with("norm.weight")
        || key.ends_with("norm1.weight")
        || key.ends_with("norm2.weight")
        || key.ends_with("ln_q.weight")
}

impl Weights {
    /// Opens the safetensors of checkpoint directory `dir` (memory-mapped; tensors load lazily).
    pub fn from_dir(dir: &Path, dtype: DType, device: &Device) -> Result<Self> {
        let files = checkpoint_files(dir)?;
        Self::from_files(&files, dtype, device)
    }

    /// Opens the given safetensors files as one store.
    pub fn from_files(files: &[PathBuf], dtype: DType, device: &Device) -> Result<Self> {
        // SAFETY: the files are memory-mapped read-only; they must not be modified while open.
        let st = unsafe { MmapedSafetensors::multi(files) }
            .with_context(|| format!("opening safetensors {}", list_files(files)))?;
        let mut w = Weights {
            source: Source::Files {
                st,
                files: files.to_vec(),
            },
            dtype,
            device: device.clone(),
            vision_prefix: "visual.".into(),
            text_prefix: "model.".into(),
        };
        if !w.raw_contains("visual.patch_embed.proj.weight")
            && w.raw_contains("model.visual.patch_embed.proj.weight")
        {
            w.vision_prefix = "model.visual.".into();
        }
        if !w.raw_contains("model.embed_tokens.weight")
            && w.raw_contains("model.language_model.embed_tokens.weight")
        {
            w.text_prefix = "model.language_model.".into();
        }
        Ok(w)
    }

    /// Seeded random weights (uniform with standard deviation `std`; norm weights 1, biases 0).
    pub fn random(seed: u64, std: f32, dtype: DType, device: &Device) -> Self {
        Self::random_init(seed, RandomInit::Std(std), dtype, device)
    }

    /// Seeded random weights with the spread `init` (uniform; norm weights 1, biases 0).
    pub fn random_init(seed: u64, init: RandomInit, dtype: DType, device: &Device) -> Self {
        Weights {
            source: Source::Random { seed, init },
            dtype,
            device: device.clone(),
            vision_prefix: "visual.".into(),
            text_prefix: "model.".into(),
        }
    }

    /// The dtype tensors are converted to.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The device tensors are placed on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Whether the files use the long names (`model.visual.*`, `model.language_model.*`).
    pub fn uses_long_names(&self) -> (bool, bool) {
        (
            self.vision_prefix != "visual.",
            self.text_prefix != "model.",
        )
    }

    /// Maps a hub key to the key stored in the files.
    pub fn file_key(&self, hub_key: &str) -> String {
        if let Some(rest) = hub_key.strip_prefix("visual.") {
            format!("{}{rest}", self.vision_prefix)
        } else if let Some(rest) = hub_key.strip_prefix("model.") {
            format!("{}{rest}", self.text_prefix)
        } else {
            hub_key.to_string()
        }
    }

    fn raw_contains(&self, key: &str) -> bool {
        match &self.source {
            Source::Files { st, .. } => st.get(key).is_ok(),
            Source::Random { .. } => true,
        }
    }

    /// Whether the hub key is present (always true for random weights, except an untied `lm_head`
    /// which random weights also provide).
    pub fn contains(&self, hub_key: &str) -> bool {
        self.raw_contains(&self.file_key(hub_key))
    }

    /// Whether these are random weights.
    pub fn is_random(&self) -> bool {
        matches!(self.source, Source::Random { .. })
    }

    /// Loads the tensor with hub name `hub_key`, checks its shape and converts it to the store dtype.
    pub fn get(&self, hub_key: &str, shape: &[usize]) -> Result<Tensor> {
        let key = self.file_key(hub_key);
        match &self.source {
            Source::Files { st, files } => {
                let view = st.get(&key).map_err(|_| {
                    anyhow!(
                        "checkpoint is missing tensor `{key}` (hub name `{hub_key}`) in {}",
                        list_files(files)
                    )
                })?;
                if view.shape() != shape {
                    bail!(
                        "checkpoint tensor `{key}` has shape {:?}, expected {:?}",
                        view.shape(),
                        shape
                    );
                }
                let t = st
                    .load(&key, &self.device)
                    .with_context(|| format!("loading tensor `{key}`"))?;
                Ok(t.to_dtype(self.dtype)?)
            }
            Source::Random { seed, init } => {
                let std = match *init {
                    RandomInit::Std(s) => s,
                    RandomInit::FanIn => {
                        let fan_in: usize = shape.iter().skip(1).product();
                        1.0 / (fan_in.max(1) as f32).sqrt()
                    }
                };
                let n: usize = shape.iter().product();
                let data: Vec<f32> = if is_norm_weight(hub_key) {
                    vec![1.0; n]
                } else if hub_key.ends_with(".bias") {
                    vec![0.0; n]
                } else {
                    let mut h: u64 = seed ^ 0x9E37_79B9_7F4A_7C15;
                    for b in hub_key.bytes() {
                        h = (h ^ b as u64).wrapping_mul(0x100_0000_01B3);
                    }
                    let a = std * 3f32.sqrt();
                    let chunk = 1 << 16;
                    let mut v = vec![0f32; n];
                    v.par_chunks_mut(chunk).enumerate().for_each(|(i, c)| {
                        let mut rng =
                            rand_chacha::ChaCha8Rng::seed_from_u64(h.wrapping_add(i as u64));
                        for x in c.iter_mut() {
                            *x = rng.random_range(-a..a);
                        }
                    });
                    v
                };
                Ok(Tensor::from_vec(data, shape, &self.device)?.to_dtype(self.dtype)?)
            }
        }
    }
}

impl Weights {
    /// This store as a [`VarBuilder`] at the root: `vb.pp("model").pp("layers").pp(0)` and so
    /// on address the hub names, as in candle-transformers.
    pub fn into_var_builder(self) -> VarBuilder<'static> {
        let (dtype, device) = (self.dtype, self.device.clone());
        VarBuilder::from_backend(Box::new(self), dtype, device)
    }
}

/// The store behind a [`VarBuilder`]: names are hub keys, shapes are checked, errors name the
/// key and the files.
impl SimpleBackend for Weights {
    fn get(
        &self,
        shape: Shape,
        name: &str,
        _hints: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let t = Weights::get(self, name, shape.dims())
            .map_err(|e| candle_core::Error::Msg(format!("{e:#}")))?;
        t.to_dtype(dtype)?.to_device(dev)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        match &self.source {
            Source::Files { st, .. } => st.load(&self.file_key(name), dev)?.to_dtype(dtype),
            Source::Random { .. } => Err(candle_core::Error::Msg(format!(
                "random weights need a shape: `{name}`"
            ))),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.contains(name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn std_of(t: &Tensor) -> f32 {
        let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        let m = v.iter().sum::<f32>() / v.len() as f32;
        (v.iter().map(|x| (x - m).powi(2)).sum::<f32>() / v.len() as f32).sqrt()
    }

    /// `FanIn` gives each matrix the spread `1/sqrt(fan_in)`; `Std` one spread for all; norms
    /// stay 1 and biases 0 either way, and a seed reproduces its weights.
    #[test]
    fn random_weights_have_the_requested_spread() -> Result<()> {
        let dev = Device::Cpu;
        let fan = Weights::random_init(3, RandomInit::FanIn, DType::F32, &dev);
        let q = fan.get("model.layers.0.self_attn.q_proj.weight", &[64, 64])?;
        let patch = fan.get("visual.patch_embed.proj.weight", &[32, 3, 2, 14, 14])?;
        assert!((std_of(&q) - 0.125).abs() < 0.01, "{}", std_of(&q));
        let want = 1.0 / (1176f32).sqrt();
        assert!(
            (std_of(&patch) - want).abs() < 0.1 * want,
            "{}",
            std_of(&patch)
        );
        let fixed = Weights::random(3, 0.02, DType::F32, &dev);
        let q2 = fixed.get("model.layers.0.self_attn.q_proj.weight", &[64, 64])?;
        assert!((std_of(&q2) - 0.02).abs() < 0.002);
        let norm = fan.get("model.layers.0.input_layernorm.weight", &[64])?;
        assert_eq!(norm.to_vec1::<f32>()?, vec![1.0; 64]);
        let again = Weights::random_init(3, RandomInit::FanIn, DType::F32, &dev);
        let q3 = again.get("model.layers.0.self_attn.q_proj.weight", &[64, 64])?;
        assert_eq!(q.to_vec2::<f32>()?, q3.to_vec2::<f32>()?);
        Ok(())
    }
}
