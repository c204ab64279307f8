//! Atomic replacement of a file: written complete under a temporary name in the same folder,
//! fsynced, renamed over the target, and the folder fsynced so the rename itself survives a
//! crash. A failure removes the temporary file and leaves the previous content untouched.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::{Context, Result};

/// Distinguishes temporary files of concurrent writes within one process.
static COUNTER: AtomicU64 = AtomicU64::new(0);

/// A fresh temporary path next to `path`: `.<name>.tmp<pid>-<n>[.<ext>]`, keeping the extension
/// so that writers choosing a format by it (images) still do.
pub fn temp_path(path: &Path) -> Result<PathBuf> {
    let dir = parent_of(path);
    let name = path
        .file_name()
        .with_context(|| format!("{} has no file name", path.display()))?
        .to_string_lossy();
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let ext = path
        .extension()
        .map(|e| format!(".{}", e.to_string_lossy()))
        .unwrap_or_default();
    Ok(dir.join(format!(".{name}.tmp{}-{n}{ext}", std::process::id())))
}

fn parent_of(path: &Path) -> &Path {
    path.parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
}

/// Writes `bytes` to `path` atomically; parent folders are created.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_with(path, |tmp| {
        let mut f = File::create(tmp).with_context(|| format!("creating {}", tmp.display()))?;
        f.write_all(bytes)
            .with_context(|| format!("writing {}", tmp.display()))
    })
}

/// Replaces `path` atomically with the file that `fill` writes at the temporary path it is
/// given (for writers that take a path: images, safetensors). Parent folders are created; the
/// file is fsynced before the rename and the folder after it.
pub fn write_atomic_with(path: &Path, fill: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let dir = parent_of(path);
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let tmp = temp_path(path)?;
    let res = fill(&tmp).and_then(|()| {
        File::open(&tmp)
            .and_then(|f| f.sync_all())
            .with_context(|| format!("syncing {}", tmp.display()))?;
        std::fs::rename(&tmp, path)
            .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
    });
    if res.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    res.with_context(|| format!("writing {}", path.display()))?;
    sync_dir(dir);
    Ok(())
}

/// Fsyncs a folder (its entries: a rename or creation in it becomes durable). Best effort: a
/// file system that cannot sync folders is not an error.
pub fn sync_dir(dir: &Path) {
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
}

/// Fsyncs every file and folder under `root` (depth first, files before their folder), so a
/// tree written under a temporary name is complete on disk before a rename publishes it.
pub fn sync_tree(root: &Path) -> Result<()> {
    for entry in std::fs::read_dir(root).with_context(|| format!("listing {}", root.display()))? {
        let entry = entry.with_context(|| format!("listing {}", root.display()))?;
        let path = entry.path();
        if entry.file_type()?.is_dir() {
            sync_tree(&path)?;
        } else {
            File::open(&path)
                .and_then(|f| f.sync_all())
                .with_context(|| format!("syncing {}", path.display()))?;
        }
    }
    sync_dir(root);
    Ok(())
}

/// Publishes the folder `dir` whole: `fill` writes it under the temporary sibling
/// `.<name>.tmp` (one a killed run left is removed first), every file under it is fsynced, and
/// it is renamed to `dir`, which must not exist yet, so `dir` is either absent or complete.
pub fn publish_dir(dir: &Path, fill: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let parent = parent_of(dir);
    std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    let name = dir
        .file_name()
        .with_context(|| format!("{} has no file name", dir.display()))?;
    let tmp = parent.join(format!(".{}.tmp", name.to_string_lossy()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).with_context(|| format!("removing {}", tmp.display()))?;
    }
    fill(&tmp)?;
    sync_tree(&tmp)?;
    std::fs::rename(&tmp, dir).with_context(|| format!("moving {} into place", dir.display()))?;
    sync_dir(parent);
    Ok(())
}

/// Whether a file name is one of [`temp_path`]'s (or of the older helpers it replaced).
pub fn is_temp_name(name: &str) -> bool {
    name.starts_with('.') && (name.contains(".tmp") || name.ends_with(".tmp"))
}

/// Removes the temporary files that runs killed mid-write left directly in `dir` (not below);
/// returns how many. Only call it while holding the folder's [`crate::OutputLock`], so that no
/// live writer owns them. A missing folder is nothing to clean.
pub fn remove_temps(dir: &Path) -> Result<usize> {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return Ok(0);
    };
    let mut n = 0;
    for entry in rd.flatten() {
        let name = entry.file_name();
        let is_file = entry.file_type().map(|t| t.is_file()).unwrap_or(false);
        if is_file && is_temp_name(&name.to_string_lossy()) {
            std::fs::remove_file(entry.path())
                .with_context(|| format!("removing {}", entry.path().display()))?;
            n += 1;
        }
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A folder appears whole; a temporary one a killed run left is cleared first; a folder
    /// already there is not replaced, and a failed fill publishes nothing.
    #[test]
    fn a_folder_is_published_whole_or_not_at_all() -> Result<()> {
        let root = tempfile::tempdir()?;
        let dir = root.path().join("out/data");
        std::fs::create_dir_all(root.path().join("out/.data.tmp/stale"))?;
        let fill = |tmp: &Path| -> Result<()> {
            std::fs::create_dir_all(tmp.join("sub"))?;
            Ok(std::fs::write(tmp.join("sub/a.txt"), b"one")?)
        };
        assert!(publish_dir(&dir, |tmp| {
            fill(tmp)?;
            anyhow::bail!("simulated failure")
        })
        .is_err());
        assert!(!dir.exists());
        publish_dir(&dir, fill)?;
        assert_eq!(std::fs::read(dir.join("sub/a.txt"))?, b"one");
        assert!(!dir.join("stale").exists());
        assert!(!root.path().join("out/.data.tmp").exists());
        assert!(publish_dir(&dir, fill).is_err());
        assert_eq!(std::fs::read(dir.join("sub/a.txt"))?, b"one");
        Ok(())
    }

    #[test]
    fn a_failed_write_keeps_the_old_file_and_leaves_no_temp() -> Result<()> {
        let dir = tempfile::tempdir()?;
        let p = dir.path().join("sub/a.txt");
        write_atomic(&p, b"one")?;
        let err = write_atomic_with(&p, |tmp| {
            std::fs::write(tmp, b"half")?;
            anyhow::bail!("simulated failure")
        });
        assert!(format!("{:#}", err.unwrap_err()).contains("a.txt"));
        assert_eq!(std::fs::read(&p)?, b"one");
        let names: Vec<_> = std::fs::read_dir(p.parent().unwrap())?
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("a.txt")]);
        let t = temp_path(&dir.path().join("x.png"))?;
        assert_eq!(t.extension().unwrap(), "png");
        sync_tree(dir.path())?;
        std::fs::write(dir.path().join(".a.txt.tmp77-0"), b"x")?;
        std::fs::write(dir.path().join("keep.txt"), b"x")?;
        assert_eq!(remove_temps(dir.path())?, 1);
        assert!(dir.path().join("keep.txt").exists());
        Ok(())
    }
}
