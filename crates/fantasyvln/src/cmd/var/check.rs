//! `var check`: recomputes every tensor of a reference fixture and reports PASS or FAIL.

use std::path::PathBuf;

use anyhow::{bail, Result};
use candle_core::Device;
use var::check::{run_check, CheckInputs};

/// Arguments of `var check`.
#[derive(clap::Args)]
pub struct CheckArgs {
    /// A fixture folder holding `vqvae.pth`, `var.pth`, `input.png`, `expected.safetensors`
    /// (the individual paths below override its files).
    #[arg(long)]
    dir: Option<PathBuf>,
    /// VQ-VAE checkpoint.
    #[arg(long)]
    vqvae: Option<PathBuf>,
    /// VAR checkpoint.
    #[arg(long)]
    var: Option<PathBuf>,
    /// Input image.
    #[arg(long)]
    image: Option<PathBuf>,
    /// Expected tensors (safetensors).
    #[arg(long)]
    expected: Option<PathBuf>,
}

pub(super) fn check(a: CheckArgs, dev: &Device) -> Result<i32> {
    let base = match &a.dir {
        Some(d) => CheckInputs::from_dir(d),
        None => {
            let (Some(vqvae), Some(var), Some(image), Some(expected)) =
                (&a.vqvae, &a.var, &a.image, &a.expected)
            else {
                bail!("var check: give --dir, or all of --vqvae, --var, --image and --expected");
            };
            CheckInputs {
                vqvae: vqvae.clone(),
                var: var.clone(),
                image: image.clone(),
                expected: expected.clone(),
            }
        }
    };
    let inp = CheckInputs {
        vqvae: a.vqvae.unwrap_or(base.vqvae),
        var: a.var.unwrap_or(base.var),
        image: a.image.unwrap_or(base.image),
        expected: a.expected.unwrap_or(base.expected),
    };
    let report = run_check(&inp, dev)?;
    for l in &report.lines {
        println!("{l}");
    }
    println!("{}", if report.pass { "PASS" } else { "FAIL" });
    Ok(if report.pass { 0 } else { 1 })
}
