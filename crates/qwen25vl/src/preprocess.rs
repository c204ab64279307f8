//! The Qwen2-VL image processor as used by the hub checkpoints (`Qwen2VLImageProcessor`, PIL
//! path): `smart_resize` (round-half-to-even), PIL bicubic resampling (Pillow's two-pass
//! fixed-point convolution), rescale, CLIP mean/std normalisation, temporal doubling and the
//! patch flattening order, plus `image_grid_thw`.

use crate::vision::Grid;
use anyhow::{anyhow, bail, Context, Result};
use candle_core::{Device, Tensor};
use image::RgbImage;
use rayon::prelude::*;
use std::path::Path;

/// OPENAI CLIP mean.
pub const CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
/// OPENAI CLIP std (the reference's literal values).
#[allow(clippy::excessive_precision)]
pub const CLIP_STD: [f32; 3] = [0.268_629_54, 0.261_302_58, 0.275_777_11];

/// Image processor settings (`preprocessor_config.json`).
#[derive(Debug, Clone, PartialEq)]
pub struct ImageProcessor {
    /// Lower bound on resized pixel count.
    pub min_pixels: usize,
    /// Upper bound on resized pixel count.
    pub max_pixels: usize,
    /// Patch side (14).
    pub patch_size: usize,
    /// Frames per temporal patch (2).
    pub temporal_patch_size: usize,
    /// Merge side (2).
    pub merge_size: usize,
    /// Per-channel mean.
    pub image_mean: [f32; 3],
    /// Per-channel std.
    pub image_std: [f32; 3],
    /// Smallest accepted input side in pixels (the original processor rejected sides below
    /// `patch_size * merge_size`; transformers >= 4.57 accepts anything >= 1).
    pub min_side: usize,
    /// Largest accepted aspect ratio (200 in the reference).
    pub max_aspect: f64,
}

impl Default for ImageProcessor {
    /// The hub checkpoints' `preprocessor_config.json` (max_pixels 12 845 056).
    fn default() -> Self {
        Self {
            min_pixels: 3136,
            max_pixels: 12_845_056,
            patch_size: 14,
            temporal_patch_size: 2,
            merge_size: 2,
            image_mean: CLIP_MEAN,
            image_std: CLIP_STD,
            min_side: 28,
            max_aspect: 200.0,
        }
    }
}

/// One preprocessed image: `[t*h*w, C*T*P*P]` rows (row-major f32) and its grid.
#[derive(Debug, Clone)]
pub struct Processed {
    /// Flattened patches.
    pub pixel_values: Vec<f32>,
    /// Number of columns of `pixel_values`.
    pub patch_dim: usize,
    /// `[grid_t, grid_h, grid_w]`.
    pub grid: Grid,
}

fn round_half_even(x: f64) -> f64 {
    x.round_ties_even()
}

impl ImageProcessor {
    /// Settings with the class default `max_pixels` (1 003 520) instead of the hub's.
    pub fn class_default() -> Self {
        Self {
            max_pixels: 1_003_520,
            ..Self::default()
        }
    }

    /// Reads `preprocessor_config.json` (legacy `min_pixels`/`max_pixels` or v5 `size`).
    pub fn from_json_file(path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        Self::from_json(&v).with_context(|| format!("in {}", path.display()))
    }

