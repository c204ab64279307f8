//! Parity check against a reference fixture (the file set of `fixtures/var/` at the repository
//! root): recomputes every tensor of `expected.safetensors` and compares it with a stated tolerance.
//!
//! Tolerances: token indices equal at scales 1-4 and >= 99% equal overall; f32 tensors within
//! `1e-4·max(1, max|expected|)`; images within 2/255 (on the [0,1] scale; [-1,1] images are
//! compared at 4/255).

use crate::config::DEFAULT_PATCH_NUMS;
use crate::generate::{generate, GenOptions};
use crate::image_io::{images_to_tensor, load_rgb, preprocess, Preprocess};
use crate::sample::SampleOptions;
use crate::transformer::Var;
use crate::vqvae::{LoadOptions, VqVae};
use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Paths of one fixture.
#[derive(Clone, Debug)]
pub struct CheckInputs {
    /// VQ-VAE checkpoint.
    pub vqvae: PathBuf,
    /// VAR checkpoint.
    pub var: PathBuf,
    /// Input image (256x256 PNG).
    pub image: PathBuf,
    /// Expected tensors.
    pub expected: PathBuf,
}

impl CheckInputs {
    /// The standard file names inside a fixture folder.
    pub fn from_dir(dir: &Path) -> Self {
        Self {
            vqvae: dir.join("vqvae.pth"),
            var: dir.join("var.pth"),
            image: dir.join("input.png"),
            expected: dir.join("expected.safetensors"),
        }
    }
}

/// Result of comparing one tensor.
#[derive(Clone, Debug)]
pub struct CheckLine {
    /// Tensor name in the fixture.
    pub name: String,
    /// Human-readable measurement ("max abs diff 3.1e-6 (tol 1.0e-4)", "16/16 equal").
    pub detail: String,
    /// Whether it is within tolerance.
    pub ok: bool,
    /// Agreement fraction for index tensors (None for float tensors).
    pub agree: Option<(usize, usize)>,
}

impl std::fmt::Display for CheckLine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{:<28} {:<4} {}",
            self.name,
            if self.ok { "ok" } else { "BAD" },
            self.detail
        )
    }
}

/// All lines and the verdict.
#[derive(Clone, Debug)]
pub struct CheckReport {
    /// One line per tensor.
    pub lines: Vec<CheckLine>,
    /// True when every line and the overall index agreement pass.
    pub pass: bool,
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    if a.dims() != b.dims() {
        bail!("shape {:?} vs expected {:?}", a.dims(), b.dims());
    }
    Ok((a.to_dtype(DType::F32)? - b.to_dtype(DType::F32)?)?
        .abs()?
        .flatten_all()?
        .max(0)?
        .to_scalar::<f32>()?)
}

fn max_abs(a: &Tensor) -> Result<f32> {
    Ok(a.to_dtype(DType::F32)?
        .abs()?
        .flatten_all()?
        .max(0)?
        .to_scalar::<f32>()?)
}

fn float_line(name: &str, got: &Tensor, want: &Tensor, tol: f32) -> Result<CheckLine> {
    let d = max_abs_diff(got, want).with_context(|| format!("comparing `{name}`"))?;
    Ok(CheckLine {
        name: name.to_string(),
        detail: format!("max abs diff {d:.3e} (tol {tol:.1e})"),
        ok: d <= tol,
        agree: None,
    })
}

fn rel_tol(want: &Tensor) -> Result<f32> {
    Ok(1e-4 * max_abs(want)?.max(1.0))
}

fn read_meta(dir: &Path) -> Option<serde_json::Value> {
    let s = std::fs::read_to_string(dir.join("meta.json")).ok()?;
    serde_json::from_str(&s).ok()
}

/// Reads `class_label` and `cfg` of the greedy generation from the fixture's `meta.json` when
/// present (defaults: class 3, cfg 1.5).
fn generation_meta(dir: &Path) -> (u32, f64) {
    let meta = read_meta(dir);
    let g = meta.as_ref().and_then(|m| m.get("generation"));
    let class = g
        .and_then(|g| g.get("class_label"))
        .and_then(|v| v.as_u64())
        .unwrap_or(3) as u32;
    let cfg = g
        .and_then(|g| g.get("cfg"))
        .and_then(|v| v.as_f64())
        .unwrap_or(1.5);
    (class, cfg)
}

/// The scale schedule of a fixture: `vqvae.patch_nums` of its `meta.json` (next to
/// `expected.safetensors`), or the default 10 scales when absent.
pub fn fixture_patch_nums(dir: &Path) -> Result<Vec<usize>> {
    let Some(meta) = read_meta(dir) else {
        return Ok(DEFAULT_PATCH_NUMS.to_vec());
    };
    match meta.get("vqvae").and_then(|v| v.get("patch_nums")) {
        None => Ok(DEFAULT_PATCH_NUMS.to_vec()),
        Some(v) => serde_json::from_value(v.clone()).with_context(|| {
            format!(
                "{}: `vqvae.patch_nums` is not a list of integers: {v}",
                dir.join("meta.json").display()
            )
        }),
    }
}

