//! The fixture comparison behind `fantasyvln model check`: preprocessing, M-RoPE positions,
//! image embeddings, logits and greedy generation against reference outputs of transformers.
//!
//! A fixture directory holds `config.json`, `model.safetensors`, `image0.png`, `image1.png`, ...,
//! `expected.safetensors` and optionally `meta.json` (image processor settings).

use crate::generate::{GenerateOptions, Generator, Prompt, Sampling};
use crate::model::{ForwardInput, Qwen25VL};
use crate::ops::ForwardMode;
use crate::preprocess::{load_rgb, ImageProcessor};
use crate::vision::Grid;
use anyhow::{anyhow, bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use std::collections::HashMap;
use std::path::Path;

/// Tolerances of the check.
#[derive(Debug, Clone, Copy)]
pub struct Tolerances {
    /// Max |Δ| of preprocessed pixels vs `pixel_values_pil`.
    pub pixels_max: f32,
    /// Mean |Δ| of preprocessed pixels.
    pub pixels_mean: f32,
    /// Max |Δ| of `image_embeds` and `logits` (f32).
    pub model_max: f32,
    /// In half precision (bf16/f16 weights): max |Δ| of `image_embeds` and `logits` as a
    /// fraction of the reference tensor's largest |value|.
    pub half_rel: f32,
}

impl Default for Tolerances {
    fn default() -> Self {
        Self {
            pixels_max: 0.031,
            pixels_mean: 1e-3,
            model_max: 1e-4,
            // bf16 keeps 8 bits of mantissa (relative step 2^-8 = 3.9e-3); through the tiny
            // fixture's layers the CPU's bf16 logits are off by up to ~1.5% of their range.
            half_rel: 0.05,
        }
    }
}

/// One comparison result.
#[derive(Debug, Clone)]
pub struct CheckLine {
    /// What was compared.
    pub name: String,
    /// Whether it is within tolerance.
    pub ok: bool,
    /// Human-readable figures.
    pub detail: String,
}

impl std::fmt::Display for CheckLine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{:<18} {} {}",
            self.name,
            if self.ok { "ok  " } else { "FAIL" },
            self.detail
        )
    }
}

/// All comparisons of one fixture.
#[derive(Debug, Clone, Default)]
pub struct CheckReport {
    /// One line per comparison.
    pub lines: Vec<CheckLine>,
}

impl CheckReport {
    /// True when every comparison passed (and there was at least one).
    pub fn passed(&self) -> bool {
        !self.lines.is_empty() && self.lines.iter().all(|l| l.ok)
    }
}

/// The largest `|a - b|` over all elements, computed in f64 (exact for f32 and f64 inputs);
/// tensors of different shapes are an error naming both shapes.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> Result<f64> {
    if a.dims() != b.dims() {
        bail!("shape {:?} vs {:?}", a.dims(), b.dims());
    }
    Ok((a.to_dtype(DType::F64)? - b.to_dtype(DType::F64)?)?
        .abs()?
        .flatten_all()?
        .max(0)?
        .to_scalar::<f64>()?)
}

fn diff_stats(a: &Tensor, b: &Tensor) -> Result<(f32, f32)> {
    if a.dims() != b.dims() {
        bail!("shape {:?} vs expected {:?}", a.dims(), b.dims());
    }
    let a = a.to_device(&Device::Cpu)?;
    let b = b.to_device(&Device::Cpu)?;
    let d = (a.to_dtype(DType::F32)? - b.to_dtype(DType::F32)?)?
        .abs()?
        .flatten_all()?;
    let max = d.max(0)?.to_scalar::<f32>()?;
    let mean = d.mean(0)?.to_scalar::<f32>()?;
    Ok((max, mean))
}

fn grids_of(t: &Tensor) -> Result<Vec<Grid>> {
    let v = t.to_dtype(DType::I64)?.to_vec2::<i64>()?;
    v.iter()
        .map(|r| {
            if r.len() != 3 || r.iter().any(|&x| x <= 0) {
                bail!("bad image_grid_thw row {r:?}");
            }
            Ok([r[0] as usize, r[1] as usize, r[2] as usize])
        })
        .collect()
}