    /// Parses processor settings from JSON; missing fields keep the hub defaults.
    pub fn from_json(v: &serde_json::Value) -> Result<Self> {
        let mut p = Self::default();
        let get = |k: &str| v.get(k).and_then(|x| x.as_u64()).map(|x| x as usize);
        if let Some(s) = v.get("size").filter(|s| s.is_object()) {
            if let Some(x) = s.get("shortest_edge").and_then(|x| x.as_u64()) {
                p.min_pixels = x as usize;
            }
            if let Some(x) = s.get("longest_edge").and_then(|x| x.as_u64()) {
                p.max_pixels = x as usize;
            }
        }
        if let Some(x) = get("min_pixels") {
            p.min_pixels = x;
        }
        if let Some(x) = get("max_pixels") {
            p.max_pixels = x;
        }
        if let Some(x) = get("patch_size") {
            p.patch_size = x;
        }
        if let Some(x) = get("temporal_patch_size") {
            p.temporal_patch_size = x;
        }
        if let Some(x) = get("merge_size") {
            p.merge_size = x;
        }
        let arr3 = |k: &str| -> Result<Option<[f32; 3]>> {
            match v.get(k) {
                None => Ok(None),
                Some(a) => {
                    let a = a
                        .as_array()
                        .filter(|a| a.len() == 3)
                        .ok_or_else(|| anyhow!("`{k}` must be a list of 3 numbers"))?;
                    let mut o = [0f32; 3];
                    for (i, x) in a.iter().enumerate() {
                        o[i] = x
                            .as_f64()
                            .ok_or_else(|| anyhow!("`{k}` entry {i} is not a number"))?
                            as f32;
                    }
                    Ok(Some(o))
                }
            }
        };
        if let Some(m) = arr3("image_mean")? {
            p.image_mean = m;
        }
        if let Some(s) = arr3("image_std")? {
            p.image_std = s;
        }
        for (field, value, max) in [
            ("patch_size", p.patch_size, 1024),
            ("merge_size", p.merge_size, 64),
            ("temporal_patch_size", p.temporal_patch_size, 64),
            ("max_pixels", p.max_pixels, 1 << 28),
        ] {
            if !(1..=max).contains(&value) {
                bail!("preprocessor field `{field}` = {value} is out of range (1..={max})");
            }
        }
        if p.min_pixels > p.max_pixels {
            bail!(
                "preprocessor `min_pixels` {} exceeds `max_pixels` {}",
                p.min_pixels,
                p.max_pixels
            );
        }
        for (k, v) in [("image_mean", p.image_mean), ("image_std", p.image_std)] {
            if v.iter().any(|x| !x.is_finite()) {
                bail!("preprocessor `{k}` {v:?} has a non-finite entry");
            }
        }
        if p.image_std.contains(&0.0) {
            bail!(
                "preprocessor `image_std` {:?} has a zero entry",
                p.image_std
            );
        }
        Ok(p)
    }

    /// `smart_resize(h, w)`: the target `(height, width)`, multiples of `patch*merge`.
    pub fn smart_resize(&self, h: usize, w: usize) -> Result<(usize, usize)> {
        let factor = self.patch_size * self.merge_size;
        if h < self.min_side.max(1) || w < self.min_side.max(1) {
            bail!(
                "image of height {h} and width {w} is too small: both sides must be at least {}",
                self.min_side.max(1)
            );
        }
        let aspect = h.max(w) as f64 / h.min(w) as f64;
        if aspect > self.max_aspect {
            bail!("image of height {h} and width {w} is too elongated: aspect ratio {aspect:.1} exceeds {}", self.max_aspect);
        }
        let f = factor as f64;
        let (hf, wf) = (h as f64, w as f64);
        let mut hb = (round_half_even(hf / f) * f) as usize;
        let mut wb = (round_half_even(wf / f) * f) as usize;
        if hb * wb > self.max_pixels {
            let beta = (hf * wf / self.max_pixels as f64).sqrt();
            hb = factor.max(((hf / beta / f).floor() * f) as usize);
            wb = factor.max(((wf / beta / f).floor() * f) as usize);
        } else if hb * wb < self.min_pixels {
            let beta = (self.min_pixels as f64 / (hf * wf)).sqrt();
            hb = ((hf * beta / f).ceil() * f) as usize;
            wb = ((wf * beta / f).ceil() * f) as usize;
        }
        Ok((hb, wb))
    }

    /// Columns of `pixel_values`: `3 * temporal_patch_size * patch_size²`.
    pub fn patch_dim(&self) -> usize {
        3 * self.temporal_patch_size * self.patch_size * self.patch_size
    }

