//! Reading checkpoints: official PyTorch `.pth` state dicts (zip pickle) and safetensors.
//!
//! Files are read into a flat `name -> Tensor` map. Integer buffers (`lvl_1L`) and the known
//! recomputed buffers are kept out of the model; the models recompute them (spec var.md §4.4).

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use std::collections::HashMap;
use std::path::Path;

/// The on-disk format of a checkpoint, chosen from its extension.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// A PyTorch `torch.save` zip archive (`.pth`, `.pt`, `.bin`, `.ckpt`).
    Pth,
    /// A safetensors file.
    Safetensors,
}

impl Format {
    /// Detects the format from the extension of `path`.
    pub fn of(path: &Path) -> Result<Format> {
        match path
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
        {
            Some(e) if e == "safetensors" => Ok(Format::Safetensors),
            Some(e) if ["pth", "pt", "bin", "ckpt"].contains(&e.as_str()) => Ok(Format::Pth),
            _ => bail!(
                "{}: unknown checkpoint extension (expected .pth/.pt or .safetensors)",
                path.display()
            ),
        }
    }
}

/// Reads every tensor of a checkpoint, converting float tensors to `dtype` on `device` and
/// keeping integer tensors as they are.
pub fn read_checkpoint(
    path: &Path,
    dtype: DType,
    device: &Device,
) -> Result<HashMap<String, Tensor>> {
    let format = Format::of(path)?;
    if !path.is_file() {
        bail!("{}: checkpoint not found", path.display());
    }
    let raw: Vec<(String, Tensor)> = match format {
        Format::Pth => candle_core::pickle::read_all(path)
            .with_context(|| format!("{}: cannot read PyTorch state dict", path.display()))?,
        Format::Safetensors => candle_core::safetensors::load(path, &Device::Cpu)
            .with_context(|| format!("{}: cannot read safetensors", path.display()))?
            .into_iter()
            .collect(),
    };
    converted(raw, path, dtype, device)
}

/// Reads every tensor of a safetensors checkpoint held in memory (e.g. one built into a binary);
/// `name` stands for the file in error messages. Tensors are converted as by [`read_checkpoint`].
pub fn read_safetensors_bytes(
    bytes: &[u8],
    name: &Path,
    dtype: DType,
    device: &Device,
) -> Result<HashMap<String, Tensor>> {
    let raw: Vec<(String, Tensor)> = candle_core::safetensors::load_buffer(bytes, &Device::Cpu)
        .with_context(|| format!("{}: cannot read safetensors", name.display()))?
        .into_iter()
        .collect();
    converted(raw, name, dtype, device)
}

/// Float tensors to `dtype` on `device`, integer tensors moved as they are; an empty checkpoint
/// is an error naming `path`.
fn converted(
    raw: Vec<(String, Tensor)>,
    path: &Path,
    dtype: DType,
    device: &Device,
) -> Result<HashMap<String, Tensor>> {
    if raw.is_empty() {
        bail!("{}: checkpoint holds no tensors", path.display());
    }
    let mut out = HashMap::with_capacity(raw.len());
    for (name, t) in raw {
        let t = if t.dtype().is_float() {
            t.to_dtype(dtype)?.to_device(device)?
        } else {
            t.to_device(device)?
        };
        out.insert(name, t);
    }
    Ok(out)
}

/// Shape of tensor `key` in `map`, or an error naming the key and the file.
pub fn shape_of<'a>(
    map: &'a HashMap<String, Tensor>,
    key: &str,
    file: &Path,
) -> Result<&'a [usize]> {
    map.get(key)
        .map(|t| t.dims())
        .with_context(|| format!("{}: missing key `{key}`", file.display()))
}

/// Checks that tensor `key` has exactly `expected` shape, with an error naming key and shapes.
pub fn expect_shape(
    map: &HashMap<String, Tensor>,
    key: &str,
    expected: &[usize],
    file: &Path,
) -> Result<()> {
    let got = shape_of(map, key, file)?;
    if got != expected {
        bail!(
            "{}: key `{key}` has shape {got:?}, expected {expected:?}",
            file.display()
        );
    }
    Ok(())
}

/// Writes `tensors` to `path` as safetensors atomically (temp file, fsync, rename).
pub fn save_safetensors_atomic(tensors: &HashMap<String, Tensor>, path: &Path) -> Result<()> {
    durable::write_atomic_with(path, |tmp| {
        Ok(candle_core::safetensors::save(tensors, tmp)?)
    })
}