/// Recomputes every tensor of the fixture and compares.
pub fn run_check(inp: &CheckInputs, device: &Device) -> Result<CheckReport> {
    let expected: HashMap<String, Tensor> =
        candle_core::safetensors::load(&inp.expected, device)
            .with_context(|| format!("{}: cannot read expected tensors", inp.expected.display()))?;
    let want = |k: &str| -> Result<&Tensor> {
        expected
            .get(k)
            .with_context(|| format!("{}: missing tensor `{k}`", inp.expected.display()))
    };
    let dir = inp.expected.parent().unwrap_or(Path::new("."));
    let patch_nums = fixture_patch_nums(dir)?;
    let opts = LoadOptions {
        patch_nums,
        ..LoadOptions::default()
    };
    let vae = VqVae::load_with(&inp.vqvae, device, &opts)?;
    let var = Var::load(&inp.var, device, &vae.cfg.patch_nums, None)?;
    let size = vae.image_size() as u32;
    let img = load_rgb(&inp.image)?;
    let img = preprocess(&img, size, Preprocess::Strict)
        .with_context(|| format!("{}", inp.image.display()))?;
    let x = images_to_tensor(&[img], device)?;
    let mut lines = Vec::new();
    if let Some(w) = expected.get("input") {
        lines.push(float_line("input", &x, w, 1e-6)?);
    }

    // Encoder + quant_conv.
    let f = vae.encode_f(&x)?;
    let w = want("f")?;
    lines.push(float_line("f", &f, w, rel_tol(w)?)?);

    // Tokens per scale.
    let sn = vae.cfg.patch_nums.len();
    let (idx, _) = vae.quantize.encode(&f, sn)?;
    let (mut tot_eq, mut tot) = (0, 0);
    let mut gt_idx = Vec::with_capacity(sn);
    for (si, got) in idx.iter().enumerate() {
        let name = format!("idx_scale{}", si + 1);
        let w = want(&name)?.to_dtype(DType::I64)?;
        let wv: Vec<i64> = w.flatten_all()?.to_vec1()?;
        let gv: Vec<u32> = got.flatten_all()?.to_vec1()?;
        if wv.len() != gv.len() {
            bail!("`{name}`: {} tokens vs expected {}", gv.len(), wv.len());
        }
        let eq = wv
            .iter()
            .zip(&gv)
            .filter(|(a, b)| **a == **b as i64)
            .count();
        tot_eq += eq;
        tot += wv.len();
        let ok = si >= 4 || eq == wv.len();
        lines.push(CheckLine {
            name,
            detail: format!(
                "{eq}/{} equal{}",
                wv.len(),
                if si < 4 { " (must all match)" } else { "" }
            ),
            ok,
            agree: Some((eq, wv.len())),
        });
        let ids: Vec<u32> = wv
            .iter()
            .map(|&v| {
                u32::try_from(v)
                    .ok()
                    .filter(|&u| (u as usize) < vae.cfg.vocab_size)
            })
            .collect::<Option<_>>()
            .with_context(|| format!("`idx_scale{}` holds an id outside the vocabulary", si + 1))?;
        gt_idx.push(Tensor::from_vec(ids, got.dims(), device)?);
    }
    let overall_ok = tot_eq as f64 >= 0.99 * tot as f64;
    lines.push(CheckLine {
        name: "idx_overall".into(),
        detail: format!(
            "{tot_eq}/{tot} equal ({:.2}%, need >= 99%)",
            100.0 * tot_eq as f64 / tot as f64
        ),
        ok: overall_ok,
        agree: Some((tot_eq, tot)),
    });

    // f_hat and decodes, from the reference tokens (isolates decode numerics from argmin ties).
    let k4 = 4.min(sn);
    let fhat4 = vae.quantize.idx_to_fhat(&gt_idx[..k4])?;
    let fhat_all = vae.quantize.idx_to_fhat(&gt_idx)?;
    for (name, got) in [("fhat_scale4", &fhat4), ("fhat_all", &fhat_all)] {
        let w = want(name)?;
        lines.push(float_line(name, got, w, rel_tol(w)?)?);
    }
    for (name, fh) in [("rec_scale4", &fhat4), ("rec_all", &fhat_all)] {
        let rec = vae.fhat_to_img(fh)?;
        // [-1,1] images: 2/255 on the [0,1] scale is 4/255 here.
        lines.push(float_line(name, &rec, want(name)?, 4.0 / 255.0)?);
    }

    // Transformer: teacher-forced logits and greedy generation.
    let (class, cfg) = generation_meta(dir);
    let logits_name = format!("var_logits_class{class}");
    let xin = vae.quantize.idx_to_var_input(&gt_idx)?;
    let logits = var.forward_teacher(&[class], &xin)?;
    let w = want(&logits_name)?;
    lines.push(float_line(&logits_name, &logits, w, rel_tol(w)?)?);
    // Named after Python's float formatting (`cfg 2.0` -> `var_greedy_cfg2p0_class2`).
    let suffix = format!("_class{class}");
    let mut gen_names: Vec<&String> = expected
        .keys()
        .filter(|k| k.starts_with("var_greedy_cfg") && k.ends_with(&suffix))
        .collect();
    gen_names.sort();
    let gen_name = gen_names.first().map(|s| s.to_string()).with_context(|| {
        format!(
            "{}: missing tensor `var_greedy_cfg<cfg>{suffix}`",
            inp.expected.display()
        )
    })?;
    let opts = GenOptions {
        labels: vec![class],
        cfg,
        sample: SampleOptions {
            top_k: 1,
            top_p: 0.0,
        },
        seed: 0,
    };
    let out = generate(&var, &vae, &opts, &[])?;
    lines.push(float_line(
        &gen_name,
        &out.image,
        want(&gen_name)?,
        2.0 / 255.0,
    )?);

    let pass = lines.iter().all(|l| l.ok);
    Ok(CheckReport { lines, pass })
}
