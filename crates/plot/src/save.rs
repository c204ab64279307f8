//! Writing a rendered chart to disk as PNG, atomically.

use std::fs::{self, File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result};
use image::codecs::png::PngEncoder;
use image::{ExtendedColorType, ImageEncoder};

use crate::chart::{render, Chart};

/// Distinguishes temporary files created by concurrent saves within one process.
static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// Renders `chart` and writes it to `path` as a PNG.
///
/// The image goes to a temporary file in the same directory, which is then renamed over
/// `path`, so readers never see a half-written file; the temporary file is removed if
/// anything fails. Errors name `path` (and the chart title when rendering fails).
pub fn save_png(chart: &Chart, width: u32, height: u32, path: &Path) -> Result<()> {
    let img =
        render(chart, width, height).with_context(|| format!("rendering {}", path.display()))?;
    let tmp = temp_path(path)?;
    let written = write_png(&tmp, &img).and_then(|()| {
        fs::rename(&tmp, path)
            .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
    });
    if written.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    written.with_context(|| format!("writing PNG {}", path.display()))
}

/// A fresh temporary-file name next to `path`.
fn temp_path(path: &Path) -> Result<PathBuf> {
    let name = path
        .file_name()
        .with_context(|| format!("writing PNG {}: path has no file name", path.display()))?;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let nanos = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    let n = TEMP_COUNTER.fetch_add(1, Ordering::Relaxed);
    let tmp_name = format!(
        ".{}.{}-{n}-{nanos}.tmp",
        name.to_string_lossy(),
        std::process::id()
    );
    Ok(dir.join(tmp_name))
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
