//! Crash-safe checkpoint directories.
//!
//! A checkpoint is a directory `step-<N>/` of files, written complete under a temporary name,
//! fsynced, then renamed into place; `latest` (a one-line file, itself replaced atomically) names
//! the newest complete one. A crash at any point leaves the previous checkpoint valid and at
//! worst an orphaned `.tmp-*` directory, which the next save removes.
//!
//! What a run's checkpoint holds is written and read back here too: the model directory, the
//! optimizer's moments and step count (`optimizer.safetensors`) and the run state (`state.json`).

use std::collections::{BTreeMap, HashMap};
use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};

use super::optim::{AdamW, AdamWConfig};
use super::runloop::RunState;
use crate::navmodel::NavModel;

pub use crate::store::write_atomic;

/// The checkpoints of one training run, under `root`.
#[derive(Debug, Clone)]
pub struct CheckpointDir {
    root: PathBuf,
}

impl CheckpointDir {
    /// Checkpoints under `root` (created on first save).
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }

    /// The directory of the checkpoint at `step`.
    pub fn path_of(&self, step: usize) -> PathBuf {
        self.root.join(format!("step-{step:08}"))
    }

    /// Saves a checkpoint: `fill` writes its files into the (temporary) directory it is given.
    /// Keeps the newest `keep` checkpoints (0 keeps all). Returns the final directory.
    pub fn save(
        &self,
        step: usize,
        keep: usize,
        fill: impl FnOnce(&Path) -> Result<()>,
    ) -> Result<PathBuf> {
        fs::create_dir_all(&self.root)
            .with_context(|| format!("creating {}", self.root.display()))?;
        self.remove_orphans()?;
        let tmp = self.root.join(format!(".tmp-step-{step:08}"));
        fs::create_dir_all(&tmp)?;
        fill(&tmp).with_context(|| format!("writing checkpoint {}", tmp.display()))?;
        // Every file of the tree (`model/` included) is on disk before the rename publishes it.
        durable::sync_tree(&tmp)?;
        let dst = self.path_of(step);
        if dst.exists() {
            fs::remove_dir_all(&dst)?;
        }
        fs::rename(&tmp, &dst).with_context(|| format!("renaming into {}", dst.display()))?;
        durable::sync_dir(&self.root);
        write_atomic(
            &self.root.join("latest"),
            format!("step-{step:08}\n").as_bytes(),
        )?;
        if keep > 0 {
            let mut all = self.list()?;
            all.sort();
            let n = all.len();
            for old in all.into_iter().take(n.saturating_sub(keep)) {
                fs::remove_dir_all(self.path_of(old))?;
            }
        }
        Ok(dst)
    }

    /// Steps of the complete checkpoints present.
    pub fn list(&self) -> Result<Vec<usize>> {
        let mut out = Vec::new();
        if !self.root.exists() {
            return Ok(out);
        }
        for entry in fs::read_dir(&self.root)? {
            let name = entry?.file_name().to_string_lossy().to_string();
            if let Some(n) = name.strip_prefix("step-").and_then(|s| s.parse().ok()) {
                out.push(n);
            }
        }
        out.sort();
        Ok(out)
    }

    /// The newest complete checkpoint, if any (by `latest`, else the highest step present).
    pub fn latest(&self) -> Result<Option<PathBuf>> {
        let pointer = self.root.join("latest");
        if pointer.exists() {
            let name = fs::read_to_string(&pointer)?;
            let path = self.root.join(name.trim());
            if !path.is_dir() {
                bail!(
                    "{} names {}, which does not exist",
                    pointer.display(),
                    path.display()
                );
            }
            return Ok(Some(path));
        }
        Ok(self.list()?.last().map(|&s| self.path_of(s)))
    }

    fn remove_orphans(&self) -> Result<()> {
        for entry in fs::read_dir(&self.root)? {
            let entry = entry?;
            if entry
                .file_name()
                .to_string_lossy()
                .starts_with(".tmp-step-")
            {
                fs::remove_dir_all(entry.path())?;
            }
        }
        Ok(())
    }
}

/// AdamW over `params`, continuing from a checkpoint's optimizer tensors when given.
pub(crate) fn optimizer(
    params: Vec<(String, candle_core::Var)>,
    lr: f64,
    weight_decay: f64,
    state: Option<HashMap<String, Tensor>>,
) -> Result<AdamW> {
    let mut opt = AdamW::new(
        params,
        AdamWConfig {
            lr,
            weight_decay,
            ..AdamWConfig::default()
        },
    )?;
    if let Some(t) = state {
        restore_optimizer(&mut opt, t)?;
    }
    Ok(opt)
}

/// Loads the moments and step count [`save_checkpoint`] wrote into `opt`.
fn restore_optimizer(opt: &mut AdamW, t: HashMap<String, Tensor>) -> Result<()> {
    let steps = t
        .get("__steps")
        .context("optimizer.safetensors lacks __steps")?
        .to_vec1::<i64>()?
        .first()
        .map_or(0, |&n| n.max(0) as usize);
    let moments: BTreeMap<String, Tensor> = t.into_iter().filter(|(k, _)| k != "__steps").collect();
    opt.load_state(&moments, steps)
}

/// Writes the checkpoint of `state`: the model directory, the optimizer moments and step count,
/// and `state.json`; refuses parameters that are not finite.
pub(crate) fn save_checkpoint(
    ckpts: &CheckpointDir,
    nav: &mut NavModel,
    opt: &AdamW,
    state: &RunState,
    keep: usize,
) -> Result<()> {
    let what = format!("refusing to checkpoint step {}", state.step);
    super::guard::ensure_finite_params(&nav.trainable(), &what)?;
    ckpts.save(state.step, keep, |dir| {
        nav.save(&dir.join("model"))?;
        let (moments, steps) = opt.state();
        let mut all: HashMap<String, Tensor> = moments.into_iter().collect();
        all.insert(
            "__steps".into(),
            Tensor::new(&[steps as i64], &Device::Cpu)?,
        );
        candle_core::safetensors::save(&all, dir.join("optimizer.safetensors"))?;
        write_atomic(
            &dir.join("state.json"),
            serde_json::to_string_pretty(state)?.as_bytes(),
        )
    })?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failed_save_keeps_the_previous_checkpoint() -> Result<()> {
        let dir = std::env::temp_dir().join(format!("fvln-ckpt-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        let ck = CheckpointDir::new(&dir);
        ck.save(1, 2, |d| write_atomic(&d.join("a.txt"), b"one"))?;
        let err = ck.save(2, 2, |d| {
            write_atomic(&d.join("a.txt"), b"half")?;
            bail!("simulated crash")
        });
        assert!(err.is_err());
        let latest = ck.latest()?.unwrap();
        assert_eq!(fs::read_to_string(latest.join("a.txt"))?, "one");
        ck.save(3, 2, |d| write_atomic(&d.join("a.txt"), b"three"))?;
        ck.save(4, 2, |d| write_atomic(&d.join("a.txt"), b"four"))?;
        assert_eq!(ck.list()?, vec![3, 4]);
        assert!(!dir.join(".tmp-step-00000002").exists());
        fs::remove_dir_all(&dir)?;
        Ok(())
    }
}
