//! Image <-> tensor conversion and the reference preprocessing.
//!
//! VAR's data pipeline (`utils/data.py`, validation transform): resize the shorter side to
//! `round(1.125·256) = 288` with LANCZOS, center crop 256, `ToTensor()` to [0,1], then `2x-1`.
//! [`Preprocess::VarEval`] reproduces it (the `image` crate's Lanczos3 stands in for PIL's).
//! [`Preprocess::Exact`] takes images that already have the model's size unchanged (the fixture
//! inputs, the embedded simulator's 256x256 views), resizing others with the shorter side to the
//! model size and center cropping.

use anyhow::{bail, Result};
use candle_core::{DType, Device, Tensor};
use image::{imageops::FilterType, RgbImage};
use serde::{Deserialize, Serialize};

/// How images are brought to the model's square input size.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum Preprocess {
    /// VAR's evaluation transform: shorter side to 1.125·size (Lanczos), center crop.
    #[default]
    VarEval,
    /// Keep images of exactly `size x size`; others: shorter side to `size`, center crop.
    Exact,
    /// Reject any image that is not `size x size`.
    Strict,
}

impl std::str::FromStr for Preprocess {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "var" | "var-eval" => Ok(Preprocess::VarEval),
            "exact" => Ok(Preprocess::Exact),
            "strict" => Ok(Preprocess::Strict),
            _ => bail!("unknown preprocessing `{s}` (expected var-eval, exact or strict)"),
        }
    }
}

/// Resizes so that the shorter side is `short` (torchvision `Resize(int)` rounding).
fn resize_shorter(img: &RgbImage, short: u32) -> RgbImage {
    let (w, h) = img.dimensions();
    let (nw, nh) = if w <= h {
        (short, ((short as u64 * h as u64) / w as u64) as u32)
    } else {
        (((short as u64 * w as u64) / h as u64) as u32, short)
    };
    if (nw, nh) == (w, h) {
        img.clone()
    } else {
        image::imageops::resize(img, nw, nh, FilterType::Lanczos3)
    }
}

/// torchvision `CenterCrop(size)` (top/left offsets rounded as `int(round((h-size)/2))`).
fn center_crop(img: &RgbImage, size: u32) -> RgbImage {
    let (w, h) = img.dimensions();
    let left = ((w - size) as f64 / 2.0).round() as u32;
    let top = ((h - size) as f64 / 2.0).round() as u32;
    image::imageops::crop_imm(img, left, top, size, size).to_image()
}

/// Brings `img` to `size x size` per `mode`.
pub fn preprocess(img: &RgbImage, size: u32, mode: Preprocess) -> Result<RgbImage> {
    let (w, h) = img.dimensions();
    if w == 0 || h == 0 {
        bail!("image is empty ({w}x{h})");
    }
    Ok(match mode {
        Preprocess::Strict => {
            if (w, h) != (size, size) {
                bail!("image is {w}x{h}, the tokenizer expects {size}x{size}");
            }
            img.clone()
        }
        Preprocess::Exact if (w, h) == (size, size) => img.clone(),
        Preprocess::Exact => center_crop(&resize_shorter(img, size), size),
        Preprocess::VarEval => {
            let short = (1.125 * size as f64).round() as u32;
            center_crop(&resize_shorter(img, short), size)
        }
    })
}

/// Stacks square RGB images into `[B,3,H,W]` f32 in [-1,1] (`x/255·2−1`).
pub fn images_to_tensor(images: &[RgbImage], device: &Device) -> Result<Tensor> {
    let Some(first) = images.first() else {
        bail!("no images given")
    };
    let (w, h) = first.dimensions();
    let plane = (w * h) as usize;
    let mut data = vec![0f32; images.len() * 3 * plane];
    for (b, img) in images.iter().enumerate() {
        if img.dimensions() != (w, h) {
            bail!("image {b} is {:?}, image 0 is {w}x{h}", img.dimensions());
        }
        let base = b * 3 * plane;
        for (i, px) in img.pixels().enumerate() {
            for c in 0..3 {
                data[base + c * plane + i] = px.0[c] as f32 / 255.0 * 2.0 - 1.0;
            }
        }
    }
    Ok(Tensor::from_vec(
        data,
        (images.len(), 3, h as usize, w as usize),
        device,
    )?)
}

/// Converts `[B,3,H,W]` images in [-1,1] to 8-bit RGB (clamped, rounded).
pub fn tensor_to_images(x: &Tensor) -> Result<Vec<RgbImage>> {
    let (b, c, h, w) = x.dims4()?;
    if c != 3 {
        bail!("expected 3 channels, got {c}");
    }
    let data = x.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    let plane = h * w;
    Ok((0..b)
        .map(|bi| {
            let base = bi * 3 * plane;
            RgbImage::from_fn(w as u32, h as u32, |xx, yy| {
                let i = yy as usize * w + xx as usize;
                let px = |ch: usize| {
                    (((data[base + ch * plane + i].clamp(-1.0, 1.0) + 1.0) * 0.5) * 255.0).round()
                        as u8
                };
                image::Rgb([px(0), px(1), px(2)])
            })
        })
        .collect())
}

/// Loads an image file as RGB, with an error naming the file.
pub fn load_rgb(path: &std::path::Path) -> Result<RgbImage> {
    use anyhow::Context;
    Ok(image::open(path)
        .with_context(|| format!("{}: cannot read image", path.display()))?
        .to_rgb8())
}

/// Saves an image atomically (temp file + fsync + rename); the format follows the extension.
pub fn save_image_atomic(img: &RgbImage, path: &std::path::Path) -> Result<()> {
    durable::write_atomic_with(path, |tmp| Ok(img.save(tmp)?))
}
