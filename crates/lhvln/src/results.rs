//! `results.jsonl`: one [`EpisodeRecord`] per line. Reading names the file and line of a bad
//! record; writing appends and fsyncs each record so a crashed evaluation keeps what it finished.
//! No writer truncates a results file in place: a fresh run stages its records beside the file
//! and renames them over it only when it finishes ([`ResultsWriter::create_staged`] and
//! [`ResultsWriter::commit`]); a resumed run appends ([`ResultsWriter::resume`]).

use std::collections::HashSet;
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};

use anyhow::Context;

use crate::metrics::EpisodeRecord;

/// Reads every record of a results file (blank lines are skipped). Each record is validated
/// ([`EpisodeRecord::validate`]); errors name the file and the line. An episode may appear more
/// than once (files of several runs concatenated are scored as one set, as upstream does).
pub fn read_results(path: &Path) -> anyhow::Result<Vec<EpisodeRecord>> {
    let f = std::fs::File::open(path).with_context(|| format!("reading {}", path.display()))?;
    let mut out = Vec::new();

    for (i, line) in std::io::BufReader::new(f).lines().enumerate() {
        let line = line.with_context(|| format!("reading {} line {}", path.display(), i + 1))?;
        if line.trim().is_empty() {
            continue;
        }
        let r: EpisodeRecord = serde_json::from_str(&line)
            .with_context(|| format!("{} line {}", path.display(), i + 1))?;
        r.validate()
            .with_context(|| format!("{} line {}", path.display(), i + 1))?;
        out.push(r);
    }
    Ok(out)
}

/// Appends records to a results file, one fsynced line each.
#[derive(Debug)]
pub struct ResultsWriter {
    path: PathBuf,
    file: std::fs::File,
    /// Where [`ResultsWriter::commit`] moves a staged file.
    publish: Option<PathBuf>,
}

impl ResultsWriter {
    /// Creates (truncates) the file at `path` itself; only for a file nobody else reads (a
    /// staging file, or a resumed file that does not exist yet).
    fn create_in_place(path: &Path) -> anyhow::Result<ResultsWriter> {
        if let Some(dir) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        let file =
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        Ok(ResultsWriter {
            path: path.to_path_buf(),
            file,
            publish: None,
        })
    }

    /// Starts a fresh results file for `path` without touching `path` itself: records go to a
    /// staging file beside it (`.<name>.partial`), which [`ResultsWriter::commit`] renames over
    /// `path`. A run that fails before then leaves an earlier `path` as it was.
    pub fn create_staged(path: &Path) -> anyhow::Result<ResultsWriter> {
        let name = path
            .file_name()
            .with_context(|| format!("{} has no file name", path.display()))?
            .to_string_lossy();
        let staging = path.with_file_name(format!(".{name}.partial"));
        let mut w = ResultsWriter::create_in_place(&staging)?;
        w.publish = Some(path.to_path_buf());
        Ok(w)
    }

    /// Publishes a staged file at its final path (atomically, durably); a no-op for a resumed
    /// file, which is appended in place. Returns the final path.
    pub fn commit(self) -> anyhow::Result<PathBuf> {
        let Some(dst) = self.publish else {
            return Ok(self.path);
        };
        self.file
            .sync_all()
            .with_context(|| format!("syncing {}", self.path.display()))?;
        std::fs::rename(&self.path, &dst)
            .with_context(|| format!("renaming {} to {}", self.path.display(), dst.display()))?;
        if let Some(dir) = dst.parent().filter(|p| !p.as_os_str().is_empty()) {
            durable::sync_dir(dir);
        }
        Ok(dst)
    }

    /// Opens an existing file to append to (creating it if absent) and returns the episode ids it
    /// already holds. A trailing partial line (a crash mid-write) is cut off; any other bad line is
    /// an error naming the line.
    pub fn resume(path: &Path) -> anyhow::Result<(ResultsWriter, HashSet<String>)> {
        if !path.exists() {
            return Ok((ResultsWriter::create_in_place(path)?, HashSet::new()));
        }
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        let keep = match bytes.iter().rposition(|&b| b == b'\n') {
            Some(i) => i + 1,
            None => 0,
        };
        if keep < bytes.len() {
            tracing_cut(path, bytes.len() - keep);
            let f = std::fs::OpenOptions::new()
                .write(true)
                .open(path)
                .with_context(|| format!("opening {}", path.display()))?;
            f.set_len(keep as u64)
                .with_context(|| format!("truncating {}", path.display()))?;
            f.sync_all()?;
        }
        let done = read_results(path)?.into_iter().map(|r| r.episode).collect();
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(path)
            .with_context(|| format!("opening {}", path.display()))?;
        Ok((
            ResultsWriter {
                path: path.to_path_buf(),
                file,
                publish: None,
            },
            done,
        ))
    }

    /// Appends one record and fsyncs.
    pub fn append(&mut self, r: &EpisodeRecord) -> anyhow::Result<()> {
        let mut line = serde_json::to_vec(r).context("serialising an episode record")?;
        line.push(b'\n');
        self.file
            .write_all(&line)
            .and_then(|_| self.file.sync_data())
            .with_context(|| format!("appending to {}", self.path.display()))
    }

    /// The file path.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

fn tracing_cut(path: &Path, n: usize) {
    eprintln!(
        "warning: {}: dropping a partial last line ({n} bytes) left by an interrupted run",
        path.display()
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::{EpisodeKind, Robot};

    fn rec(id: &str) -> EpisodeRecord {
        EpisodeRecord {
            episode: id.into(),
            kind: EpisodeKind::Lh,
            robot: Robot::Spot,
            successes: vec![true, false],
            oracle_successes: vec![true, true],
            navigation_steps: vec![3, 4],
            navigation_errors: vec![0.5, 3.0],
            gt_step: vec![3, 3],
            gt_path: vec![2.0, 4.0],
            extra: Default::default(),
        }
    }

    #[test]
    fn append_resume_and_partial_line() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("sub/results.jsonl");
        let mut w = ResultsWriter::create_staged(&p).unwrap();
        w.append(&rec("a")).unwrap();
        w.append(&rec("b")).unwrap();
        assert_eq!(w.commit().unwrap(), p);
        // Simulate a crash mid-line.
        let mut f = std::fs::OpenOptions::new().append(true).open(&p).unwrap();
        f.write_all(b"{\"episode\": \"c\", \"ki").unwrap();
        drop(f);
        assert!(read_results(&p).is_err());
        let (mut w, done) = ResultsWriter::resume(&p).unwrap();
        assert_eq!(done, ["a", "b"].iter().map(|s| s.to_string()).collect());
        w.append(&rec("c")).unwrap();
        let all = read_results(&p).unwrap();
        assert_eq!(all.len(), 3);
        assert_eq!(all[2], rec("c"));

        // A fresh run that fails (dropped before `commit`) leaves the finished file as it was.
        let before = std::fs::read(&p).unwrap();
        let mut w = ResultsWriter::create_staged(&p).unwrap();
        w.append(&rec("z")).unwrap();
        drop(w);
        assert_eq!(std::fs::read(&p).unwrap(), before);

        std::fs::write(&p, "{\"episode\": 1}\n").unwrap();
        let e = format!("{:#}", read_results(&p).unwrap_err());
        assert!(e.contains("results.jsonl line 1"), "{e}");
    }
}
