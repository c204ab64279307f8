//! The append-only JSONL logs: an appender fsynced after every append, and the repair of the
//! torn last line a killed run leaves.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde::Serialize;

pub(super) fn ends_with_newline(path: &Path) -> Result<bool> {
    let mut f = File::open(path)?;
    let len = f.metadata()?.len();
    if len == 0 {
        return Ok(true);
    }
    f.seek(SeekFrom::Start(len - 1))?;
    let mut b = [0u8; 1];
    f.read_exact(&mut b)?;
    Ok(b[0] == b'\n')
}

/// Cuts a torn (newline-less) last line off an append-only JSONL file, so appends start on a
/// fresh line. Complete lines are never touched.
pub fn repair_jsonl_tail(path: &Path) -> Result<()> {
    if !path.is_file() || ends_with_newline(path)? {
        return Ok(());
    }
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let keep = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |p| p + 1);
    let f = OpenOptions::new().write(true).open(path)?;
    f.set_len(keep as u64)
        .and_then(|_| f.sync_all())
        .with_context(|| format!("truncating the torn last line of {}", path.display()))?;
    tracing::warn!(
        "{}: cut a torn last line ({} bytes)",
        path.display(),
        bytes.len() - keep
    );
    Ok(())
}

/// An append-only JSONL log, fsynced after every append.
pub struct JsonlAppender {
    path: PathBuf,
    file: File,
}

impl JsonlAppender {
    /// Opens (creating) `path` for appending, first cutting a torn last line.
    pub fn open(path: &Path) -> Result<JsonlAppender> {
        repair_jsonl_tail(path)?;
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .with_context(|| format!("opening {}", path.display()))?;
        Ok(JsonlAppender {
            path: path.to_path_buf(),
            file,
        })
    }

    /// Appends one line per value, in one write, then fsyncs.
    pub fn append<T: Serialize>(&mut self, values: &[T]) -> Result<()> {
        let mut buf = String::new();
        for v in values {
            buf.push_str(&serde_json::to_string(v)?);
            buf.push('\n');
        }
        self.file
            .write_all(buf.as_bytes())
            .and_then(|_| self.file.sync_data())
            .with_context(|| format!("appending to {}", self.path.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn torn_tail_is_cut() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("x.jsonl");
        std::fs::write(&p, "{\"a\":1}\n{\"a\":2}\n{\"a\":").unwrap();
        repair_jsonl_tail(&p).unwrap();
        assert_eq!(
            std::fs::read_to_string(&p).unwrap(),
            "{\"a\":1}\n{\"a\":2}\n"
        );
        repair_jsonl_tail(&p).unwrap();
        assert_eq!(
            std::fs::read_to_string(&p).unwrap(),
            "{\"a\":1}\n{\"a\":2}\n"
        );
    }
}
