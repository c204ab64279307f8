//! Writing a rendered chart to disk as PNG, atomically.

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::Path;

use anyhow::{Context, Result};
use image::codecs::png::PngEncoder;
use image::{ExtendedColorType, ImageEncoder};

use crate::chart::{render, Chart};

/// Renders `chart` and writes it to `path` as a PNG.
///
/// The image goes to a temporary file in the same directory, which is then renamed over
/// `path`, so readers never see a half-written file; the temporary file is removed if
/// anything fails. Errors name `path` (and the chart title when rendering fails).
pub fn save_png(chart: &Chart, width: u32, height: u32, path: &Path) -> Result<()> {
    let img =
        render(chart, width, height).with_context(|| format!("rendering {}", path.display()))?;
    // A chart goes into an existing folder: a missing one is an error, not created.
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        anyhow::ensure!(
            dir.is_dir(),
            "writing PNG {}: folder {} does not exist",
            path.display(),
            dir.display()
        );
    }
    durable::write_atomic_with(path, |tmp| write_png(tmp, &img))
        .with_context(|| format!("writing PNG {}", path.display()))
}

/// Encodes `img` as PNG into a newly created file at `tmp`, flushed to disk.
fn write_png(tmp: &Path, img: &image::RgbImage) -> Result<()> {
    let file: File = OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(tmp)
        .with_context(|| format!("creating {}", tmp.display()))?;
    let mut out = BufWriter::new(file);
    PngEncoder::new(&mut out)
        .write_image(
            img.as_raw(),
            img.width(),
            img.height(),
            ExtendedColorType::Rgb8,
        )
        .with_context(|| format!("encoding {}", tmp.display()))?;
    out.flush()
        .with_context(|| format!("writing {}", tmp.display()))?;
    out.get_ref()
        .sync_all()
        .with_context(|| format!("syncing {}", tmp.display()))?;
    Ok(())
}