fn processor_for(dir: &Path) -> Result<ImageProcessor> {
    let meta = dir.join("meta.json");
    if meta.exists() {
        let text = std::fs::read_to_string(&meta)
            .with_context(|| format!("reading {}", meta.display()))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", meta.display()))?;
        if let Some(ip) = v.get("image_processor") {
            return ImageProcessor::from_json(ip)
                .with_context(|| format!("image_processor in {}", meta.display()));
        }
    }
    let pc = dir.join("preprocessor_config.json");
    if pc.exists() {
        return ImageProcessor::from_json_file(&pc);
    }
    Ok(ImageProcessor::class_default())
}

/// Largest |value| of `t`.
fn max_abs(t: &Tensor) -> Result<f32> {
    Ok(t.to_dtype(DType::F32)?
        .abs()?
        .flatten_all()?
        .max(0)?
        .to_scalar::<f32>()?)
}

/// Positions (rows of `[.., T, V]` logits) whose reference arg-max is among `got`'s top `k`.
fn topk_agreement(got: &Tensor, want: &Tensor, k: usize) -> Result<(usize, usize)> {
    let v = want.dim(candle_core::D::Minus1)?;
    let flat = |t: &Tensor| -> Result<Vec<Vec<f32>>> {
        Ok(t.to_device(&Device::Cpu)?
            .to_dtype(DType::F32)?
            .reshape(((), v))?
            .to_vec2::<f32>()?)
    };
    let (got, want) = (flat(got)?, flat(want)?);
    let mut hits = 0;
    for (g, w) in got.iter().zip(&want) {
        let r = w
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .map_or(0, |(i, _)| i);
        let above = g.iter().filter(|&&x| x > g[r]).count();
        hits += usize::from(above < k);
    }
    Ok((hits, want.len()))
}

/// Runs every comparison on fixture directory `dir` on the CPU in f32.
pub fn check_fixture(dir: &Path, tol: Tolerances) -> Result<CheckReport> {
    check_fixture_on(dir, tol, &Device::Cpu, DType::F32)
}