    /// Number of `<|image_pad|>` tokens an image of grid `g` takes.
    pub fn num_image_tokens(&self, g: &Grid) -> usize {
        g[0] * g[1] * g[2] / (self.merge_size * self.merge_size)
    }

    /// Preprocesses one RGB image.
    pub fn preprocess(&self, img: &RgbImage) -> Result<Processed> {
        let (w, h) = img.dimensions();
        let (th, tw) = self.smart_resize(h as usize, w as usize)?;
        let resized;
        let src = if (th, tw) == (h as usize, w as usize) {
            img
        } else {
            resized = resize_bicubic_pil(img, tw as u32, th as u32);
            &resized
        };
        Ok(self.patchify(src))
    }

    fn patchify(&self, img: &RgbImage) -> Processed {
        let (w, h) = (img.width() as usize, img.height() as usize);
        let p = self.patch_size;
        let m = self.merge_size;
        let tp = self.temporal_patch_size;
        let (gh, gw) = (h / p, w / p);
        let dim = self.patch_dim();
        let raw = img.as_raw();
        let mut norm = vec![0f32; h * w * 3];
        norm.par_chunks_mut(w * 3).enumerate().for_each(|(y, row)| {
            for x in 0..w {
                for c in 0..3 {
                    let v = raw[(y * w + x) * 3 + c] as f32 * (1.0 / 255.0);
                    row[x * 3 + c] = (v - self.image_mean[c]) / self.image_std[c];
                }
            }
        });
        let rows = gh * gw;
        let mut out = vec![0f32; rows * dim];
        out.par_chunks_mut(dim).enumerate().for_each(|(r, dst)| {
            // Row order: merged row, merged col, inner row, inner col.
            let blk = r / (m * m);
            let inner = r % (m * m);
            let (br, bc) = (blk / (gw / m), blk % (gw / m));
            let (pr, pc) = (br * m + inner / m, bc * m + inner % m);
            let mut k = 0;
            for c in 0..3 {
                for _t in 0..tp {
                    for py in 0..p {
                        let y = pr * p + py;
                        for px in 0..p {
                            let x = pc * p + px;
                            dst[k] = norm[(y * w + x) * 3 + c];
                            k += 1;
                        }
                    }
                }
            }
        });
        Processed {
            pixel_values: out,
            patch_dim: dim,
            grid: [1, gh, gw],
        }
    }

    /// Preprocesses several images (in parallel) into one `[rows, patch_dim]` tensor and grids.
    pub fn preprocess_batch(
        &self,
        imgs: &[RgbImage],
        device: &Device,
    ) -> Result<(Tensor, Vec<Grid>)> {
        let done: Vec<Processed> = imgs
            .par_iter()
            .enumerate()
            .map(|(i, im)| self.preprocess(im).with_context(|| format!("image {i}")))
            .collect::<Result<_>>()?;
        let grids = done.iter().map(|p| p.grid).collect();
        let rows: usize = done
            .iter()
            .map(|p| p.pixel_values.len() / p.patch_dim)
            .sum();
        let mut data = Vec::with_capacity(rows * self.patch_dim());
        for p in &done {
            data.extend_from_slice(&p.pixel_values);
        }
        Ok((
            Tensor::from_vec(data, (rows, self.patch_dim()), device)?,
            grids,
        ))
    }
}

/// Loads an image file as RGB.
pub fn load_rgb(path: &Path) -> Result<RgbImage> {
    Ok(image::open(path)
        .with_context(|| format!("reading image {}", path.display()))?
        .to_rgb8())
}

// ---- Pillow's resampling (libImaging/Resample.c), bicubic a = -0.5, 8-bit fixed point ----

const PRECISION_BITS: u32 = 32 - 8 - 2;

fn bicubic(x: f64) -> f64 {
    let a = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * a
    } else {
        0.0
    }
}

/// Per output pixel: first source index, tap count, and fixed-point coefficients (`ksize` each).
struct Coeffs {
    ksize: usize,
    bounds: Vec<(usize, usize)>,
    kk: Vec<i32>,
}

