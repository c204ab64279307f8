//! File primitives: atomic writes (temp file + rename), JSON / gzip JSON with errors naming the
//! file, and the RGBA PNG views.

use std::io::{Read, Write};
use std::path::Path;

use anyhow::Context;
use image::RgbImage;
use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::env::Views;

/// Writes `bytes` to `path` atomically (the workspace's one helper, [`durable::write_atomic`]).
pub use durable::write_atomic;

/// Serialises `value` as pretty JSON and writes it atomically.
pub fn write_json<T: Serialize + ?Sized>(path: &Path, value: &T) -> anyhow::Result<()> {
    let bytes = serde_json::to_vec_pretty(value)
        .with_context(|| format!("serialising {}", path.display()))?;
    write_atomic(path, &bytes)
}

/// Serialises `value` as JSON, gzips it and writes it atomically.
pub fn write_json_gz<T: Serialize + ?Sized>(path: &Path, value: &T) -> anyhow::Result<()> {
    let json =
        serde_json::to_vec(value).with_context(|| format!("serialising {}", path.display()))?;
    // Fixed header (no mtime, no name) so equal content gives equal bytes.
    let mut enc = flate2::GzBuilder::new()
        .mtime(0)
        .write(Vec::new(), flate2::Compression::default());
    enc.write_all(&json)?;
    let bytes = enc.finish()?;
    write_atomic(path, &bytes)
}

/// Reads a JSON file; errors name the file (and serde names the field and position).
pub fn read_json<T: DeserializeOwned>(path: &Path) -> anyhow::Result<T> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_slice(&bytes).with_context(|| format!("parsing {}", path.display()))
}

/// Reads a JSON-lines file: one value per non-blank line; a line that does not parse is an error
/// naming the file and the line.
pub fn read_jsonl<T: DeserializeOwned>(path: &Path) -> anyhow::Result<Vec<T>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l).with_context(|| format!("{} line {}", path.display(), i + 1))
        })
        .collect()
}

/// Reads a gzip-compressed JSON file.
pub fn read_json_gz<T: DeserializeOwned>(path: &Path) -> anyhow::Result<T> {
    let f = std::fs::File::open(path).with_context(|| format!("reading {}", path.display()))?;
    let mut s = Vec::new();
    flate2::read::GzDecoder::new(f)
        .read_to_end(&mut s)
        .with_context(|| format!("decompressing {}", path.display()))?;
    serde_json::from_slice(&s).with_context(|| format!("parsing {}", path.display()))
}

/// The three view file names in the official order.
pub const VIEW_FILES: [&str; 3] = ["left.png", "front.png", "right.png"];

/// Encodes an RGB image as an RGBA PNG (opaque), as `display_env` saves views.
pub fn encode_rgba_png(img: &RgbImage) -> anyhow::Result<Vec<u8>> {
    let (w, h) = img.dimensions();
    let mut rgba = Vec::with_capacity((w * h * 4) as usize);
    for p in img.pixels() {
        rgba.extend_from_slice(&[p[0], p[1], p[2], 255]);
    }
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(&rgba, w, h, image::ExtendedColorType::Rgba8)
        .context("encoding PNG")?;
    Ok(out)
}

use image::ImageEncoder;

/// Writes the three views of one step into `dir` (`left.png`, `front.png`, `right.png`).
pub fn write_views(dir: &Path, views: &Views) -> anyhow::Result<()> {
    for (name, img) in VIEW_FILES
        .iter()
        .zip([&views.left, &views.front, &views.right])
    {
        write_atomic(&dir.join(name), &encode_rgba_png(img)?)?;
    }
    Ok(())
}

/// Reads one view PNG (any colour type) as RGB; a missing or corrupt file is an error naming it.
pub fn read_view(path: &Path) -> anyhow::Result<RgbImage> {
    let img = image::open(path).with_context(|| format!("reading image {}", path.display()))?;
    Ok(img.to_rgb8())
}

/// Reads the three views of one step folder.
pub fn read_views(dir: &Path) -> anyhow::Result<Views> {
    Ok(Views {
        left: read_view(&dir.join(VIEW_FILES[0]))?,
        front: read_view(&dir.join(VIEW_FILES[1]))?,
        right: read_view(&dir.join(VIEW_FILES[2]))?,
    })
}