/// Runs every comparison with the model on `dev` in `dtype`. Preprocessing runs on the CPU
/// (it is CPU code everywhere). In f32 the model's outputs must match at `tol.model_max` and the
/// greedy ids exactly; in bf16/f16 they must match at `tol.half_rel` of the reference's range,
/// the reference's arg-max must be in the top 5 at every prompt position, and the greedy ids
/// are reported with how many agree (a near-tie may flip in half precision; the first token,
/// from the prompt's last logits, must agree).
pub fn check_fixture_on(
    dir: &Path,
    tol: Tolerances,
    dev: &Device,
    dtype: DType,
) -> Result<CheckReport> {
    let half = dtype != DType::F32;
    let cpu = Device::Cpu;
    let exp_path = dir.join("expected.safetensors");
    let exp: HashMap<String, Tensor> = candle_core::safetensors::load(&exp_path, &cpu)
        .with_context(|| format!("reading {}", exp_path.display()))?;
    let get = |k: &str| {
        exp.get(k)
            .ok_or_else(|| anyhow!("{} has no tensor `{k}`", exp_path.display()))
    };
    let mut rep = CheckReport::default();

    // (a) preprocessing
    let proc = processor_for(dir)?;
    let mut imgs = Vec::new();
    while dir.join(format!("image{}.png", imgs.len())).exists() {
        imgs.push(load_rgb(&dir.join(format!("image{}.png", imgs.len())))?);
    }
    let exp_grids = grids_of(get("image_grid_thw")?)?;
    if imgs.len() != exp_grids.len() {
        bail!(
            "{} has {} image*.png files but image_grid_thw has {} rows",
            dir.display(),
            imgs.len(),
            exp_grids.len()
        );
    }
    let (pv, grids) = proc.preprocess_batch(&imgs, &cpu)?;
    rep.lines.push(CheckLine {
        name: "image_grid_thw".into(),
        ok: grids == exp_grids,
        detail: format!("{grids:?} vs {exp_grids:?}"),
    });
    if let Some(pil) = exp.get("pixel_values_pil") {
        let line = match diff_stats(&pv, pil) {
            Ok((mx, mean)) => CheckLine {
                name: "pixel_values_pil".into(),
                ok: mx <= tol.pixels_max && mean <= tol.pixels_mean,
                detail: format!(
                    "max|d| {mx:.3e} (<= {}) mean|d| {mean:.3e} (<= {})",
                    tol.pixels_max, tol.pixels_mean
                ),
            },
            Err(e) => CheckLine {
                name: "pixel_values_pil".into(),
                ok: false,
                detail: e.to_string(),
            },
        };
        rep.lines.push(line);
    }

    // (b) model on the fixture's own pixel values
    let model = Qwen25VL::load(dir, dtype, dev)?;
    let input_ids = get("input_ids")?.to_dtype(DType::U32)?.to_device(dev)?;
    let ids: Vec<u32> = input_ids.flatten_all()?.to_vec1()?;
    let (pos, _delta) = model.position_ids(&ids, &exp_grids)?;
    let exp_pos = get("position_ids")?.to_dtype(DType::I64)?;
    let pos = pos.to_device(&cpu)?;
    let pos_ok = pos.dims() == exp_pos.dims()
        && pos.flatten_all()?.to_vec1::<i64>()? == exp_pos.flatten_all()?.to_vec1::<i64>()?;
    rep.lines.push(CheckLine {
        name: "position_ids".into(),
        ok: pos_ok,
        detail: format!("shape {:?}", pos.dims()),
    });

    // Fixtures made without torchvision store one pixel tensor (pixel_values == pixel_values_pil).
    let pixel_values = exp
        .get("pixel_values")
        .map(Ok)
        .unwrap_or_else(|| get("pixel_values_pil"))?
        .to_dtype(dtype)?
        .to_device(dev)?;
    let embeds = model.encode_images(&pixel_values, &exp_grids, ForwardMode::Inference)?;
    let mut model_line = |name: &str, got: &Tensor, want: &Tensor| {
        let bound = if half {
            max_abs(want).map(|m| tol.half_rel * m)
        } else {
            Ok(tol.model_max)
        };
        let line = match diff_stats(got, want).and_then(|d| Ok((d, bound?))) {
            Ok(((mx, mean), bound)) => CheckLine {
                name: name.into(),
                ok: mx <= bound,
                detail: format!("max|d| {mx:.3e} (<= {bound:.3e}) mean|d| {mean:.3e}"),
            },
            Err(e) => CheckLine {
                name: name.into(),
                ok: false,
                detail: e.to_string(),
            },
        };
        rep.lines.push(line);
    };
    model_line("image_embeds", &embeds, get("image_embeds")?);
    let logits = model.forward(
        &ForwardInput {
            input_ids: &input_ids,
            image_embeds: Some(&embeds),
            position_ids: &exp_pos.to_device(dev)?,
            attention_mask: None,
        },
        ForwardMode::Inference,
    )?;
    model_line("logits", &logits, get("logits")?);
    if half {
        let (hits, n) = topk_agreement(&logits, get("logits")?, 5)?;
        rep.lines.push(CheckLine {
            name: "logits top-5".into(),
            ok: hits == n,
            detail: format!("reference arg-max in the top 5 at {hits} of {n} positions"),
        });
    }

    // (c) greedy generation
    let gen_all: Vec<i64> = get("generated_ids")?
        .to_dtype(DType::I64)?
        .flatten_all()?
        .to_vec1()?;
    if gen_all.len() <= ids.len() {
        bail!(
            "generated_ids ({} tokens) is not longer than input_ids ({})",
            gen_all.len(),
            ids.len()
        );
    }
    let want: Vec<u32> = gen_all[ids.len()..].iter().map(|&x| x as u32).collect();
    let mut g = Generator::new(&model);
    let opts = GenerateOptions {
        max_new_tokens: want.len(),
        sampling: Sampling::Greedy,
        allowed_tokens: None,
        stop_tokens: vec![],
        ..Default::default()
    };
    let got = g.generate(
        &Prompt {
            ids: &ids,
            image_embeds: Some(&embeds),
            grids: &exp_grids,
        },
        &opts,
    )?;
    let agree = got.iter().zip(&want).take_while(|(a, b)| a == b).count();
    rep.lines.push(CheckLine {
        name: "generated_ids".into(),
        ok: if half {
            agree >= 1 && got.len() == want.len()
        } else {
            got == want
        },
        detail: format!(
            "{got:?} vs {want:?} ({agree} of {} agree from the start)",
            want.len()
        ),
    });
    Ok(rep)
}