fn precompute(in_size: usize, out_size: usize) -> Coeffs {
    let support_base = 2.0;
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = support_base * filterscale;
    let ksize = support.ceil() as usize * 2 + 1;
    let mut bounds = Vec::with_capacity(out_size);
    let mut kk = vec![0i32; out_size * ksize];
    let mut k = vec![0f64; ksize];
    for xx in 0..out_size {
        let center = (xx as f64 + 0.5) * scale;
        let ss = 1.0 / filterscale;
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
        let n = xmax.saturating_sub(xmin);
        let mut ww = 0.0;
        for (x, kx) in k.iter_mut().enumerate().take(n) {
            let w = bicubic((x as f64 + xmin as f64 - center + 0.5) * ss);
            *kx = w;
            ww += w;
        }
        for x in 0..ksize {
            let v = if x < n && ww != 0.0 {
                k[x] / ww
            } else if x < n {
                k[x]
            } else {
                0.0
            };
            let f = v * (1u32 << PRECISION_BITS) as f64;
            kk[xx * ksize + x] = if v < 0.0 {
                (f - 0.5) as i32
            } else {
                (f + 0.5) as i32
            };
        }
        bounds.push((xmin, n));
    }
    Coeffs { ksize, bounds, kk }
}

#[inline]
fn clip8(v: i64) -> u8 {
    let s = v >> PRECISION_BITS;
    s.clamp(0, 255) as u8
}

/// Resizes like `PIL.Image.resize((w, h), Image.BICUBIC)` on an RGB image: horizontal pass then
/// vertical pass, 22-bit fixed-point coefficients, clamped to u8 between the passes; a pass whose
/// size does not change is skipped.
pub fn resize_bicubic_pil(img: &RgbImage, out_w: u32, out_h: u32) -> RgbImage {
    let (in_w, in_h) = (img.width() as usize, img.height() as usize);
    let (ow, oh) = (out_w as usize, out_h as usize);
    let mut cur: Vec<u8> = img.as_raw().clone();
    let mut cw = in_w;
    let init: i64 = 1 << (PRECISION_BITS - 1);
    if ow != in_w {
        let c = precompute(in_w, ow);
        let mut out = vec![0u8; ow * in_h * 3];
        out.par_chunks_mut(ow * 3).enumerate().for_each(|(y, row)| {
            let src = &cur[y * in_w * 3..(y + 1) * in_w * 3];
            for (xx, &(xmin, n)) in c.bounds.iter().enumerate() {
                let k = &c.kk[xx * c.ksize..xx * c.ksize + n];
                let mut ss = [init; 3];
                for (x, &kx) in k.iter().enumerate() {
                    let p = (xmin + x) * 3;
                    for ch in 0..3 {
                        ss[ch] += src[p + ch] as i64 * kx as i64;
                    }
                }
                for ch in 0..3 {
                    row[xx * 3 + ch] = clip8(ss[ch]);
                }
            }
        });
        cur = out;
        cw = ow;
    }
    if oh != in_h {
        let c = precompute(in_h, oh);
        let mut out = vec![0u8; cw * oh * 3];
        out.par_chunks_mut(cw * 3)
            .enumerate()
            .for_each(|(yy, row)| {
                let (ymin, n) = c.bounds[yy];
                let k = &c.kk[yy * c.ksize..yy * c.ksize + n];
                for x in 0..cw {
                    let mut ss = [init; 3];
                    for (y, &ky) in k.iter().enumerate() {
                        let p = ((ymin + y) * cw + x) * 3;
                        for ch in 0..3 {
                            ss[ch] += cur[p + ch] as i64 * ky as i64;
                        }
                    }
                    for ch in 0..3 {
                        row[x * 3 + ch] = clip8(ss[ch]);
                    }
                }
            });
        cur = out;
    }
    RgbImage::from_raw(cw as u32, oh as u32, cur).expect("buffer size matches")
}
