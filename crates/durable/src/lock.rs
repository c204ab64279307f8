//! The exclusive lock a long job (prepare, train, pretrain, eval, ablation) holds on its output.
//!
//! The lock is an OS file lock (`flock`) on a small file holding the owner's pid, so the OS
//! releases it when the process dies, however it dies (`kill -9` included); the file itself
//! stays behind, harmless, and is reused by the next run.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

/// A held lock; released when dropped (or when the process ends).
#[derive(Debug)]
pub struct OutputLock {
    file: File,
    path: PathBuf,
}

impl OutputLock {
    /// The lock file of an output folder: `<dir>/.lock`.
    pub fn path_for_dir(dir: &Path) -> PathBuf {
        dir.join(".lock")
    }

    /// The lock file of an output file: `.<name>.lock` beside it.
    pub fn path_for_file(file: &Path) -> PathBuf {
        let name = file
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_else(|| "out".into());
        file.parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."))
            .join(format!(".{name}.lock"))
    }

    /// Locks the output folder `dir` (created if absent) for `job` (named in the error).
    pub fn dir(dir: &Path, job: &str) -> Result<OutputLock> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        Self::at(&Self::path_for_dir(dir), dir, job)
    }

    /// Locks the output file `file` (its lock file sits beside it) for `job`.
    pub fn file(file: &Path, job: &str) -> Result<OutputLock> {
        let lock = Self::path_for_file(file);
        if let Some(dir) = lock.parent() {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        Self::at(&lock, file, job)
    }

    fn at(lock: &Path, what: &Path, job: &str) -> Result<OutputLock> {
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(lock)
            .with_context(|| format!("opening the lock file {}", lock.display()))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                let mut holder = String::new();
                let _ = file.read_to_string(&mut holder);
                let holder = holder.trim();
                let who = if holder.is_empty() {
                    "another process".to_string()
                } else {
                    format!("process {holder}")
                };
                bail!(
                    "{} is in use: {who} holds its lock {} (another `{job}` writing there?); \
                     wait for it to finish or choose another output",
                    what.display(),
                    lock.display()
                );
            }
            Err(TryLockError::Error(e)) => {
                return Err(e).with_context(|| format!("locking {}", lock.display()))
            }
        }
        file.set_len(0)
            .and_then(|_| file.seek(SeekFrom::Start(0)))
            .and_then(|_| writeln!(file, "{}", std::process::id()))
            .and_then(|_| file.flush())
            .with_context(|| format!("writing the pid into {}", lock.display()))?;
        Ok(OutputLock {
            file,
            path: lock.to_path_buf(),
        })
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for OutputLock {
    fn drop(&mut self) {
        let _ = self.file.set_len(0);
        let _ = self.file.unlock();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_names_the_holder_and_a_released_one_is_taken_again() -> Result<()> {
        let dir = tempfile::tempdir()?;
        let out = dir.path().join("run");
        let first = OutputLock::dir(&out, "train")?;
        let err = format!("{:#}", OutputLock::dir(&out, "train").unwrap_err());
        assert!(
            err.contains(&format!("process {}", std::process::id())),
            "{err}"
        );
        assert!(err.contains("run"), "{err}");
        drop(first);
        let _again = OutputLock::dir(&out, "train")?;
        let f = dir.path().join("r.jsonl");
        let _a = OutputLock::file(&f, "eval")?;
        assert!(OutputLock::file(&f, "eval").is_err());
        assert!(!f.exists());
        Ok(())
    }
}
